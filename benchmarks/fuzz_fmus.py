"""The long call-sequence fuzzing run of every FMU (FMI 2 and 3) and the structured state-corruption sweep.

    python3 benchmarks/fuzz_fmus.py --sequences 10000 [--calls 60] [--jobs 2] [--models a,b]
        [--fmi 2,3] [--out fuzz-report.json]

Builds (or takes from the cache) every FMU of ``fmu_sources`` (the slip_estimator from the shipped model);
runs with the package installed (``pip install -e .``). Each FMU gets
``--sequences`` seeded sequences of ``--calls`` FMI calls (``optislip.cosim.fuzz``: what is generated and
checked), run in child processes; crashes and hangs are isolated to their sequence and printed with it.
Then every small-integer field of a serialized state (and a sample of the others) is corrupted and the
state restored and simulated (``optislip.cosim.state_corruption``). Prints one line per FMU (sequences,
calls, statuses, crashes, hangs, property violations, wall time) and totals; writes the JSON report.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from optislip.cosim.fmus import ensure_fmus
from optislip.cosim.fuzz import run_campaign
from optislip.fmu_sources import model_names


def fmus_for(version: int, models: list[str]) -> dict[str, Path]:
    """The cached FMUs of ``models`` for one FMI version (built on first use)."""
    return {k: Path(v) for k, v in ensure_fmus(models, version).items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequences", type=int, default=10000)
    ap.add_argument("--calls", type=int, default=60)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=500)
    ap.add_argument("--models", default=",".join(model_names()))
    ap.add_argument("--fmi", default="2,3")
    ap.add_argument("--out", default="fuzz-report.json")
    args = ap.parse_args(argv)
    models = [m for m in args.models.split(",") if m]
    report = {"sequences_per_fmu": args.sequences, "calls_per_sequence": args.calls, "fmus": []}
    totals = {"sequences": 0, "calls": 0, "crashes": 0, "hangs": 0, "violations": 0, "corruption_cases": 0,
              "corruption_crashes": 0}
    t_all = time.perf_counter()
    for v in (int(x) for x in args.fmi.split(",")):
        for name, path in fmus_for(v, models).items():
            res = run_campaign(path, range(0, args.sequences), calls=args.calls, chunk=args.chunk, jobs=args.jobs)
            p = subprocess.run([sys.executable, "-m", "optislip.cosim.state_corruption", str(path), "--stride", "8"],
                               capture_output=True, text=True)
            corr = json.loads(p.stdout.strip().splitlines()[-1]) if p.returncode == 0 else {
                "cases": 0, "crashes": [["harness failed", p.stderr[-500:]]], "state_bytes": 0}
            entry = {"fmu": name, "fmi": v, "sequences": res.sequences, "calls": res.calls, "statuses": res.statuses,
                     "crashes": res.crashes, "hangs": res.hangs, "violations": res.violations[:20],
                     "wall_s": round(res.wall_s, 1), "corruption": corr}
            report["fmus"].append(entry)
            totals["sequences"] += res.sequences
            totals["calls"] += res.calls
            totals["crashes"] += len(res.crashes)
            totals["hangs"] += len(res.hangs)
            totals["violations"] += len(res.violations)
            totals["corruption_cases"] += corr["cases"]
            totals["corruption_crashes"] += len(corr["crashes"])
            print(f"FMI {v} {name:16s} {res.sequences:6d} sequences {res.calls:8d} calls  statuses {res.statuses}  "
                  f"crashes {len(res.crashes)}  hangs {len(res.hangs)}  violations {len(res.violations)}  "
                  f"{res.wall_s:6.1f} s | state corruption: {corr['cases']} cases, {len(corr['crashes'])} crashes "
                  f"{corr['crashes'][:3]}", flush=True)
            for c in (res.crashes + res.hangs)[:3]:
                print(f"  seed {c['seed']} returncode {c['returncode']}:\n{c['sequence'][-2000:]}")
    totals["wall_s"] = round(time.perf_counter() - t_all, 1)
    report["totals"] = totals
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"total: {totals}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
