"""Braking scenarios: TOML files and the paper's 15 built-in scenarios.

A scenario is a surface schedule (up to 8 segments, one friction family), the initial speed, the pilot's
brake request, the communication step, the vehicle and the sensor noise. A file looks like::

    name = "D-W-S"
    v0 = 80.0                    # m/s (default 80)
    brake_request = 11000.0      # N m, the pilot's Tb (optional, defaults below)
    step = 0.001                 # s, communication step (optional, default 1 ms)
    stop_speed = 1.0             # m/s, the run ends below it (optional, default 1)
    t_max = 300.0                # s, a run that has not stopped by then is an error (optional)
    [vehicle]                    # optional: mass (kg), inertia (kg m2), radius (m), g (m/s2)
    mass = 1600.0
    [sensors]                    # optional: speed_noise_std (m/s), wheel_speed_noise_std (rad/s), seed
    [[segments]]
    surface = "dry_asphalt"      # a named surface, or burckhardt = [c1, c2, c3],
    until_time = 2.0             #   or magic_formula = { B = 10.0, C = 1.9, D = 1.0, E = 0.97 }
    [[segments]]                 # each segment but the last ends at until_time (s) or until_distance (m)
    burckhardt = [0.857, 33.822, 0.347]
    until_distance = 300.0
    [[segments]]
    surface = "snow"

A segment may also give a measured curve: ``curve = "curves/dry.csv"`` (a ``slip,mu`` CSV read with
``common.curve_csv``, relative to the scenario file's folder and inside it: no absolute path, no ``..``, no
symlink out), or the points inline: ``table = { slip = [...], mu = [...] }``. Both become a
``common.friction.Tabulated`` curve (2..64 points, one peak, mu >= 0; friction_model 2 of the plant, which
holds at most ``MAX_TABLES`` distinct tables); all segments of such a scenario are tabulated.

Validation is strict: every problem in a file is collected and reported in one ``ScenarioError`` that
names each key; nothing runs on a broken file. Files are read by ``common.toml_input.read_toml`` (size,
UTF-8, nesting depth, non-regular files). Refused besides wrong types and unknown keys: non-finite numbers,
``v0`` above ``MAX_V0`` (1000 m/s), ``step`` above ``MAX_STEP`` (1 s), friction curves with mu < 0 somewhere
in 0 <= slip <= 1 (``common.friction_check``: a braking tyre would push the car forward), and names outside
``scenario_name_problem``'s whitelist (names become output file names and table rows).

Built-in scenarios (the paper's Section IV): ``D``, ``W``, ``S`` and the twelve three-surface sequences
such as ``D-S-D`` (D dry asphalt, W wet asphalt, S snow). A sequence switches surface at t = 2 s and at
t = 4 s after brake onset (brake onset is t = 0, the start of the run), as time-ended runway segments.

Default brake request Tb (when the scenario gives none), with the steady torque that holds slip λ on a
surface of peak (λ*, μ*): Tw = μ* g (r M + J (1 − λ*)/r) (from J ω̇ = r μ M g − Tw with
ω = v (1 − λ)/r and v̇ = −μ g):
- open loop (controller ``none``): the steady torque that holds the initial surface's λ* — the paper's
  "best performance for the initial surface";
- closed loop (``pi``, ``smc``): twice the steady torque at the dry-asphalt peak for the scenario's
  vehicle (≈ 11 kN m for the paper's), so that the controller has authority on every surface.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Union

from optislip.common import components as registry
from optislip.common.curve_csv import CurveCsvError, curve_path, read_curve_csv
from optislip.common.friction import SURFACES, Burckhardt, MagicFormula, Tabulated, get_surface
from optislip.common.friction_check import negative_friction_problems
from optislip.common.toml_input import TomlInputError, read_toml
from optislip.common.vehicle import Vehicle
from optislip.cosim.scenarios.aircraft import (AircraftTable, aircraft_scenario_names, builtin_aircraft_dict,
                                               parse_aircraft_table)

FrictionCurve = Union[Burckhardt, MagicFormula, Tabulated]

#: The largest number of segments the runway FMU holds.
MAX_SEGMENTS = 8
#: The largest number of distinct friction tables the plant holds (quarter_car table1..table4).
MAX_TABLES = 4
#: Letters of the paper's scenario names.
PAPER_SURFACES: dict[str, str] = {"D": "dry_asphalt", "W": "wet_asphalt", "S": "snow"}
#: Switching instants of the built-in three-surface scenarios, s after brake onset.
PAPER_SWITCH_TIMES: tuple[float, float] = (2.0, 4.0)
#: The paper's 15 scenarios in the order of its Tables II and III.
PAPER_SCENARIOS: tuple[str, ...] = (
    "D", "W", "S", "D-S-D", "S-D-S", "W-D-W", "D-W-D", "W-S-W",
    "S-W-S", "S-W-D", "W-D-S", "D-S-W", "S-D-W", "W-S-D", "D-W-S",
)

CONTROLLERS: tuple[str, ...] = tuple(registry.CONTROLLERS)  # the registry, common/components.py

#: Largest initial speed accepted (m/s): ~3x the speed of sound; a value above it is a typo or an attack.
MAX_V0 = 1000.0
#: Largest communication step accepted (s): the plant's wheel dynamics need steps of milliseconds.
MAX_STEP = 1.0
#: Scenario names reach output file names (CSV, PNG) and Markdown tables: 1-64 letters, digits, ".", "_", "@", "+",
#: '-' and inner spaces, starting with a letter or digit (so never '', '.', '..', a path, an option or a '|').
_NAME_RE = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9 ._@+-]{0,62}[A-Za-z0-9._@+-])?")

_TOP_KEYS = {"name", "v0", "brake_request", "step", "stop_speed", "t_max", "vehicle", "sensors", "segments",
             "aircraft", "right_segments"}
_VEHICLE_KEYS = {"mass", "inertia", "radius", "g"}
_SENSOR_KEYS = {"speed_noise_std", "wheel_speed_noise_std", "seed"}
_SEGMENT_KEYS = {"surface", "burckhardt", "magic_formula", "curve", "table", "until_time", "until_distance"}
_FRICTION_KEYS = ("surface", "burckhardt", "magic_formula", "curve", "table")
_MF_KEYS = ("B", "C", "D", "E")


def scenario_name_problem(name: Any) -> str | None:
    """Why ``name`` is not a valid scenario name (the ONE whitelist of names used in file names), or None."""
    if isinstance(name, str) and _NAME_RE.fullmatch(name):
        return None
    return (f"name: must be 1-64 letters, digits, '.', '_', '-', '@', '+' or inner spaces, starting with a letter or"
            f" digit (it names output files), got {_show(name)}")


def _friction_problems(friction: "FrictionCurve", prefix: str) -> list[str]:
    if isinstance(friction, Tabulated):
        return []  # checked as it was built (Tabulated refuses mu < 0)
    return [f"{prefix}: {p}" for p in negative_friction_problems(friction.model, friction.params)]


class ScenarioError(ValueError):
    """A scenario file or definition with problems; ``problems`` lists each one with its key."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = list(problems)
        shown = self.problems[:MAX_PROBLEMS_SHOWN]
        if len(self.problems) > MAX_PROBLEMS_SHOWN:
            shown.append(f"... and {len(self.problems) - MAX_PROBLEMS_SHOWN} more")
        lines = "\n".join(f"  - {p}" for p in shown)
        super().__init__(f"invalid scenario {source}: {len(self.problems)} problem(s):\n{lines}")


