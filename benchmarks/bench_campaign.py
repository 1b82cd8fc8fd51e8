"""Wall time of the paper campaign (15 scenarios × open loop MLP, RLS + PI and SMC × MLP, RLS, oracle)
with 1 and 2 local worker processes, measured in the same run. Goal: ≤ 60 s on 2 cores.

Usage: ``python3 benchmarks/bench_campaign.py [--scenarios paper] [--workers 1,2] [--fmi 2]``.
The FMUs are built (cached) before timing. Prints wall times, steps and the speed-up; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

from optislip import cosim
from optislip.cosim.fmus import ensure_fmus
from optislip.cosim.metrics import json_safe


def _cpu_s() -> float:
    """User + system CPU seconds of this process and its reaped children (less sensitive to machine load)."""
    import resource

    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        ru = resource.getrusage(who)
        total += ru.ru_utime + ru.ru_stime
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="paper")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--fmi", type=int, default=2)
    ap.add_argument("--mlp-fmu", default=None, help="use this estimator FMU as the MLP (default: the shipped model)")
    args = ap.parse_args()
    names = ["quarter_car", "runway", "slip_controller", "rls_estimator"] + ([] if args.mlp_fmu else ["slip_estimator"])
    fmus = ensure_fmus(names, args.fmi, log=print)
    if args.mlp_fmu:
        fmus["slip_estimator"] = args.mlp_fmu
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs visible, load average {load:.2f} at start, "
          f"Python {platform.python_version()}")
    walls = {}
    reference = None
    for w in [int(x) for x in args.workers.split(",")]:
        with tempfile.TemporaryDirectory() as out:
            cpu0 = _cpu_s()
            t0 = time.perf_counter()
            res = cosim.run_campaign(args.scenarios, workers=w, out_dir=out, fmi_version=args.fmi, progress=True,
                                     fmus=fmus)
            walls[w] = time.perf_counter() - t0
            cpu = _cpu_s() - cpu0
        # open loop scores both estimators in one run: count its steps once
        seen = set()
        steps = 0
        for r in res.runs:
            key = (r["scenario"], r["controller"], r["estimator"] if r["controller"] != "none" else "")
            if key not in seen:
                seen.add(key)
                steps += r["steps"]
        runs = [json_safe({k: v for k, v in r.items() if k != "wall_s"}) for r in res.runs]
        same = "" if reference is None else f", identical to {min(walls)} worker(s): {runs == reference}"
        reference = reference or runs
        print(f"workers {w}: {len(res.runs)} runs, {steps} steps, wall {walls[w]:.1f} s "
              f"({steps / walls[w]:.0f} steps/s), CPU {cpu:.1f} s (this process + its workers){same}")
    base = walls[min(walls)]
    for w, t in sorted(walls.items()):
        print(f"speed-up {w} worker(s) vs {min(walls)}: {base / t:.2f}x")


if __name__ == "__main__":
    main()
