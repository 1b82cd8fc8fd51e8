"""The importer-side FMU wrapper and a compact closed loop the FMU tests drive (no pytest in here).

``Slave(path)`` runs one FMU through fmpy's FMU2Slave / FMU3Slave by variable *name* and records the
messages the FMU logs; ``braking_loop`` is a compact Gauss-Seidel loop plant + controller (+ runway)
in the order of docs/contracts.md "The closed loop" (the real master is cosim/master.py).
"""

from __future__ import annotations

import atexit
import ctypes
import math
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    calloc,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    free,
)
from fmpy.fmi3 import FMU3Slave

__all__ = ["FMICallException", "Slave", "braking_loop", "rel_err"]

_EXTRACTED: dict[str, str] = {}


@atexit.register
def _remove_extracted() -> None:
    for d in _EXTRACTED.values():
        shutil.rmtree(d, ignore_errors=True)


class Slave:
    """One instance of a co-simulation FMU, addressed by variable name (FMI 2 or FMI 3 through fmpy)."""

    def __init__(self, path: Path | str, instance_name: str = "instance", logging_on: bool = False,
                 token: str | None = None) -> None:
        path = str(path)
        self.path = path
        self.md = read_model_description(path)
        self.fmi_version = 2 if self.md.fmiVersion.startswith("2") else 3
        if path not in _EXTRACTED:
            _EXTRACTED[path] = extract(path)
        self.unzipdir = _EXTRACTED[path]
        self.vars = {v.name: v for v in self.md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        guid = self.md.guid if self.fmi_version == 2 else self.md.instantiationToken
        cls = FMU2Slave if self.fmi_version == 2 else FMU3Slave
        self.fmu = cls(guid=token or guid, unzipDirectory=self.unzipdir,
                       modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=instance_name)
        if self.fmi_version == 2:
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(self._log2)
            cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            self._callbacks = cb
            self.fmu.instantiate(callbacks=cb, loggingOn=logging_on)
        else:
            self.fmu.instantiate(loggingOn=logging_on, logMessage=self._log3)
        self.closed = False

    # -- logging --
    def _log2(self, env: Any, name: bytes, status: int, category: bytes, message: bytes) -> None:
        self.messages.append((int(status), message.decode("utf-8", "replace")))

    def _log3(self, env: Any, status: int, category: bytes, message: bytes) -> None:
        self.messages.append((int(status), message.decode("utf-8", "replace")))

    def last_error(self) -> str:
        """The last message logged with status error (3), or ''."""
        errors = [m for s, m in self.messages if s >= 3]
        return errors[-1] if errors else ""

    # -- life cycle --
    def init(self, params: dict[str, Any] | None = None, start_time: float = 0.0) -> "Slave":
        """Enter initialization mode, set ``params`` by name, exit initialization mode."""
        if self.fmi_version == 2:
            self.fmu.setupExperiment(startTime=start_time)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=start_time)
        if params:
            self.set(**params)
        self.fmu.exitInitializationMode()
        return self

    def set(self, **values: Any) -> None:
        """Set variables by name (grouped by type)."""
        groups: dict[str, tuple[list[int], list[Any]]] = {}
        for name, value in values.items():
            var = self.vars[name]
            vrs, vals = groups.setdefault(var.type, ([], []))
            vrs.append(var.valueReference)
            vals.append(value)
        for typ, (vrs, vals) in groups.items():
            self._setter(typ)(vrs, vals)

    def get(self, *names: str) -> list[Any]:
        """Values of the named variables (in order)."""
        return [self._getter(self.vars[n].type)([self.vars[n].valueReference])[0] for n in names]

    def get1(self, name: str) -> Any:
        return self.get(name)[0]

    def _setter(self, typ: str) -> Callable:
        f = self.fmu
        if self.fmi_version == 2:
            return {"Real": f.setReal, "Integer": f.setInteger, "Boolean": f.setBoolean}[typ]
        return {"Float64": f.setFloat64, "Int32": f.setInt32, "Boolean": f.setBoolean}[typ]

    def _getter(self, typ: str) -> Callable:
        f = self.fmu
        if self.fmi_version == 2:
            return {"Real": f.getReal, "Integer": f.getInteger, "Boolean": f.getBoolean}[typ]
        return {"Float64": f.getFloat64, "Int32": f.getInt32, "Boolean": f.getBoolean}[typ]

    def getter(self, *names: str) -> Callable[[], list[float]]:
        """A fast reader of several Float64/Real variables at once."""
        vrs = [self.vars[n].valueReference for n in names]
        get = self._getter("Real" if self.fmi_version == 2 else "Float64")
        return lambda: get(vrs)

    def setter(self, *names: str) -> Callable[[list[float]], None]:
        """A fast writer of several Float64/Real variables at once."""
        vrs = [self.vars[n].valueReference for n in names]
        set_ = self._setter("Real" if self.fmi_version == 2 else "Float64")
        return lambda values: set_(vrs, list(values))

    def step(self, t: float, h: float) -> None:
        self.fmu.doStep(t, h)

    def reset(self) -> None:
        self.fmu.reset()

    def close(self) -> None:
        if not self.closed:
            try:
                self.fmu.terminate()
            except FMICallException:
                pass  # already in the error state
            self.fmu.freeInstance()
            self.closed = True

    # -- raw access for tests of the C API's argument checks --
    @property
    def dll(self) -> ctypes.CDLL:
        return self.fmu.dll

    @property
    def component(self) -> Any:
        return self.fmu.component