@dataclass(frozen=True)
class Segment:
    """One runway segment: a friction curve in force until a time (s) or a distance (m), or to the end."""

    friction: FrictionCurve
    until_time: float | None = None
    until_distance: float | None = None
    surface: str | None = None  # the surface name when the segment was given by name
    curve: str | None = None  # the CSV path text when the segment was given as a measured curve

    @property
    def end_kind(self) -> int:
        """The runway's ``seg{i}_end_kind`` code: 0 none (last), 1 time, 2 distance."""
        if self.until_time is not None:
            return 1
        if self.until_distance is not None:
            return 2
        return 0

    @property
    def end(self) -> float:
        """The runway's ``seg{i}_end`` value (s or m; 0 for the last segment)."""
        if self.until_time is not None:
            return float(self.until_time)
        if self.until_distance is not None:
            return float(self.until_distance)
        return 0.0


@dataclass(frozen=True)
class Sensors:
    """Sensor noise of the plant's measured outputs (standard deviations; seed of the deterministic noise)."""

    speed_noise_std: float = 0.0  # m/s
    wheel_speed_noise_std: float = 0.0  # rad/s
    seed: int = 0


@dataclass(frozen=True)
class Scenario:
    """A braking scenario (see the module docstring)."""

    name: str
    segments: tuple[Segment, ...]
    v0: float = 80.0
    brake_request: float | None = None  # N m; None → ``default_brake_request(controller)``
    step: float = 1e-3
    stop_speed: float = 1.0
    t_max: float = 300.0
    vehicle: Vehicle = field(default_factory=Vehicle)
    sensors: Sensors = field(default_factory=Sensors)
    source: str | None = None  # the file it came from, if any
    # an aircraft landing rollout (cosim/rollout.py): the [aircraft] table, the right gear's runway if split
    aircraft: "AircraftTable | None" = None
    right_segments: tuple[Segment, ...] = ()

    def __post_init__(self) -> None:
        problems = _check_values(self)
        if problems:
            raise ScenarioError(self.source or repr(self.name), problems)

    @property
    def friction_model(self) -> int:
        """The plant's ``friction_model`` (0 Burckhardt, 1 Magic Formula, 2 tabulated); one family per scenario."""
        return self.segments[0].friction.model

    @property
    def tables(self) -> tuple[Tabulated, ...]:
        """The distinct tabulated curves of the segments, in order of first use (the plant's table1, table2, ...)."""
        out: list[Tabulated] = []
        for seg in self.segments:
            if isinstance(seg.friction, Tabulated) and seg.friction not in out:
                out.append(seg.friction)
        return tuple(out)

    def brake_torque_request(self, controller: str) -> float:
        """The pilot's Tb for ``controller`` (``none``, ``pi``, ``smc``): the file's value or the default."""
        if self.brake_request is not None:
            return float(self.brake_request)
        return default_brake_request(self, controller)

    def surface_at(self, t: float, x: float) -> FrictionCurve:
        """The friction curve in force at time ``t`` (s) and position ``x`` (m) for a forward-moving run.

        Mirrors the runway FMU for a monotone run: segment i ends once t ≥ its end time or x ≥ its end
        distance (the index only moves forward; for a run t and x only grow, so this stateless form agrees).
        """
        for seg in self.segments:
            if seg.until_time is not None and t >= seg.until_time:
                continue
            if seg.until_distance is not None and x >= seg.until_distance:
                continue
            return seg.friction
        return self.segments[-1].friction

    def with_(self, **changes: Any) -> "Scenario":
        """A copy with fields replaced (validated again)."""
        return replace(self, **changes)


