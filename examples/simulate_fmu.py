"""fmpy.simulate_fmu on the optislip estimator FMU, fed from an input table (time, v_meas, omega_meas,
brake_torque, normal_force): a recorded braking manoeuvre, here made up by a few lines of wheel dynamics.

Usage: python simulate_fmu.py SLIP_ESTIMATOR.fmu
Prints the estimated optimal slip at the end of the table beside the true one of the curve.
"""
import math
import sys

import numpy as np
from fmpy import read_model_description, simulate_fmu

path = sys.argv[1]
md = read_model_description(path)
start = {v.name: float(v.start) for v in md.modelVariables
         if v.causality == "parameter" and v.start is not None and v.type in ("Real", "Float64")}
ts = start["sample_period"]  # the estimator samples every ts seconds (1 ms)

# The input table: one row per sample period, a torque ramp on a Burckhardt wet-asphalt curve.
M, J, R, G, c1, c2, c3 = 1600.0, 0.45, 0.3, 9.81, 0.857, 33.822, 0.347
rows, v, omega, torque, t = [], 30.0, 30.0 / R, 0.0, 0.0
while (v - R * omega) / v < 0.18:  # up to a little past the peak
    rows.append((t, v, omega, torque, M * G))  # normal_force: the wheel's load on the ground (N)
    for _ in range(10):  # explicit Euler, 10 substeps per sample
        slip = (v - R * omega) / v
        force = (c1 * (1 - math.exp(-c2 * slip)) - c3 * slip) * M * G
        v, omega = v - ts / 10 * force / M, max(0.0, omega + ts / 10 * (R * force - torque) / J)
    t, torque = round(t + ts, 9), torque + 1500.0 * ts
table = np.array(rows, dtype=[("time", float), ("v_meas", float), ("omega_meas", float), ("brake_torque", float),
                             ("normal_force", float)])

result = simulate_fmu(
    path,
    start_values={"mass": M, "inertia": J, "radius": R, "g": G},  # the vehicle the table was recorded on
    input=table,
    stop_time=table["time"][-1],
    # fmpy steps a co-simulation FMU once per output interval: make it the sample period, so that the
    # FMU sees every row of the table at its own communication point (a coarser interval skips samples)
    output_interval=ts,
    output=["slip_opt_hat", "valid", "window_fill"],
)
true_opt = math.log(c1 * c2 / c3) / c2  # the peak of the Burckhardt curve
print(f"{len(result)} points, t = {result['time'][-1]:.3f} s: estimated optimal slip "
      f"{result['slip_opt_hat'][-1]:.4f} (valid {bool(result['valid'][-1])}), true {true_opt:.4f}")