def braking_loop(plant: Slave, controller: Slave | None, *, step: float = 1e-3, brake_request: float = 11000.0,
                 slip_ref: float | None = None, runway: Slave | None = None, t_max: float = 100.0,
                 record: bool = True) -> dict[str, np.ndarray]:
    """Closed (or open, controller=None: Tw = brake_request) loop, rows at t = k step as estimator/reference.py.

    ``slip_ref`` None: the plant's ``slip_opt_true`` (oracle). Returns arrays t, v, omega, x, slip, mu,
    brake_torque, u, slip_opt_true, slip_ref; the last row is the first point where the plant has stopped.
    """
    pget = plant.getter("v", "omega", "x", "slip", "mu", "slip_opt_true")
    friction = ("c1", "c2", "c3", "mf_B", "mf_C", "mf_D", "mf_E")
    pset_f = plant.setter(*friction)
    pset_tw = plant.setter("brake_torque")
    stopped_vr = [plant.vars["stopped"].valueReference]
    get_bool = plant.fmu.getBoolean
    if runway is not None:
        rset = runway.setter("x")
        rget = runway.getter(*friction)
    if controller is not None:
        cset = controller.setter("slip", "slip_ref", "brake_request", "v")
        cget = controller.getter("brake_torque", "u")
    rows = []
    k = 0
    while True:
        t = k * step
        if runway is not None:
            rset([plant.get1("x")])
            pset_f(rget())
        v, w, x, slip, mu, lam_star = pget()
        ref = lam_star if slip_ref is None else slip_ref
        if controller is not None:
            cset([slip, ref, brake_request, v])
            tw, u = cget()
        else:
            tw, u = brake_request, 1.0
        pset_tw([tw])
        if record or get_bool(stopped_vr)[0]:
            rows.append((t, v, w, x, slip, mu, tw, u, lam_star, ref))
        if get_bool(stopped_vr)[0] or t >= t_max:
            break
        plant.step(t, step)
        if controller is not None:
            controller.step(t, step)
        if runway is not None:
            runway.step(t, step)
        k += 1
    arr = np.array(rows, dtype=float)
    names = ("t", "v", "omega", "x", "slip", "mu", "brake_torque", "u", "slip_opt_true", "slip_ref")
    return {n: arr[:, i].copy() for i, n in enumerate(names)}


def rel_err(a: float, b: float) -> float:
    """|a - b| / |b|."""
    return abs(a - b) / abs(b) if b != 0 else math.inf