def steady_torque(friction: FrictionCurve, vehicle: Vehicle) -> float:
    """The wheel torque (N m) that holds the slip at the curve's peak: μ* g (r M + J (1 − λ*)/r)."""
    lam, mu = friction.peak()
    return float(mu * vehicle.g * (vehicle.radius * vehicle.mass + vehicle.inertia * (1.0 - lam) / vehicle.radius))


def default_brake_request(scenario: Scenario, controller: str) -> float:
    """Default Tb (N m): open loop, the initial surface's steady peak torque; closed loop, twice dry asphalt's."""
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {_show(controller)}")
    if controller == "none":
        return steady_torque(scenario.segments[0].friction, scenario.vehicle)
    return 2.0 * steady_torque(get_surface("dry_asphalt"), scenario.vehicle)


# --------------------------------------------------------------------------------------------------------
# Built-in scenarios


def paper_scenario(name: str) -> Scenario:
    """One of the paper's 15 scenarios (``D``, ``W``, ``S``, ``D-S-D``, ...), switching at 2 s and 4 s."""
    letters = name.split("-")
    if name not in PAPER_SCENARIOS:
        raise ValueError(f"unknown built-in scenario {_show(name)}; built-in: {', '.join(PAPER_SCENARIOS)}")
    segments = []
    for i, letter in enumerate(letters):
        surface = PAPER_SURFACES[letter]
        until = PAPER_SWITCH_TIMES[i] if i < len(letters) - 1 else None
        segments.append(Segment(get_surface(surface), until_time=until, surface=surface))
    return Scenario(name=name, segments=tuple(segments))


def builtin_names() -> tuple[str, ...]:
    """Names of the built-in scenarios."""
    return PAPER_SCENARIOS


# --------------------------------------------------------------------------------------------------------
# Files


