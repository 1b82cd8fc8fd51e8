"""The component registries (common/components.py): consistent with the FMU models they name, and the one
list every consumer reads (system, scenarios, NumPy reference, closed-loop mirror, CLI choices, recording)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from optislip.common import components
from optislip.common.components import CONTROLLERS, ESTIMATORS, PLANTS, RUNWAYS, WHEELS
from optislip.fmu_sources import model_names, variable_table


def _outputs(model: str) -> set[str]:
    return {v["name"] for v in variable_table(model) if v["causality"] == "output"}


def test_every_registered_fmu_model_exists_and_has_the_recorded_outputs():
    known = set(model_names())
    for spec in (*PLANTS.values(), *WHEELS.values(), *RUNWAYS.values(), *CONTROLLERS.values()):
        assert spec.fmu_model in known, spec
        assert set(spec.record) <= _outputs(spec.fmu_model), spec
    for spec in ESTIMATORS.values():
        if spec.fmu_model is not None:
            assert spec.fmu_model in known, spec
            assert set(spec.record) <= _outputs(spec.fmu_model), spec


def test_controller_modes_are_the_c_models_mode_range():
    mode = next(v for v in variable_table("slip_controller") if v["name"] == "mode")
    assert sorted(s.mode for s in CONTROLLERS.values()) == list(range(mode["min"], mode["max"] + 1))
    assert [n for n, s in CONTROLLERS.items() if not s.closed_loop] == ["none"]


def test_registries_are_read_only():
    with pytest.raises(TypeError):
        CONTROLLERS["bang_bang"] = CONTROLLERS["pi"]  # type: ignore[index]


def test_unknown_names_are_refused_naming_the_value_and_the_known_ones():
    with pytest.raises(ValueError, match=r"controller must be one of none, pi, smc, got 'pid'"):
        components.controller("pid")
    with pytest.raises(ValueError, match=r"estimator must be one of mlp, rls, oracle, got 'kalman'"):
        components.estimator("kalman")


def test_every_consumer_reads_the_registry():
    from optislip.cosim import scenarios, simulation, system
    from optislip.estimator import reference

    assert system.CONTROLLER_MODES == {n: s.mode for n, s in CONTROLLERS.items()}
    assert system.BUILTIN_ESTIMATORS == tuple(ESTIMATORS)
    assert scenarios.CONTROLLERS == tuple(CONTROLLERS)
    assert reference.CONTROLLERS == {n: s.mode for n, s in CONTROLLERS.items()}
    assert simulation.DEFAULT_RECORD == components.default_record()
    assert simulation.DEFAULT_RECORD[:2] == ("plant.v", "plant.omega")


def test_reference_and_mirror_refuse_an_unknown_controller_by_name():
    from optislip.common.friction import SURFACES
    from optislip.estimator.closed_loop_data import ControllerMirror
    from optislip.estimator.reference import simulate_reference

    with pytest.raises(ValueError, match="got 'pid'"):
        simulate_reference(SURFACES["dry_asphalt"], controller="pid")
    with pytest.raises(ValueError, match="got 'pid'"):
        ControllerMirror("pid", np.array([1000.0]), 1e-3)
    assert ControllerMirror("pi", np.array([1000.0]), 1e-3).mode == CONTROLLERS["pi"].mode


def test_cli_controller_choices_are_the_registry():
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "simulate", "D", "--controller", "pid"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "invalid choice: 'pid' (choose from 'none', 'pi', 'smc')" in proc.stderr.replace('"', "'")
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "ssp", "D", "--controller", "none"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "(choose from 'pi', 'smc')" in proc.stderr.replace('"', "'")
