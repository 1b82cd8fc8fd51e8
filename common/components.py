"""The registries of the braking system's components: ONE table per kind (plants, runways, controllers,
estimators) that every layer reads — the system builder, the scenarios, the NumPy reference, the closed-loop
data generator and the CLI choices.

Adding a component starts here (docs/architecture.md, "Where things go"): a new controller is a ``mode`` of
the slip_controller C model (``fmu_sources/slip_controller/model.c``), an entry of :data:`CONTROLLERS`, and
its law in the NumPy reference (``optislip.estimator.reference``, which dispatches on the mode); everything
that lists controllers (system, scenarios, CLI, closed-loop mirror) reads this table. A new estimator FMU is
an ``fmu_sources`` model plus an entry of :data:`ESTIMATORS`; a new plant an ``fmu_sources`` model plus an
entry of :data:`PLANTS` (a per-gear wheel of an airframe: :data:`WHEELS`).

This module is data only (the lowest layer): it names FMU models by their ``fmu_sources`` folder and never
imports the code that implements them.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

__all__ = ["ComponentSpec", "ControllerSpec", "EstimatorSpec", "PLANTS", "WHEELS", "RUNWAYS", "CONTROLLERS",
           "ESTIMATORS", "DEFAULT_PLANT", "DEFAULT_WHEEL", "DEFAULT_RUNWAY", "DEFAULT_CONTROLLER", "DEFAULT_ESTIMATOR",
           "controller", "estimator", "closed_loop_controllers", "estimator_fmus", "core_models", "default_record"]


@dataclass(frozen=True)
class ComponentSpec:
    """A component that is one FMU model: its ``fmu_sources`` folder, the instance name it gets in the
    system, and the outputs every run records besides the connected ones."""

    name: str
    fmu_model: str
    instance: str
    record: tuple[str, ...] = ()
    description: str = ""


@dataclass(frozen=True)
class ControllerSpec:
    """A slip-control law: the ``mode`` parameter of the controller FMU that selects it (the C model and
    the NumPy reference both dispatch on it) and whether it closes the loop (``none`` passes the pilot's
    torque request through)."""

    name: str
    mode: int
    closed_loop: bool
    fmu_model: str = "slip_controller"
    instance: str = "controller"
    record: tuple[str, ...] = ("brake_torque", "u")
    description: str = ""


@dataclass(frozen=True)
class EstimatorSpec:
    """An optimal-slip estimator: the ``fmu_sources`` model of its FMU, or None when it needs no FMU (the
    oracle reads the plant's true optimum)."""

    name: str
    fmu_model: str | None
    record: tuple[str, ...] = ("slip_opt_hat", "slip_meas", "mu_meas")
    description: str = ""


def _frozen(*specs: object) -> Mapping:
    return MappingProxyType({s.name: s for s in specs})  # type: ignore[attr-defined]


PLANTS: Mapping[str, ComponentSpec] = _frozen(
    ComponentSpec("quarter_car", "quarter_car", "plant",
                  ("v", "omega", "x", "slip", "mu", "slip_opt_true", "v_meas", "omega_meas"),
                  "quarter-car wheel and vehicle, Burckhardt or Magic Formula friction"),
)
#: Per-gear wheels of an airframe coupling (issue 15): the spin of one braked wheel with v and Fz as inputs.
WHEELS: Mapping[str, ComponentSpec] = _frozen(
    ComponentSpec("wheel", "wheel", "wheel",
                  ("omega", "slip", "mu", "fx", "fx_mean", "brake_torque", "omega_meas", "slip_opt_true"),
                  "one braked wheel: spin, tyre force mu(slip) Fz, brake actuator, sensors"),
)
RUNWAYS: Mapping[str, ComponentSpec] = _frozen(
    ComponentSpec("runway", "runway", "runway", (), "the surface schedule: friction parameters from x and t"),
)
CONTROLLERS: Mapping[str, ControllerSpec] = _frozen(
    ControllerSpec("none", 0, False, description="open loop: the pilot's brake torque request passes through"),
    ControllerSpec("pi", 1, True, description="PI slip controller with anti-windup"),
    ControllerSpec("smc", 2, True, description="sliding-mode slip controller"),
)
ESTIMATORS: Mapping[str, EstimatorSpec] = _frozen(
    EstimatorSpec("mlp", "slip_estimator", description="the MLP compiled from ONNX (models/slip_mlp.onnx)"),
    EstimatorSpec("rls", "rls_estimator", description="recursive least squares on the Burckhardt curve"),
    EstimatorSpec("oracle", None, description="no estimator: the plant's true optimal slip"),
)

DEFAULT_PLANT = "quarter_car"
DEFAULT_WHEEL = "wheel"
DEFAULT_RUNWAY = "runway"
DEFAULT_CONTROLLER = "smc"
DEFAULT_ESTIMATOR = "mlp"


def controller(name: str) -> ControllerSpec:
    """The controller ``name``; ValueError naming it and the known ones."""
    try:
        return CONTROLLERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}") from None


def estimator(name: str) -> EstimatorSpec:
    """The built-in estimator ``name``; ValueError naming it and the known ones."""
    try:
        return ESTIMATORS[name]
    except (KeyError, TypeError):
        raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {name!r}") from None


def closed_loop_controllers() -> tuple[str, ...]:
    """Names of the controllers that close the loop (what an estimator can be placed in)."""
    return tuple(n for n, s in CONTROLLERS.items() if s.closed_loop)


def estimator_fmus() -> dict[str, str]:
    """``{estimator name: fmu_sources model}`` of the estimators that are FMUs."""
    return {n: s.fmu_model for n, s in ESTIMATORS.items() if s.fmu_model is not None}


def core_models(plant: str = DEFAULT_PLANT, runway: str = DEFAULT_RUNWAY,
                controller_name: str = DEFAULT_CONTROLLER) -> dict[str, str]:
    """``{instance name: fmu_sources model}`` of the components every braking system has."""
    specs = (PLANTS[plant], RUNWAYS[runway], controller(controller_name))
    return {s.instance: s.fmu_model for s in specs}


def default_record(plant: str = DEFAULT_PLANT, controller_name: str = DEFAULT_CONTROLLER) -> tuple[str, ...]:
    """The ``instance.variable`` outputs a run records besides the connected ones (plant, then controller)."""
    out = []
    for spec in (PLANTS[plant], controller(controller_name)):
        out += [f"{spec.instance}.{v}" for v in spec.record]
    return tuple(out)
