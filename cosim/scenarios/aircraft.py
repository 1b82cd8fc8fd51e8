"""The ``[aircraft]`` table of a scenario (an aircraft landing rollout, cosim/rollout.py) and the built-in
aircraft scenarios. A file looks like::

    name = "737-wet"
    stop_speed = 1.0
    [aircraft]
    model = "737"              # a bundled JSBSim aircraft: 737 or A320 (a whitelist, never a path)
    landing_weight = 60000.0   # kg (optional: the model's empty weight + fuel)
    touchdown_speed = 70.0     # m/s ground speed at brake onset
    flaps = 1.0                # 0-1
    spoilers = 1.0             # 0-1 (ground spoilers / speedbrakes)
    reverse_thrust = false
    braked_wheels = 2          # braked wheels per main gear (each gets the gear's load / braked_wheels)
    wheel_radius = 0.56        # m
    wheel_inertia = 20.0       # kg m2, one wheel with its brake's rotating parts
    actuator_tau = 0.02        # s, brake actuator lag
    torque_rate_max = 6.0e5    # N m / s (0: no rate limit)
    torque_max = 1.2e5         # N m per wheel (also the controller's brake request)
    kp = 3.0                   # the slip controller's gains for this wheel (PI kp, ki; SMC boundary layer)
    ki = 60.0
    smc_eps = 0.2
    [[segments]]               # the runway by distance (until_distance), as any scenario
    surface = "dry_asphalt"
    [[right_segments]]         # optional: the right gear's runway (a split runway); default: segments
    surface = "wet_asphalt"

Validation follows the scenario parser: every problem is collected into one ``ScenarioError``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from optislip.cosim.airframe import AIRCRAFT

__all__ = ["AircraftTable", "parse_aircraft_table", "AIRCRAFT_SCENARIO_SURFACES", "aircraft_scenario_names",
           "DEFAULT_WHEELS"]


@dataclass(frozen=True)
class AircraftTable:
    """The ``[aircraft]`` table (see the module docstring); units SI."""

    model: str = "737"
    landing_weight: float | None = None
    touchdown_speed: float = 70.0
    flaps: float = 1.0
    spoilers: float = 1.0
    reverse_thrust: bool = False
    braked_wheels: int = 2
    wheel_radius: float = 0.56
    wheel_inertia: float = 20.0
    actuator_tau: float = 0.02
    torque_rate_max: float = 6.0e5
    torque_max: float = 1.2e5
    omega_noise_std: float = 0.0
    torque_noise_std: float = 0.0
    seed: int = 0
    # The slip controller's gains for a wheel behind a brake actuator (docs/aircraft.md "Controller gains"). With
    # the quarter car's (kp 10, ki 200, smc_eps 0.05) the SMC onset rings for about a second even at the true
    # optimal slip, and both loops answer the estimate's sample-to-sample jitter fast enough that an estimator
    # which follows the slip sustains a limit cycle; these leave the oracle's distance within 0.2 %.
    kp: float = 3.0
    ki: float = 60.0
    smc_eps: float = 0.2


#: Per bundled aircraft: its landing weight (kg), wheel radius (m), wheel inertia (kg m2), torque limit (N m).
DEFAULT_WHEELS: dict[str, dict[str, float]] = {
    "737": {"landing_weight": 60000.0, "wheel_radius": 0.56, "wheel_inertia": 20.0, "torque_max": 1.2e5},
    "A320": {"landing_weight": 64500.0, "wheel_radius": 0.58, "wheel_inertia": 22.0, "torque_max": 1.25e5},
}

#: (key, lowest, highest) of the numeric keys; None as landing_weight keeps the model's weight.
_RANGES: dict[str, tuple[float, float]] = {
    "landing_weight": (1000.0, 1.0e6), "touchdown_speed": (1.5, 150.0), "flaps": (0.0, 1.0),
    "spoilers": (0.0, 1.0), "wheel_radius": (0.05, 3.0), "wheel_inertia": (1e-3, 1e4), "actuator_tau": (0.0, 10.0),
    "torque_rate_max": (0.0, 1e9), "torque_max": (1.0, 1e8), "omega_noise_std": (0.0, 100.0),
    "torque_noise_std": (0.0, 1e6), "kp": (0.0, 1e3), "ki": (0.0, 1e5), "smc_eps": (1e-4, 10.0),
}
KEYS = tuple(f.name for f in fields(AircraftTable))


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def parse_aircraft_table(table: Any, problems: list[str]) -> AircraftTable | None:
    """The ``[aircraft]`` table as an :class:`AircraftTable`; every problem is appended to ``problems``
    (prefixed ``aircraft.``) and None returned when there is any."""
    if not isinstance(table, dict):
        problems.append(f"aircraft: must be a table, got {_show(table)}")
        return None
    before = len(problems)
    for key in sorted(set(table) - set(KEYS), key=str):
        problems.append(f"aircraft.{_show(key)[1:-1] if isinstance(key, str) else _show(key)}: unknown key"
                        f" (known: {', '.join(KEYS)})")
    model = table.get("model", "737")
    if model not in AIRCRAFT:
        problems.append(f"aircraft.model: must be one of {', '.join(AIRCRAFT)} (bundled JSBSim aircraft), got"
                        f" {_show(model)}")
        model = "737"
    values: dict[str, Any] = {"model": model, **DEFAULT_WHEELS[model]}
    for key, (lo, hi) in _RANGES.items():
        if key not in table:
            continue
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            problems.append(f"aircraft.{key}: must be a finite number in [{lo:g}, {hi:g}], got {_show(v)}")
        else:
            values[key] = float(v)
    if "reverse_thrust" in table:
        if not isinstance(table["reverse_thrust"], bool):
            problems.append(f"aircraft.reverse_thrust: must be true or false, got {_show(table['reverse_thrust'])}")
        else:
            values["reverse_thrust"] = table["reverse_thrust"]
    for key, lo, hi in (("braked_wheels", 1, 8), ("seed", 0, 2**31 - 1)):
        if key in table:
            v = table[key]
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                problems.append(f"aircraft.{key}: must be an integer in [{lo}, {hi}], got {_show(v)}")
            else:
                values[key] = v
    if len(problems) > before:
        return None
    return AircraftTable(**values)


#: The built-in aircraft scenarios' runways: letters -> (surface names, distances where they end, m).
AIRCRAFT_SCENARIO_SURFACES: dict[str, tuple[tuple[str, ...], tuple[float, ...]]] = {
    "D": (("dry_asphalt",), ()),
    "W": (("wet_asphalt",), ()),
    "S": (("snow",), ()),
    "D-W-D": (("dry_asphalt", "wet_asphalt", "dry_asphalt"), (150.0, 400.0)),
    "split": (("dry_asphalt",), ()),  # the right gear on wet asphalt (right_segments)
}
#: Touchdown speed of the built-ins (m/s), within the issue's 65-75 m/s.
BUILTIN_TOUCHDOWN = {"737": 70.0, "A320": 68.0}


def aircraft_scenario_names() -> tuple[str, ...]:
    """``737-D``, ``737-W``, ``737-S``, ``737-D-W-D``, ``737-split`` and the same with ``A320-``."""
    return tuple(f"{m}-{s}" for m in AIRCRAFT for s in AIRCRAFT_SCENARIO_SURFACES)


def builtin_aircraft_dict(name: str) -> dict[str, Any]:
    """The scenario table of built-in aircraft scenario ``name`` (parsed like a file)."""
    model, _, runway = name.partition("-")
    if model not in AIRCRAFT or runway not in AIRCRAFT_SCENARIO_SURFACES:
        raise ValueError(f"unknown aircraft scenario {_show(name)}; built-in: {', '.join(aircraft_scenario_names())}")
    surfaces, ends = AIRCRAFT_SCENARIO_SURFACES[runway]
    segments: list[dict[str, Any]] = []
    for i, s in enumerate(surfaces):
        seg: dict[str, Any] = {"surface": s}
        if i < len(ends):
            seg["until_distance"] = ends[i]
        segments.append(seg)
    data: dict[str, Any] = {"name": name, "v0": BUILTIN_TOUCHDOWN[model], "t_max": 120.0,
                            "aircraft": {"model": model, "touchdown_speed": BUILTIN_TOUCHDOWN[model]},
                            "segments": segments}
    if runway == "split":
        data["right_segments"] = [{"surface": "wet_asphalt"}]
    return data
