"""The closed-loop braking system as data: components, connections, step and coupling order.

One ``System`` object describes a run completely; our master (``cosim.master``) executes it, and the
same object is what an SSP writer or another master (libcosim) needs: each component is (instance name,
FMU path, start values of its parameters and inputs), each connection joins an output to an input.

The instances of a braking system (docs/contracts.md, "The closed loop")::

    plant       quarter_car       outputs v, omega, x, slip, mu, v_meas, omega_meas, slip_opt_true, stopped
    runway      runway            input x; outputs c1 c2 c3 (Burckhardt) or mf_B mf_C mf_D mf_E (Magic
                                  Formula): the surface in force, wired to the plant's inputs of that name
    estimator   slip_estimator | rls_estimator | a drop-in FMU (absent for the oracle)
    controller  slip_controller   inputs slip, slip_ref, brake_request (a start value), v; output brake_torque

Gauss-Seidel order ``("plant", "runway", "estimator", "controller")``: at each communication point the
master reads the outputs of the instances in this order, setting each instance's inputs from sources
already read at this point just before reading its outputs, and the remaining inputs (whose sources come
later: plant brake_torque and friction, estimator brake_torque) after the last read; then every instance
steps. That is exactly the contracts' sequence runway → estimator → controller → plant + estimator torque.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from optislip.common import components as registry

StartValue = float | int | bool

COUPLINGS = ("gauss-seidel", "jacobi")

#: Friction outputs of the runway, in the plant input order.
FRICTION_SIGNALS: tuple[str, ...] = ("c1", "c2", "c3", "mf_B", "mf_C", "mf_D", "mf_E")
#: The runway output that names the plant's friction table in force (friction_model 2).
TABLE_SIGNALS: tuple[str, ...] = ("table_index",)


@dataclass(frozen=True)
class Component:
    """One FMU instance: its name in the system, its FMU file and the start values set before initialisation."""

    name: str
    fmu: Path
    start_values: Mapping[str, StartValue] = field(default_factory=dict)
    role: str = ""  # "plant", "runway", "controller", "estimator" (free text for other systems)


@dataclass(frozen=True)
class Connection:
    """Output ``source`` = (instance, variable) feeds input ``target`` = (instance, variable)."""

    source: tuple[str, str]
    target: tuple[str, str]


@dataclass(frozen=True)
class System:
    """A co-simulation system (see the module docstring).

    ``order`` is the Gauss-Seidel order of output reads; ``coupling`` selects ``gauss-seidel`` (default) or
    ``jacobi`` (every input from the previous communication point, as libcosim's fixed-step algorithm);
    the run stops when the Boolean output ``stop_signal`` becomes true, or at ``stop_time``.
    """

    name: str
    components: tuple[Component, ...]
    connections: tuple[Connection, ...]
    step: float = 1e-3
    stop_time: float = 300.0
    order: tuple[str, ...] = ()
    coupling: str = "gauss-seidel"
    stop_signal: tuple[str, str] | None = ("plant", "stopped")
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [c.name for c in self.components]
        problems = []
        if len(set(names)) != len(names):
            problems.append(f"component names must be unique, got {names}")
        if self.coupling not in COUPLINGS:
            problems.append(f"coupling must be one of {COUPLINGS}, got {self.coupling!r}")
        for key in ("step", "stop_time"):
            if not _positive_finite(getattr(self, key)):
                problems.append(f"{key} must be a finite number > 0 s, got {getattr(self, key)!r}")
        for comp in self.components:
            for var, value in dict(comp.start_values).items():
                if isinstance(value, numbers.Real) and not isinstance(value, bool) and not math.isfinite(value):
                    problems.append(f"start value {comp.name}.{var} = {value!r}: expected a finite number")
        order = self.order or tuple(names)
        if sorted(order) != sorted(names):
            problems.append(f"order {list(order)} must list every component {names} once")
        targets = [c.target for c in self.connections]
        if len(set(targets)) != len(targets):
            problems.append("an input may be fed by one connection only")
        for conn in self.connections:
            for end in (conn.source, conn.target):
                if end[0] not in names:
                    problems.append(f"connection {conn.source} -> {conn.target}: unknown component {end[0]!r}")
        if self.stop_signal is not None and self.stop_signal[0] not in names:
            problems.append(f"stop_signal {self.stop_signal}: unknown component")
        if problems:
            raise ValueError("invalid system: " + "; ".join(problems))
        if not self.order:
            object.__setattr__(self, "order", tuple(names))

    def component(self, name: str) -> Component:
        """The component called ``name``."""
        for c in self.components:
            if c.name == name:
                return c
        raise KeyError(f"no component {name!r} in system {self.name!r}; components: {[c.name for c in self.components]}")

    def with_coupling(self, coupling: str) -> "System":
        """The same system under another coupling scheme."""
        from dataclasses import replace

        return replace(self, coupling=coupling)


def _positive_finite(value: Any) -> bool:
    """Whether ``value`` is a real number, finite and > 0 (booleans and strings are not)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return False
    return math.isfinite(value) and value > 0


# --------------------------------------------------------------------------------------------------------
# The braking system of a scenario


# Read from the component registries (common/components.py), never listed here.
CONTROLLER_MODES = {name: spec.mode for name, spec in registry.CONTROLLERS.items()}
BUILTIN_ESTIMATORS = tuple(registry.ESTIMATORS)
_ESTIMATOR_FMUS = registry.estimator_fmus()


def runway_start_values(scenario: Any) -> dict[str, StartValue]:
    """The runway FMU's parameters for the scenario's segments (docs/contracts.md, "runway FMU")."""
    values: dict[str, StartValue] = {"n_segments": len(scenario.segments)}
    tables = list(scenario.tables)
    for i, seg in enumerate(scenario.segments, start=1):
        values[f"seg{i}_model"] = int(seg.friction.model)
        if seg.friction.model == 2:  # the curve is the plant's table seg{i}_table
            values[f"seg{i}_table"] = tables.index(seg.friction) + 1
            p: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
        else:
            p = seg.friction.params
        for j in range(4):
            values[f"seg{i}_p{j + 1}"] = float(p[j])
        values[f"seg{i}_end_kind"] = seg.end_kind
        values[f"seg{i}_end"] = seg.end
    return values


def plant_table_values(tables: Any) -> dict[str, StartValue]:
    """The plant's friction-table parameters (``table<k>_points``, ``table<k>_slip_<i>``, ``table<k>_mu_<i>``)
    for up to four ``Tabulated`` curves, table k = ``tables[k - 1]`` (quarter_car model.toml)."""
    values: dict[str, StartValue] = {}
    for k, table in enumerate(tables, start=1):
        values[f"table{k}_points"] = len(table.slip_points)
        for i, (s, m) in enumerate(zip(table.slip_points, table.mu_points), start=1):
            values[f"table{k}_slip_{i}"] = float(s)
            values[f"table{k}_mu_{i}"] = float(m)
    return values


def braking_system(
    scenario: Any,
    *,
    controller: str = "smc",
    estimator: str | Path = "mlp",
    fmi_version: int = 2,
    fmus: Mapping[str, Path] | None = None,
    coupling: str = "gauss-seidel",
    controller_params: Mapping[str, StartValue] | None = None,
    estimator_params: Mapping[str, StartValue] | None = None,
    cache_dir: Path | None = None,
    log: Any = None,
    observers: tuple[str, ...] = (),
) -> System:
    """The closed-loop (or open-loop) system of ``scenario`` (a ``cosim.scenarios.Scenario``).

    ``controller``: ``none`` (open loop: pass-through of the pilot's Tb), ``pi`` or ``smc``.
    ``estimator``: ``mlp`` (slip_estimator FMU), ``rls`` (rls_estimator FMU), ``oracle`` (no estimator;
    the set-point is the plant's ``slip_opt_true``) or the path of any FMU with the estimator interface.
    ``fmus`` maps model names (``quarter_car``, ``runway``, ``slip_controller``, ``slip_estimator``,
    ``rls_estimator``) to FMU files; missing ones are built on first use (``cosim.fmus.ensure_fmus``).
    ``observers`` (open loop only): more estimators (``mlp``/``rls``) run alongside as instances
    ``estimator_<name>`` on the same measurements, outputs unused: the open-loop plant does not depend on
    any estimate, so one run scores several estimators exactly as separate runs would.
    """
    if controller not in CONTROLLER_MODES:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLER_MODES)}, got {controller!r}")
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    est_name = str(estimator)
    drop_in: Path | None = None
    if est_name not in BUILTIN_ESTIMATORS:
        drop_in = Path(estimator)
        if drop_in.suffix.lower() != ".fmu" or not drop_in.is_file():
            raise ValueError(
                f"estimator must be mlp, rls, oracle or the path of an existing .fmu file, got {est_name!r}"
            )
    if observers and controller != "none":
        raise ValueError(f"observer estimators need the open loop (controller none), got controller {controller!r}")
    for obs in observers:
        if obs not in _ESTIMATOR_FMUS or obs == est_name:
            raise ValueError(f"observers must be mlp or rls, other than the estimator {est_name!r}; got {obs!r}")
    needed = list(registry.core_models(controller_name=controller).values())
    for e in (est_name, *observers):
        if e in _ESTIMATOR_FMUS:
            needed.append(_ESTIMATOR_FMUS[e])
    paths = dict(fmus or {})
    missing = [n for n in needed if n not in paths]
    if missing:
        paths.update(_ensure(missing, fmi_version, cache_dir, log))

    veh = scenario.vehicle
    sensors = scenario.sensors
    first = scenario.segments[0].friction
    plant_start: dict[str, StartValue] = {
        "mass": veh.mass,
        "inertia": veh.inertia,
        "radius": veh.radius,
        "g": veh.g,
        "v0": scenario.v0,
        "slip0": 0.0,
        "stop_speed": scenario.stop_speed,
        "friction_model": int(scenario.friction_model),
        "speed_noise_std": sensors.speed_noise_std,
        "wheel_speed_noise_std": sensors.wheel_speed_noise_std,
        "noise_seed": int(sensors.seed),
        "brake_torque": 0.0,
    }
    # The friction inputs start at the first segment so that the outputs read at t = 0 (slip_opt_true)
    # already describe the scenario's surface, not the model's default one.
    if first.model == 2:
        plant_start.update(plant_table_values(scenario.tables))
        plant_start["table_index"] = 1.0  # the first segment's curve is the first table
    else:
        names = ("c1", "c2", "c3") if first.model == 0 else ("mf_B", "mf_C", "mf_D", "mf_E")
        plant_start.update({n: float(v) for n, v in zip(names, first.params)})

    ctrl_start: dict[str, StartValue] = {
        "mode": CONTROLLER_MODES[controller],
        "brake_request": scenario.brake_torque_request(controller),
    }
    ctrl_start.update(controller_params or {})

    components = [
        Component("plant", Path(paths["quarter_car"]), plant_start, role="plant"),
        Component("runway", Path(paths["runway"]), runway_start_values(scenario), role="runway"),
    ]
    connections = [Connection(("plant", "x"), ("runway", "x"))]
    # Only the family in use is wired (the plant's friction_model is fixed for the run; the other family's
    # inputs keep their start values), which saves four transfers per step.
    family = FRICTION_SIGNALS[:3] if first.model == 0 else FRICTION_SIGNALS[3:] if first.model == 1 else TABLE_SIGNALS
    connections += [Connection(("runway", s), ("plant", s)) for s in family]
    order = ["plant", "runway"]
    est_start: dict[str, StartValue] = {"mass": veh.mass, "inertia": veh.inertia, "radius": veh.radius, "g": veh.g}
    est_start.update(estimator_params or {})

    def add_estimator(instance: str, path: Path) -> None:
        components.append(Component(instance, path, est_start, role="estimator"))
        connections.extend([
            Connection(("plant", "v_meas"), (instance, "v_meas")),
            Connection(("plant", "omega_meas"), (instance, "omega_meas")),
            Connection(("controller", "brake_torque"), (instance, "brake_torque")),
        ])
        order.append(instance)

    if est_name == "oracle":
        slip_ref_source = ("plant", "slip_opt_true")
    else:
        add_estimator("estimator", drop_in if drop_in is not None else Path(paths[_ESTIMATOR_FMUS[est_name]]))
        slip_ref_source = ("estimator", "slip_opt_hat")
    for obs in observers:
        add_estimator(f"estimator_{obs}", Path(paths[_ESTIMATOR_FMUS[obs]]))
    components.append(Component("controller", Path(paths["slip_controller"]), ctrl_start, role="controller"))
    connections += [
        Connection(("plant", "slip"), ("controller", "slip")),
        Connection(slip_ref_source, ("controller", "slip_ref")),
        Connection(("plant", "v"), ("controller", "v")),
        Connection(("controller", "brake_torque"), ("plant", "brake_torque")),
    ]
    order.append("controller")
    return System(
        name=scenario.name,
        components=tuple(components),
        connections=tuple(connections),
        step=scenario.step,
        stop_time=scenario.t_max,
        order=tuple(order),
        coupling=coupling,
        stop_signal=("plant", "stopped"),
        metadata={"scenario": scenario.name, "controller": controller, "estimator": est_name, "fmi_version": fmi_version},
    )


def _ensure(names: list[str], fmi_version: int, cache_dir: Path | None, log: Any) -> dict[str, Path]:
    """Build (or take from the cache) the project's FMUs."""
    from optislip.cosim.fmus import ensure_fmus

    return {k: Path(v) for k, v in ensure_fmus(names, fmi_version, cache_dir=cache_dir, log=log).items()}
