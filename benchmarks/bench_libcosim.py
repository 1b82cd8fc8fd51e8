"""Our master against libcosim (Open Simulation Platform) on the same FMUs, step and number of steps.

Both run the closed-loop braking system of one scenario from the same SSP package (``cosim.ssp.write_ssp``,
FMI 2, the project's FMUs): ours through ``cosim.master.Master`` (Gauss-Seidel, our default, and Jacobi,
libcosim's scheme), libcosim through libcosimpy's ``CosimExecution.from_ssp_file`` + ``step(n)``. Steps per
second are measured in the same run, best of ``--repeat`` interleaved rounds; every figure is printed as a ratio against
libcosim's. Ours records every connected output at every step; libcosim is timed bare (no observer, its
best case) and with a time-series observer on the same signals (like for like). Loading (instantiation,
initialisation) is included for ours and excluded for libcosim (its execution is created before the
clock starts), which favours libcosim. The max deviation between libcosim and our Jacobi master on the
same run is printed too (see tests/test_libcosim.py for how the two schemes are matched). Ours runs with each
backend of ``Master`` (``python``: the generated ctypes loop; ``native``: the C kernel of ``cosim.native``,
when it builds here); bare runs are always the Python loop.

Usage: ``python3 benchmarks/bench_libcosim.py [--scenario D-W-S] [--controller smc]
[--estimator rls] [--repeat 3]``. Prints; asserts nothing. Goal: ours >= 3x libcosim's steps/s.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from optislip.common import components as registry
from optislip.cosim.master import Master
from optislip.cosim.scenarios import load_scenario
from optislip.cosim.ssp import read_ssp, system_to_ssp
from optislip.cosim.system import braking_system
from optislip.cosim.libcosim import execution, run_libcosim, with_consistent_inputs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="D-W-S")
    ap.add_argument("--controller", default="smc", choices=list(registry.CONTROLLERS))
    ap.add_argument("--estimator", default="rls", help="mlp, rls, oracle or an estimator FMU path")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    sc = load_scenario(args.scenario)
    system = braking_system(sc, controller=args.controller, estimator=args.estimator, fmi_version=2,
                            coupling="jacobi")
    system = with_consistent_inputs(system)
    tmp = Path(tempfile.mkdtemp(prefix="bench-libcosim-"))
    ssp = system_to_ssp(system, tmp / "system.ssp")
    ours_sys = read_ssp(ssp)
    n = Master(ours_sys, jacobi_init_passes=1).run().steps
    h = ours_sys.step
    print(f"system: {sc.name}, {args.controller}, estimator {args.estimator}, {len(system.components)} FMUs "
          f"(FMI 2), step {h:g} s, {n} steps ({n * h:g} s simulated)")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")

    def ours(coupling: str, bare: bool = False, backend: str = "python") -> float:
        m = Master(ours_sys.with_coupling(coupling), jacobi_init_passes=1, backend=backend)
        t0 = time.perf_counter()
        r = m.run(bare=bare)
        wall = time.perf_counter() - t0
        if not bare and r.steps != n and coupling == "jacobi":
            raise RuntimeError(f"our jacobi run took {r.steps} steps, expected {n}")
        if r.backend != backend:
            raise RuntimeError(f"asked for backend {backend}, ran {r.backend}")
        return wall / r.steps

    def libcosim_bare() -> float:
        ex = execution(ssp)
        t0 = time.perf_counter()
        if not ex.step(n):
            raise RuntimeError("libcosim step failed")
        return (time.perf_counter() - t0) / n

    reals = sorted(s for s in Master(ours_sys).run().signals if s != "plant.stopped")

    def libcosim_observed() -> float:
        return run_libcosim(ssp, n, reals)[2] / n

    from optislip.cosim import native

    backends = ["python"] + (["native"] if native.available() else [])
    if "native" not in backends:
        print(f"native backend unavailable: {native.unavailable_reason()}")
    cases = [
        ("libcosim fixed-step, bare (no observer)", libcosim_bare),
        ("libcosim fixed-step, time-series observer", libcosim_observed),
    ]
    for backend in backends:
        cases += [
            (f"ours {backend}, Gauss-Seidel (recording)", lambda b=backend: ours("gauss-seidel", backend=b)),
            (f"ours {backend}, Jacobi (recording)", lambda b=backend: ours("jacobi", backend=b)),
        ]
    cases.append(("ours python, Gauss-Seidel bare (no checks/rec.)", lambda: ours("gauss-seidel", True)))
    # Interleaved rounds, best per case: on a shared machine a load change then hits every case alike.
    per_step = {label: float("inf") for label, _ in cases}
    for _ in range(args.repeat):
        for label, fn in cases:
            per_step[label] = min(per_step[label], fn())
    rows = list(per_step.items())
    base = rows[0][1]
    print(f"{'':48s} {'steps/s':>10s} {'vs libcosim bare':>17s}")
    for label, per_step in rows:
        print(f"{label:48s} {1.0 / per_step:10.0f} {base / per_step:16.2f}x")

    # deviation on the same run (outputs; libcosim observes inputs one step later)
    r = Master(ours_sys, jacobi_init_passes=1).run()
    _, theirs, _ = run_libcosim(ssp, r.steps, reals)
    inputs = {".".join(c.target) for c in ours_sys.connections}
    worst = (0.0, "")
    for s in reals:
        a, b = r.signals[s], theirs[s]
        if s in inputs:
            a, b = a[:-1], b[1:]
        rel = float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(a))))
        worst = max(worst, (rel, s))
    print(f"max deviation libcosim vs our Jacobi master: {worst[0]:.3g} (relative to the signal's range, {worst[1]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
