"""The paper's closed loop (runway, quarter car, estimator, slip controller) with plain fmpy calls.

Usage: python fmpy_closed_loop.py QUARTER_CAR.fmu RUNWAY.fmu SLIP_ESTIMATOR.fmu SLIP_CONTROLLER.fmu  (FMI 2)
Prints the stopping distance of scenario D (dry asphalt, v0 = 80 m/s, sliding-mode controller): the same
number as `optislip simulate D`, because the coupling below is the one optislip's master uses.
"""
import shutil
import sys

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

STEP, STOP_TIME = 1e-3, 300.0  # communication step and the longest run (s)
DRY = {"c1": 1.2801, "c2": 23.99, "c3": 0.52}  # Burckhardt dry asphalt
VEHICLE = {"mass": 1600.0, "inertia": 0.45, "radius": 0.3, "g": 9.81}
START = {  # parameters and input start values, set before initialisation
    "plant": {**VEHICLE, "v0": 80.0, "slip0": 0.0, "stop_speed": 1.0, "friction_model": 0, "brake_torque": 0.0,
              "speed_noise_std": 0.0, "wheel_speed_noise_std": 0.0, "noise_seed": 0, **DRY},
    "runway": {"n_segments": 1, "seg1_model": 0, "seg1_p1": 1.2801, "seg1_p2": 23.99, "seg1_p3": 0.52,
               "seg1_p4": 0.0, "seg1_end_kind": 0, "seg1_end": 0.0},  # one segment to the end
    "estimator": dict(VEHICLE),
    "controller": {"mode": 2, "brake_request": 11047.359352142428},  # 2: sliding mode; the scenario's Tb
}


class Instance:
    """One FMU instance with access by variable name."""

    def __init__(self, name, path):
        md = read_model_description(path)
        self.vars = {v.name: v for v in md.modelVariables}
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), instanceName=name,
                             modelIdentifier=md.coSimulation.modelIdentifier)
        self.fmu.instantiate()

    def set(self, values):
        for name, value in values.items():
            v = self.vars[name]
            setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger, "Boolean": self.fmu.setBoolean}
            setter[v.type]([v.valueReference], [value])

    def get(self, *names):
        return self.fmu.getReal([self.vars[n].valueReference for n in names])

    def flag(self, name):
        return self.fmu.getBoolean([self.vars[name].valueReference])[0]

plant, runway, estimator, controller = (Instance(n, p) for n, p in zip(START, sys.argv[1:5]))
for name, inst in zip(START, (plant, runway, estimator, controller)):
    inst.set(START[name])
for inst in (plant, runway, estimator, controller):
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.fmu.exitInitializationMode()

k = 0
while k * STEP <= STOP_TIME:
    # Gauss-Seidel at t_k: read plant, runway, estimator, controller in this order, each fed from the
    # outputs already read at t_k; the inputs whose sources come later are set after the last read.
    x, v, slip, v_meas, omega_meas = plant.get("x", "v", "slip", "v_meas", "omega_meas")
    if plant.flag("stopped"):  # the stopping point: the distance is x here
        break
    runway.set({"x": x})
    c1, c2, c3 = runway.get("c1", "c2", "c3")
    estimator.set({"v_meas": v_meas, "omega_meas": omega_meas})
    (slip_ref,) = estimator.get("slip_opt_hat")
    controller.set({"slip": slip, "slip_ref": slip_ref, "v": v})
    (torque,) = controller.get("brake_torque")
    plant.set({"c1": c1, "c2": c2, "c3": c3, "brake_torque": torque})
    estimator.set({"brake_torque": torque})  # the torque applied from t_k on
    for inst in (plant, runway, estimator, controller):
        inst.fmu.doStep(currentCommunicationPoint=k * STEP, communicationStepSize=STEP)  # t_k = k h exactly
    k += 1

print(f"stopping distance {x!r} m after {k * STEP:.3f} s")
for inst in (plant, runway, estimator, controller):
    inst.fmu.terminate(), inst.fmu.freeInstance()
    shutil.rmtree(inst.fmu.unzipDirectory, ignore_errors=True)  # extract() unpacked it into a temporary folder
