"""Aircraft rollout cost: a full 737 rollout at a 1 ms step with two braked gears (wheel, slip controller and
estimator FMUs per gear, cosim/rollout.py) against bare JSBSim stepping the same aircraft copy for the same
number of steps (``FGFDMExec.run`` only), measured in one run; also the airframe coupling alone
(``Airframe.step``: forces, direction, contact point and the gear states, no FMU) and the coupled loop with
the oracle (wheels and controllers, no estimator FMU).

Usage: ``python3 benchmarks/bench_aircraft.py [--scenario 737-D] [--controller pi] [--estimator mlp]
[--fmi 2] [--repeat 3]``. Prints the loop times and the ratios (issue 15's target: at most 4x); asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

from optislip.cosim.airframe import Airframe
from optislip.cosim.rollout import airframe_config, run_rollout
from optislip.cosim.scenarios import load_scenario


def bare_jsbsim(cfg, steps: int) -> float:
    """Seconds for ``steps`` plain JSBSim steps of the aircraft copy (no force set, no state read)."""
    with Airframe(cfg) as af:
        run = af.fdm.run
        t0 = time.perf_counter()
        for _ in range(steps):
            run()
        return time.perf_counter() - t0


def airframe_only(cfg, steps: int) -> float:
    """Seconds for ``steps`` Airframe.step calls with a constant force per braked gear."""
    with Airframe(cfg) as af:
        forces = [1e4] * len(af.gear_names)
        step = af.step
        t0 = time.perf_counter()
        for _ in range(steps):
            step(forces)
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="737-D")
    ap.add_argument("--controller", default="pi", choices=["pi", "smc"])
    ap.add_argument("--estimator", default="mlp")
    ap.add_argument("--fmi", type=int, default=2, choices=[2, 3])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    scenario = load_scenario(args.scenario)
    cfg = airframe_config(scenario)
    run_rollout(scenario, controller=args.controller, estimator=args.estimator, fmi_version=args.fmi,
                max_time=0.01)  # builds / caches the FMUs outside the timing
    coupled, bare, airframe, oracle, python = [], [], [], [], []
    steps = 0
    for _ in range(args.repeat):  # interleaved, so that a change of machine load hits all three alike
        run = run_rollout(scenario, controller=args.controller, estimator=args.estimator, fmi_version=args.fmi)
        steps = len(run.t) - 1
        coupled.append(run.loop_s)
        bare.append(bare_jsbsim(cfg, steps))
        airframe.append(airframe_only(cfg, steps))
        oracle.append(run_rollout(scenario, controller=args.controller, estimator="oracle", fmi_version=args.fmi,
                                  max_time=steps * scenario.step).loop_s)
        python.append(run_rollout(scenario, controller=args.controller, estimator=args.estimator,
                                  fmi_version=args.fmi, backend="python").loop_s)
    c, b, a, o, p = min(coupled), min(bare), min(airframe), min(oracle), min(python)
    print(f"{args.scenario}, {args.controller} + {args.estimator}, FMI {args.fmi}: {steps} steps of"
          f" {scenario.step * 1e3:g} ms ({steps * scenario.step:.2f} s simulated); best of {args.repeat};"
          f" {platform.python_implementation()} {platform.python_version()}, load average"
          f" {os.getloadavg()[0]:.2f}; FMU calls in the C kernel ({run.metrics.get('backend', '?')})")
    print(f"  bare JSBSim         {b:8.3f} s  {b / steps * 1e6:7.2f} us/step"
          f"  {steps * scenario.step / b:7.1f} x real time")
    print(f"  Airframe.step       {a:8.3f} s  {a / steps * 1e6:7.2f} us/step  ratio {a / b:5.2f}")
    print(f"  coupled, oracle     {o:8.3f} s  {o / steps * 1e6:7.2f} us/step  ratio {o / b:5.2f} (wheels and"
          " controllers, no estimator FMU)")
    print(f"  coupled, Python     {p:8.3f} s  {p / steps * 1e6:7.2f} us/step  ratio {p / b:5.2f} (FMU calls"
          " from Python)")
    print(f"  coupled rollout     {c:8.3f} s  {c / steps * 1e6:7.2f} us/step  ratio {c / b:5.2f} (target <= 4)")
    ratios = sorted(ci / bi for ci, bi in zip(coupled, bare))
    print(f"  coupled / bare within each repetition (the load changes between them): median"
          f" {statistics.median(ratios):.2f}, range {ratios[0]:.2f}-{ratios[-1]:.2f}")


if __name__ == "__main__":
    main()
