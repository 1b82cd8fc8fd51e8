"""Master throughput: co-simulation steps per second of the closed-loop system, measured in one run against

- the NumPy reference loop of the same physics (``estimator.reference.simulate_reference``),
- the bare FMU calls: the same sequence of ctypes calls and value transfers, without status checks or
  recording (the floor for a Python master making these calls),
- a naive master on fmpy's Python wrappers (getReal/setReal/doStep per call, lists per call).

Usage: ``python3 benchmarks/bench_master.py [--scenario D] [--controller smc]
[--estimator mlp|rls|oracle] [--fmi 2] [--repeat 3]``. Prints steps/s and ratios; asserts nothing.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from optislip.cosim.master import Master, _Instance
from optislip.cosim.scenarios import load_scenario
from optislip.cosim.system import braking_system


def best_of(fn, repeat: int) -> tuple[float, int]:
    """(best time s, steps) over ``repeat`` calls of ``fn`` → steps or (steps, seconds)."""
    best, steps = float("inf"), 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        took = time.perf_counter() - t0
        if isinstance(out, tuple):
            out, took = out
        steps = out
        best = min(best, took)
    return best, steps


def naive_fmpy_loop(system, steps: int) -> int:
    """A straightforward master on fmpy's wrappers (the baseline our ctypes loop is meant to beat)."""
    messages: list = []
    insts = {c.name: _Instance(c.name, c.fmu, messages, None) for c in system.components}
    try:
        for c in system.components:
            insts[c.name].instantiate()
            insts[c.name].set_start_values(dict(c.start_values))
        for c in system.components:
            insts[c.name].initialize(0.0, system.stop_time)
        vr = {n: {v: i.var(v).vr for v in i.vars} for n, i in insts.items()}
        values: dict[tuple[str, str], float] = {}
        pos = {n: i for i, n in enumerate(system.order)}
        h = system.step
        for k in range(steps):
            t = k * h
            for name in system.order:
                s = insts[name].slave
                early = [c for c in system.connections if c.target[0] == name and pos[c.source[0]] < pos[name]]
                if early:
                    s.setReal([vr[name][c.target[1]] for c in early], [values[c.source] for c in early])
                outs = [c.source[1] for c in system.connections if c.source[0] == name]
                for var, val in zip(outs, s.getReal([vr[name][v] for v in outs])):
                    values[(name, var)] = val
            for name in system.order:
                late = [c for c in system.connections if c.target[0] == name and pos[c.source[0]] >= pos[name]]
                if late:
                    insts[name].slave.setReal([vr[name][c.target[1]] for c in late], [values[c.source] for c in late])
            if insts["plant"].slave.getBoolean([vr["plant"]["stopped"]])[0]:
                return k
            for name in system.order:
                insts[name].slave.doStep(t, h)
        return steps
    finally:
        for i in insts.values():
            i.free()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="D")
    ap.add_argument("--controller", default="smc")
    ap.add_argument("--estimator", default="mlp")
    ap.add_argument("--fmi", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    from optislip.estimator.reference import simulate_reference

    sc = load_scenario(args.scenario)
    system = braking_system(sc, controller=args.controller, estimator=args.estimator, fmi_version=args.fmi, log=print)
    names = ", ".join(f"{c.name}={Path(c.fmu).name}" for c in system.components)
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_implementation()} "
          f"{platform.python_version()}; system {sc.name} {args.controller}/{args.estimator} FMI {args.fmi}: {names}")

    master = Master(system)

    def timed(**kw):
        r = master.run(**kw)
        return r.steps, r.loop_s  # the step loop only (not loading / instantiation)

    t_master, n_master = best_of(timed, args.repeat)
    t_bare, n_bare = best_of(lambda: timed(bare=True, max_steps=n_master), args.repeat)
    schedule = sc.surface_at if len(sc.segments) > 1 else sc.segments[0].friction
    ref_ctrl = args.controller
    t_ref, n_ref = best_of(lambda: len(simulate_reference(
        schedule, controller=ref_ctrl, brake_request=sc.brake_torque_request(ref_ctrl), slip_ref=None, v0=sc.v0,
        step=sc.step, stop_speed=sc.stop_speed, vehicle=sc.vehicle)["t"]) - 1, args.repeat)
    # the oracle system (plant, runway, controller) runs exactly the reference's physics
    oracle_sys = braking_system(sc, controller=args.controller, estimator="oracle", fmi_version=args.fmi)
    oracle_master = Master(oracle_sys)

    def timed_oracle():
        r = oracle_master.run()
        return r.steps, r.loop_s

    t_oracle, n_oracle = best_of(timed_oracle, args.repeat)
    n_naive_target = min(n_master, 3000)
    t_naive, n_naive = best_of(lambda: naive_fmpy_loop(system, n_naive_target), args.repeat)

    timing = {"master": (t_master, n_master), "bare": (t_bare, n_bare), "oracle": (t_oracle, n_oracle),
              "reference": (t_ref, n_ref), "naive": (t_naive, n_naive)}
    rate = {k: n / t for k, (t, n) in timing.items()}
    print(f"{'':>36} {'steps':>8} {'wall s':>8} {'steps/s':>10}")
    for key, label in (("master", "our master (ctypes loop)"), ("bare", "bare FMU calls"),
                       ("oracle", "our master, oracle system (3 FMUs)"), ("reference", "NumPy reference loop*"),
                       ("naive", "naive fmpy-wrapper master")):
        t, n = timing[key]
        print(f"{label:>36} {n:>8} {t:>8.3f} {rate[key]:>10.0f}")
    print("* the reference runs the oracle set-point (no estimator); the FMU system runs the estimator named above")
    print(f"ratios: oracle system / reference (same physics) = {rate['oracle'] / rate['reference']:.2f}x, "
          f"master / reference = {rate['master'] / rate['reference']:.2f}x, "
          f"master / bare calls = {rate['master'] / rate['bare']:.2f} (1.0 = no master overhead), "
          f"master / naive fmpy = {rate['master'] / rate['naive']:.2f}x")
    print("(master and bare: the step loop only; reference and naive: the whole call, their set-up is negligible)")


if __name__ == "__main__":
    main()