def load_scenario(spec: "str | Path | Scenario") -> Scenario:
    """A scenario from a built-in name, a TOML file path, or a ``Scenario`` (returned as is).

    Raises ``ScenarioError`` (a ``ValueError``) listing every problem of a broken file, ``ValueError`` for
    a name that is neither built in nor an existing file.
    """
    if isinstance(spec, Scenario):
        return spec
    if isinstance(spec, str) and spec in PAPER_SCENARIOS:
        return paper_scenario(spec)
    if isinstance(spec, str) and spec in aircraft_scenario_names():
        return scenario_from_dict(builtin_aircraft_dict(spec), source=f"built-in {spec}")
    path = Path(spec)
    if path.exists():  # a directory, FIFO, ... is refused by name in scenario_from_file
        return scenario_from_file(path)
    raise ValueError(
        f"scenario {str(spec)!r} is neither a built-in name ({', '.join(PAPER_SCENARIOS + aircraft_scenario_names())})"
        " nor an existing file"
    )


def scenario_from_file(path: str | Path) -> Scenario:
    """Parse and validate a TOML scenario file (see the module docstring)."""
    path = Path(path)
    try:
        data = read_toml(path, "scenario file")
    except TomlInputError as exc:
        raise ScenarioError(str(path), [str(exc)]) from None
    return scenario_from_dict(data, source=str(path), default_name=path.stem, base=path.parent)


#: Problems listed in a ScenarioError's message (all are in its ``problems``).
MAX_PROBLEMS_SHOWN = 20
#: Longest rendering of a bad value in a message (a hostile file may hold a megabyte-long string).
MAX_SHOWN_CHARS = 80


def _show(value: Any) -> str:
    """``repr(value)``, shortened to ``MAX_SHOWN_CHARS`` (messages name the value, not all of it)."""
    text = repr(value)
    return text if len(text) <= MAX_SHOWN_CHARS else f"{text[:MAX_SHOWN_CHARS]}... ({len(text)} characters)"


