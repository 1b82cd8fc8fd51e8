"""Per-step cost of the wheel FMU as a ratio to quarter_car's, measured in the same run (issue 15).

Both FMUs brake the paper's wheel on dry asphalt at the open-loop peak torque for the same number of 1 ms
steps, driven through fmpy as a master would: quarter_car gets its brake torque each step, the wheel its
ground speed (the quarter-car deceleration, 80 m/s down) and normal force M g. Rounds alternate between the
two; the best round of each is reported (least disturbed by other load). A second measurement takes 20 ms
steps (200 substeps each), so the C code, not fmpy's call overhead, dominates: µs per substep. Prints both
and the ratios; asserts nothing.

Usage: ``python3 benchmarks/bench_wheel.py [--steps 5000] [--rounds 7] [--fmi 2]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import time

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

from optislip.common.friction import get_surface
from optislip.common.vehicle import Vehicle
from optislip.cosim.fmus import ensure_fmus
from optislip.cosim.scenarios import default_brake_request, paper_scenario


class _Fmu:
    """One instance through fmpy, Float64 variables by name."""

    def __init__(self, path: str) -> None:
        self.md = read_model_description(path)
        self.dir = extract(path)
        v2 = self.md.fmiVersion.startswith("2")
        cls = FMU2Slave if v2 else FMU3Slave
        self.fmu = cls(guid=self.md.guid if v2 else self.md.instantiationToken, unzipDirectory=self.dir,
                       modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="bench")
        self.fmu.instantiate()
        if v2:
            self.fmu.setupExperiment(startTime=0.0)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=0.0)
        self.fmu.exitInitializationMode()
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.set = self.fmu.setReal if v2 else self.fmu.setFloat64
        self.get = self.fmu.getReal if v2 else self.fmu.getFloat64

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()
        shutil.rmtree(self.dir, ignore_errors=True)


def _round(path: str, kind: str, steps: int, h: float, torque: float, veh: Vehicle) -> float:
    """Seconds per step of one run of ``steps`` steps (instantiation excluded)."""
    f = _Fmu(path)
    curve = get_surface("dry_asphalt")
    fr = [f.vr[n] for n in ("c1", "c2", "c3")]
    f.set(fr, [curve.c1, curve.c2, curve.c3])
    mu_star = curve.peak()[1]
    if kind == "wheel":
        f.set([f.vr["normal_force"], f.vr["brake_torque_cmd"]], [veh.mass * veh.g, torque])
        vr_in = [f.vr["v_ground"]]
        inputs = [[80.0 - mu_star * veh.g * k * h] for k in range(steps)]
        vr_out = [f.vr["fx_mean"], f.vr["omega"]]
    else:
        vr_in = [f.vr["brake_torque"]]
        inputs = [[torque]] * steps
        vr_out = [f.vr["v"], f.vr["omega"]]
    set_, get, do_step = f.set, f.get, f.fmu.doStep
    t0 = time.perf_counter()
    for k in range(steps):
        set_(vr_in, inputs[k])
        do_step(k * h, h)
        get(vr_out)
    dt = time.perf_counter() - t0
    f.close()
    return dt / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000, help="1 ms steps per round (quarter_car stops at ~6900)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--fmi", type=int, default=2, choices=(2, 3))
    args = ap.parse_args()
    fmus = ensure_fmus(["quarter_car", "wheel"], args.fmi)
    scenario = paper_scenario("D")
    torque = default_brake_request(scenario, "none")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs visible, load average {load:.2f} at start, "
          f"Python {platform.python_version()}, FMI {args.fmi}, {args.steps} steps x {args.rounds} rounds")
    for h, steps, what in ((1e-3, args.steps, "step of 1 ms (set input, doStep, get 2 outputs)"),
                           (0.02, 300, "substep (20 ms steps, 200 substeps each)")):
        best = {"quarter_car": float("inf"), "wheel": float("inf")}
        for _ in range(args.rounds):
            for kind in best:
                best[kind] = min(best[kind], _round(str(fmus[kind]), kind, steps, h, torque, scenario.vehicle))
        per = round(h / 1e-4)
        for kind, sec in best.items():
            print(f"{kind:12s} {sec * 1e6 / (1 if h == 1e-3 else per):8.3f} us per {what}, best round")
        print(f"ratio wheel / quarter_car: {best['wheel'] / best['quarter_car']:.3f}")


if __name__ == "__main__":
    main()
