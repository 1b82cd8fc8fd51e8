"""The optislip estimator FMU (FMI 2) inside your own plant: here a few lines of Python for one braked wheel
with its own friction curve, integrated by the plant itself, braked towards the estimated optimal slip.

Usage: python estimator_in_your_plant.py SLIP_ESTIMATOR.fmu
Prints the estimated optimal slip beside the true one of this curve.
"""
import math
import shutil
import sys

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

M, J, R, G = 1200.0, 0.9, 0.31, 9.81  # your vehicle: mass on the wheel kg, wheel inertia kg m2, radius m, g


def mu(slip):  # your tyre: a simple Magic Formula, peak at slip = tan(pi / 3.3) / 12
    return 0.9 * math.sin(1.65 * math.atan(12.0 * slip))


path = sys.argv[1]
md = read_model_description(path)
vr = {v.name: v.valueReference for v in md.modelVariables}
est = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier)
est.instantiate()
# 1. parameters before initialisation: the estimator inverts your wheel's dynamics, so give it your vehicle
est.setReal([vr["mass"], vr["inertia"], vr["radius"], vr["g"]], [M, J, R, G])
force_inputs = [v for v in md.modelVariables if v.causality == "input" and v.unit == "N"]  # a normal force, if any
est.setupExperiment(startTime=0.0)
est.enterInitializationMode()
est.exitInitializationMode()

h = float(md.defaultExperiment.stepSize)  # the FMU's step (1 ms; its sample_period is the same)
v, omega, torque, t = 30.0, 30.0 / R, 0.0, 0.0
while v > 5.0:
    # 2. at each communication point t: set the measurements, then read the estimate (the sample is taken here)
    est.setReal([vr["v_meas"], vr["omega_meas"]], [v, omega])
    for f in force_inputs:
        est.setReal([f.valueReference], [M * G])
    slip_hat = est.getReal([vr["slip_opt_hat"]])[0]
    valid = est.getBoolean([vr["valid"]])[0]
    # 3. your controller decides the torque (here: an integral slip controller towards the estimate; while
    #    valid is false slip_opt_hat is the fallback set-point), then tell the estimator the torque you
    #    apply from t on, and step both
    slip = (v - R * omega) / v
    torque = max(0.0, torque + 5e4 * (slip_hat - slip) * h)
    est.setReal([vr["brake_torque"]], [torque])
    est.doStep(currentCommunicationPoint=t, communicationStepSize=h)
    for _ in range(10):  # your plant: explicit Euler, 10 substeps per communication step
        force = mu((v - R * omega) / v) * M * G
        v, omega = v - h / 10 * force / M, max(0.0, omega + h / 10 * (R * force - torque) / J)
    t += h

true_opt = math.tan(math.pi / 3.3) / 12.0
print(f"t = {t:.2f} s: estimated optimal slip {slip_hat:.4f} (valid {bool(valid)}), true {true_opt:.4f}")
est.terminate()
est.freeInstance()
shutil.rmtree(est.unzipDirectory, ignore_errors=True)