def _key(key: str) -> str:
    """A key from the file as shown in a message: as is when it is a plain word, else quoted and shortened."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]{1,40}", key) else _show(key)


def _is_number(value: Any) -> bool:
    """A finite int or float (not a bool); a TOML integer too large for a float (9**400) is not."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def scenario_from_dict(data: dict[str, Any], *, source: str = "<dict>", default_name: str = "scenario",
                       base: Path | None = None) -> Scenario:
    """Validate a parsed scenario table; one ``ScenarioError`` lists every problem with its key.

    ``base``: the folder that ``curve`` paths are relative to (the scenario file's); None refuses them.
    """
    problems: list[str] = []
    if not isinstance(data, dict):
        raise ScenarioError(source, [f"a scenario must be a table, got {type(data).__name__}"])
    for key in sorted(set(data) - _TOP_KEYS):
        problems.append(f"{_key(key)}: unknown key (known: {', '.join(sorted(_TOP_KEYS))})")

    name = data.get("name", default_name)
    name_problem = scenario_name_problem(name)
    if name_problem:
        problems.append(name_problem + ("" if "name" in data else " (the file's stem; set name = \"...\")"))
        name = "scenario"

    def positive(key: str, table: dict[str, Any], prefix: str = "") -> float | None:
        if key not in table:
            return None
        value = table[key]
        if not _is_number(value) or value <= 0:
            problems.append(f"{prefix}{key}: must be a positive finite number, got {_show(value)}")
            return None
        return float(value)

    def non_negative(key: str, table: dict[str, Any], prefix: str) -> float | None:
        if key not in table:
            return None
        value = table[key]
        if not _is_number(value) or value < 0:
            problems.append(f"{prefix}{key}: must be a finite number >= 0, got {_show(value)}")
            return None
        return float(value)

    top: dict[str, Any] = {}
    for key in ("v0", "brake_request", "step", "stop_speed", "t_max"):
        value = positive(key, data)
        if value is not None:
            top[key] = value
    problems += _limit_problems(top.get("v0"), top.get("step"))
    if "v0" in top and top["v0"] <= top.get("stop_speed", 1.0):
        problems.append(f"v0: must exceed stop_speed ({top.get('stop_speed', 1.0)}), got {_show(top['v0'])}")

    vehicle = Vehicle()
    if "vehicle" in data:
        table = data["vehicle"]
        if not isinstance(table, dict):
            problems.append(f"vehicle: must be a table, got {_show(table)}")
        else:
            for key in sorted(set(table) - _VEHICLE_KEYS):
                problems.append(f"vehicle.{_key(key)}: unknown key (known: {', '.join(sorted(_VEHICLE_KEYS))})")
            values = {k: positive(k, table, "vehicle.") for k in _VEHICLE_KEYS if k in table}
            vehicle = replace(vehicle, **{k: v for k, v in values.items() if v is not None})

    sensors = Sensors()
    if "sensors" in data:
        table = data["sensors"]
        if not isinstance(table, dict):
            problems.append(f"sensors: must be a table, got {_show(table)}")
        else:
            for key in sorted(set(table) - _SENSOR_KEYS):
                problems.append(f"sensors.{_key(key)}: unknown key (known: {', '.join(sorted(_SENSOR_KEYS))})")
            changes: dict[str, Any] = {}
            for key in ("speed_noise_std", "wheel_speed_noise_std"):
                value = non_negative(key, table, "sensors.")
                if value is not None:
                    changes[key] = value
            if "seed" in table:
                seed = table["seed"]
                if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31:
                    problems.append(f"sensors.seed: must be an integer in [0, 2**31), got {_show(seed)}")
                else:
                    changes["seed"] = seed
            sensors = replace(sensors, **changes)

    segments: list[Segment] = []
    raw_segments = data.get("segments")
    if raw_segments is None:
        problems.append("segments: missing (at least one [[segments]] table is required)")
    elif not isinstance(raw_segments, list) or not raw_segments:
        problems.append(f"segments: must be a non-empty array of tables, got {_show(raw_segments)}")
    else:
        if len(raw_segments) > MAX_SEGMENTS:
            problems.append(f"segments: at most {MAX_SEGMENTS} segments (the runway's size), got {len(raw_segments)}")
        last = len(raw_segments) - 1
        for i, seg in enumerate(raw_segments):
            parsed = _parse_segment(seg, i, i == last, problems, base)
            if parsed is not None:
                segments.append(parsed)
        if len(segments) == len(raw_segments):
            _check_schedule(segments, problems)

    aircraft = None
    right: list[Segment] = []
    if "aircraft" in data:
        aircraft = parse_aircraft_table(data["aircraft"], problems)
        if aircraft is not None:
            if "v0" not in top:
                top["v0"] = aircraft.touchdown_speed
            elif top["v0"] != aircraft.touchdown_speed and "touchdown_speed" in data["aircraft"]:
                problems.append(f"v0: must equal aircraft.touchdown_speed ({aircraft.touchdown_speed:g}) or be left"
                                f" out, got {_show(top['v0'])}")
            else:
                aircraft = replace(aircraft, touchdown_speed=top["v0"])
            if not 1e-4 <= top.get("step", 1e-3) <= 0.02:
                problems.append(f"step: an aircraft rollout needs 1e-4 <= step <= 0.02 s (JSBSim's gear), got"
                                f" {_show(top['step'])}")
    if "right_segments" in data:
        raw_right = data["right_segments"]
        if "aircraft" not in data:
            problems.append("right_segments: only for an aircraft rollout (an [aircraft] table)")
        elif not isinstance(raw_right, list) or not raw_right or len(raw_right) > MAX_SEGMENTS:
            problems.append(f"right_segments: must be an array of 1-{MAX_SEGMENTS} tables, got {_show(raw_right)}")
        else:
            for i, seg in enumerate(raw_right):
                sub: list[str] = []
                parsed = _parse_segment(seg, i, i == len(raw_right) - 1, sub)
                problems += [("right_" + p) if p.startswith("segments") else p for p in sub]
                if parsed is not None:
                    right.append(parsed)
            if len(right) == len(raw_right):
                sub = []
                _check_schedule(right, sub)
                problems += [("right_" + p) if p.startswith("segments") else p for p in sub]
            if segments and right and right[0].friction.model != segments[0].friction.model:
                problems.append("right_segments: must use the friction family of segments (one per run)")

    if problems:
        raise ScenarioError(source, problems)
    return Scenario(name=name, segments=tuple(segments), vehicle=vehicle, sensors=sensors, source=source,
                    aircraft=aircraft, right_segments=tuple(right), **top)


