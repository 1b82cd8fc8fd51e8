"""Run an SSP package in libcosim (the Open Simulation Platform's co-simulation library, via libcosimpy).

libcosim's time is an integer count of nanoseconds; its fixed-step algorithm is a Jacobi scheme: every
slave steps from t_k, then every connected output is read and written to its inputs (applied at the next
step). :func:`run_libcosim` takes ``n_steps`` base steps and returns the observed real signals, one value
per communication point t_k = k h, k = 0 .. n_steps (libcosim's time-series observer samples after the
initialisation, k = 0, and after every step).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterable

import numpy as np


def _libcosim():
    # libcosimpy is an optional dependency (the test extra): imported only when a libcosim run is asked for
    try:
        from libcosimpy.CosimEnums import CosimVariableType
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimObserver import CosimObserver
    except ImportError as exc:
        raise RuntimeError(f"running an SSP in libcosim needs libcosimpy (pip install libcosimpy): {exc}") from exc

    log_output_level(CosimLogLevel.ERROR)
    return CosimExecution, CosimObserver, CosimVariableType


def to_ns(seconds: float) -> int:
    """Seconds → libcosim's integer nanoseconds; ValueError if not a whole number of nanoseconds."""
    ns = round(seconds * 1e9)
    if abs(ns - seconds * 1e9) > 1e-3 * max(1.0, abs(ns)) * 1e-6:
        raise ValueError(f"{seconds!r} s is not a whole number of nanoseconds")
    return int(ns)


def execution(ssp: str | Path):
    """A libcosim execution of the SSP package (its OSP fixed-step annotation gives the base step)."""
    CosimExecution, _, _ = _libcosim()
    return CosimExecution.from_ssp_file(str(ssp))


def run_libcosim(ssp: str | Path, n_steps: int, signals: Iterable[str]
                 ) -> tuple[np.ndarray, dict[str, np.ndarray], float]:
    """Run ``ssp`` for ``n_steps`` base steps → (t_ns, {"inst.var": values}, wall seconds of the stepping)."""
    CosimExecution, CosimObserver, CosimVariableType = _libcosim()
    ex = CosimExecution.from_ssp_file(str(ssp))
    obs = CosimObserver.create_time_series(buffer_size=n_steps + 16)
    ex.add_observer(obs)
    index = {info.name.decode(): info.index for info in ex.slave_infos()}
    refs = {n: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for n, i in index.items()}
    sigs = list(signals)
    for s in sigs:
        inst, var = s.split(".", 1)
        if inst not in refs or var not in refs[inst]:
            raise ValueError(f"libcosim execution of {ssp} has no variable {s}")
        obs.start_time_series(index[inst], refs[inst][var], CosimVariableType.REAL)
    t0 = time.perf_counter()
    if not ex.step(n_steps):
        raise RuntimeError(f"libcosim failed to take {n_steps} steps of {ssp}")
    wall = time.perf_counter() - t0
    out: dict[str, np.ndarray] = {}
    t_ns = None
    for s in sigs:
        inst, var = s.split(".", 1)
        # libcosimpy trims the sample arrays by counting zero step numbers, which also drops step 0:
        # read step 0 alone, then steps 1..n (asking one sample more than there are).
        tp0, st0, v0 = obs.time_series_real_samples(index[inst], refs[inst][var], 0, 2)
        tp, st, vals = obs.time_series_real_samples(index[inst], refs[inst][var], 1, n_steps + 1)
        steps = np.array([0] + list(st), dtype=np.int64)
        if not np.array_equal(steps, np.arange(n_steps + 1)):
            raise RuntimeError(f"libcosim observer returned steps {steps[:5]}... for {s}, expected 0..{n_steps}")
        out[s] = np.array([v0[0]] + list(vals))
        t_ns = np.array([0] + list(tp), dtype=np.int64)
    return t_ns, out, wall


def init_mode_outputs(fmu: str | Path, start_values: dict, names: Iterable[str]) -> dict[str, float]:
    """The values of ``names`` an importer reads from ``fmu`` in initialization mode (after the start values).

    This is what libcosim's initial-value iterations transfer (they run before exitInitializationMode).
    """
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    by_name = {v.name: v for v in md.modelVariables}
    folder = extract(str(fmu))
    s = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="probe")
    s.instantiate()
    try:
        for n, val in start_values.items():
            v = by_name[n]
            if v.type == "Real":
                s.setReal([v.valueReference], [float(val)])
            elif v.type in ("Integer", "Enumeration"):
                s.setInteger([v.valueReference], [int(val)])
            else:
                s.setBoolean([v.valueReference], [bool(val)])
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        names = list(names)
        vals = s.getReal([by_name[n].valueReference for n in names])
        return dict(zip(names, vals))
    finally:
        s.freeInstance()


def with_consistent_inputs(system):
    """``system`` with every connected input's start value set to its source's initialization-mode value.

    libcosim transfers outputs to inputs during initialization mode (where our FMUs return stored values),
    our master does not; with these start values that transfer changes nothing, and both masters start
    from the same inputs.
    """
    from dataclasses import replace

    wanted: dict[str, list[str]] = {}
    for c in system.connections:
        wanted.setdefault(c.source[0], []).append(c.source[1])
    values = {name: init_mode_outputs(system.component(name).fmu, dict(system.component(name).start_values), vars_)
              for name, vars_ in wanted.items()}
    comps = []
    for comp in system.components:
        sv = dict(comp.start_values)
        for c in system.connections:
            if c.target[0] == comp.name:
                sv[c.target[1]] = values[c.source[0]][c.source[1]]
        comps.append(replace(comp, start_values=sv))
    return replace(system, components=tuple(comps))