def _table_friction(value: Any, key: str, problems: list[str]) -> Tabulated | None:
    """The inline ``table = { slip = [...], mu = [...] }`` of a segment, or None and a problem."""
    if not isinstance(value, dict) or set(value) != {"slip", "mu"} or not all(
            isinstance(value[k], list) and all(_is_number(v) for v in value[k]) for k in ("slip", "mu")):
        problems.append(f"{key}: must be a table {{ slip = [...], mu = [...] }} of two lists of finite numbers, "
                        f"got {_show(value)}")
        return None
    try:
        return Tabulated(tuple(float(v) for v in value["slip"]), tuple(float(v) for v in value["mu"]), source=key)
    except ValueError as exc:
        problems.append(f"{key}: {exc}")
        return None


def _curve_friction(value: Any, key: str, base: Path | None, problems: list[str]) -> Tabulated | None:
    """The measured curve of a segment's ``curve = "file.csv"``, as a table; or None and a problem."""
    if base is None:
        problems.append(f"{key}: a measured curve needs a scenario file (its path is relative to the file's folder)")
        return None
    target = curve_path(value, base, key, "scenario file", problems)
    if target is None:
        return None
    try:
        measured = read_curve_csv(target)
    except CurveCsvError as exc:
        problems.append(f"{key} = {_show(value)}: {exc}")
        return None
    try:
        return Tabulated.from_curve(measured)
    except ValueError as exc:
        problems.append(f"{key} = {_show(value)}: {exc}")
        return None


def _parse_segment(seg: Any, i: int, is_last: bool, problems: list[str], base: Path | None = None) -> Segment | None:
    prefix = f"segments[{i}]."
    if not isinstance(seg, dict):
        problems.append(f"segments[{i}]: must be a table, got {_show(seg)}")
        return None
    ok = True
    for key in sorted(set(seg) - _SEGMENT_KEYS):
        problems.append(f"{prefix}{_key(key)}: unknown key (known: {', '.join(sorted(_SEGMENT_KEYS))})")
        ok = False
    given = [k for k in _FRICTION_KEYS if k in seg]
    friction: FrictionCurve | None = None
    if len(given) != 1:
        problems.append(
            f"{prefix}surface: give exactly one of {', '.join(_FRICTION_KEYS)}"
            f" (got {', '.join(given) if given else 'none'})"
        )
        ok = False
    elif given[0] in ("curve", "table"):
        friction = (_curve_friction(seg["curve"], f"{prefix}curve", base, problems) if given[0] == "curve"
                    else _table_friction(seg["table"], f"{prefix}table", problems))
        ok = ok and friction is not None
    elif given[0] == "surface":
        try:
            friction = get_surface(seg["surface"])
        except ValueError:
            problems.append(f"{prefix}surface: unknown surface {_show(seg['surface'])} (known: {', '.join(SURFACES)})")
            ok = False
    elif given[0] == "burckhardt":
        value = seg["burckhardt"]
        if not isinstance(value, list) or len(value) != 3 or not all(_is_number(v) for v in value):
            problems.append(f"{prefix}burckhardt: must be [c1, c2, c3] (three finite numbers), got {_show(value)}")
            ok = False
        else:
            try:
                friction = Burckhardt(*(float(v) for v in value))
            except ValueError as exc:
                problems.append(f"{prefix}burckhardt: {exc}")
                ok = False
    else:
        value = seg["magic_formula"]
        if not isinstance(value, dict) or set(value) != set(_MF_KEYS) or not all(_is_number(v) for v in value.values()):
            problems.append(
                f"{prefix}magic_formula: must be a table with the numbers B, C, D, E and nothing else, got {_show(value)}"
            )
            ok = False
        else:
            try:
                friction = MagicFormula(*(float(value[k]) for k in _MF_KEYS))
            except ValueError as exc:
                problems.append(f"{prefix}magic_formula: {exc}")
                ok = False

    ends = [k for k in ("until_time", "until_distance") if k in seg]
    until_time = until_distance = None
    if is_last:
        if ends:
            problems.append(f"{prefix}{ends[0]}: the last segment lasts to the end and takes no until_time/until_distance")
            ok = False
    elif len(ends) != 1:
        problems.append(
            f"{prefix}until_time: every segment but the last needs exactly one of until_time, until_distance"
            f" (got {', '.join(ends) if ends else 'neither'})"
        )
        ok = False
    else:
        value = seg[ends[0]]
        if not _is_number(value) or value <= 0:
            problems.append(f"{prefix}{ends[0]}: must be a positive number, got {_show(value)}")
            ok = False
        elif ends[0] == "until_time":
            until_time = float(value)
        else:
            until_distance = float(value)
    if friction is not None:
        bad = _friction_problems(friction, f"segments[{i}].{given[0]}")
        if bad:
            problems.extend(bad)
            ok = False
    if not ok or friction is None:
        return None
    return Segment(friction, until_time=until_time, until_distance=until_distance, surface=seg.get("surface"),
                   curve=seg.get("curve"))


def _check_schedule(segments: list[Segment], problems: list[str]) -> None:
    """Ends increase within each kind; one friction family."""
    families = {s.friction.model for s in segments}
    if len(families) > 1:
        problems.append(
            "segments: all segments must use one friction family (Burckhardt, Magic Formula, or tabulated: curve /"
            " table), the plant's friction_model is fixed for a run"
        )
    problems += _table_count_problems(segments)
    for kind, attr in (("until_time", "until_time"), ("until_distance", "until_distance")):
        previous: tuple[int, float] | None = None
        for i, seg in enumerate(segments):
            value = getattr(seg, attr)
            if value is None:
                continue
            if previous is not None and value <= previous[1]:
                problems.append(
                    f"segments[{i}].{kind}: ends must increase, got {_show(value)} after segments[{previous[0]}].{kind}"
                    f" = {_show(previous[1])}"
                )
            previous = (i, value)


def _table_count_problems(segments: Any) -> list[str]:
    """At most MAX_TABLES distinct tabulated curves (the plant's table parameters)."""
    tables: list[Tabulated] = []
    for seg in segments:
        if isinstance(seg.friction, Tabulated) and seg.friction not in tables:
            tables.append(seg.friction)
    if len(tables) > MAX_TABLES:
        return [f"segments: {len(tables)} distinct tabulated curves: the plant holds at most {MAX_TABLES}"]
    return []


def _limit_problems(v0: Any, step: Any) -> list[str]:
    """The documented maxima: v0 <= MAX_V0, step <= MAX_STEP (positive/finite is checked beside)."""
    problems = []
    if _is_number(v0) and v0 > MAX_V0:
        problems.append(f"v0: must be at most {MAX_V0:g} m/s, got {_show(v0)}")
    if _is_number(step) and step > MAX_STEP:
        problems.append(f"step: must be at most {MAX_STEP:g} s, got {_show(step)}")
    return problems


def _check_values(s: Scenario) -> list[str]:
    """Checks of a constructed Scenario (also guards scenarios built in code)."""
    problems = []
    name_problem = scenario_name_problem(s.name)
    if name_problem:
        problems.append(name_problem)
    for key in ("v0", "step", "stop_speed", "t_max"):
        value = getattr(s, key)
        if not _is_number(value) or value <= 0:
            problems.append(f"{key}: must be a positive finite number, got {_show(value)}")
    problems += _limit_problems(s.v0, s.step)
    if s.brake_request is not None and (not _is_number(s.brake_request) or s.brake_request <= 0):
        problems.append(f"brake_request: must be a positive number, got {_show(s.brake_request)}")
    if not s.segments:
        problems.append("segments: at least one segment is required")
    elif len(s.segments) > MAX_SEGMENTS:
        problems.append(f"segments: at most {MAX_SEGMENTS} segments, got {len(s.segments)}")
    elif len({seg.friction.model for seg in s.segments}) > 1:
        problems.append("segments: all segments must use one friction family")
    elif s.segments[-1].end_kind != 0 or any(seg.end_kind == 0 for seg in s.segments[:-1]):
        problems.append("segments: every segment but the last needs an end, the last none")
    else:
        problems += _table_count_problems(s.segments)
    for key in ("mass", "inertia", "radius", "g"):
        value = getattr(s.vehicle, key)
        if not _is_number(value) or value <= 0:
            problems.append(f"vehicle.{key}: must be a positive number, got {_show(value)}")
    for i, seg in enumerate(s.segments):
        problems += _friction_problems(seg.friction, f"segments[{i}]")
    return problems


ScenarioLike = Union[str, Path, Scenario]
SurfaceSchedule = Callable[[float, float], FrictionCurve]
