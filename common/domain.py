"""The operating domain of an estimator: a TOML file naming your tyres, vehicles, speeds, sensors, controllers.

``load_domain(path)`` reads the file with :func:`optislip.common.toml_input.read_toml`, checks every key and
raises one :class:`DomainError` listing every problem (key path, value, what was expected). Measured
surfaces (``csv = "curves/x.csv"``) are read with :func:`optislip.common.curve_csv.read_curve_csv` and
fitted with :func:`optislip.common.friction_fit.fit_curve`; their paths are relative to the domain file's
folder and must stay inside it (no absolute path, no ``..``, no symlink leading out). Format and limits:
docs/domain.md; the example: examples/domain/.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from optislip.common.components import CONTROLLERS
from optislip.common.curve_csv import MAX_PATH_CHARS as CURVE_PATH_CHARS
from optislip.common.curve_csv import CurveCsvError, MeasuredCurve, curve_path, read_curve_csv
from optislip.common.friction import Burckhardt, MagicFormula
from optislip.common.friction_check import negative_friction_problems
from optislip.common.friction_fit import FitReport, fit_curve
from optislip.common.toml_input import TomlInputError, read_toml
from optislip.common.vehicle import Vehicle

__all__ = ["Domain", "DomainSurface", "DomainError", "load_domain", "domain_from_data", "MAX_SURFACES",
           "MAX_SAMPLES_PER_SURFACE", "MAX_RELATIVE_SPREAD", "LIMITS"]

#: Most surfaces in one domain (each measured one is read and fitted at load time, ~0.1 s each).
MAX_SURFACES = 64
#: Most samples drawn around one surface.
MAX_SAMPLES_PER_SURFACE = 100_000
#: Largest relative spread of the sampled parameters (+-50 %: beyond it the family's shape changes).
MAX_RELATIVE_SPREAD = 0.5
#: Longest CSV path string accepted (characters): the one limit of common/curve_csv.py.
MAX_PATH_CHARS = CURVE_PATH_CHARS
#: (key, unit, upper limit) of the physical ranges: an aircraft main wheel carries up to ~30 t, lands at
#: up to ~90 m/s; the upper limits only catch unit errors (g for kg, km/h for m/s x 10).
LIMITS = {
    "vehicle.mass": ("kg per wheel", 100_000.0),
    "vehicle.inertia": ("kg m2", 1_000.0),
    "vehicle.radius": ("m", 3.0),
    "speed": ("m/s", 150.0),
    "sensor.speed_noise": ("m/s", 10.0),
    "sensor.omega_noise": ("rad/s", 100.0),
}
_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,39}\Z")
_TOP_KEYS = {"name", "surfaces", "sampling", "vehicle", "speed", "sensor", "controllers"}
_FAMILY_KEYS = {"burckhardt": ("c1", "c2", "c3"), "magic_formula": ("B", "C", "D", "E")}
_FITS = ("best", "burckhardt", "magic_formula")


class DomainError(ValueError):
    """A refused domain file; ``problems`` names every problem (key path, value, what was expected)."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = list(problems)
        super().__init__(f"domain file {source}: {len(problems)} problem(s):\n" +
                         "\n".join(f"  - {p}" for p in self.problems))


@dataclass(frozen=True)
class DomainSurface:
    """One surface of the domain: its curve, where it came from, and (measured ones) the points and fit."""

    name: str
    curve: Union[Burckhardt, MagicFormula]
    source: str  # "burckhardt", "magic_formula" or the CSV path relative to the domain file
    measured: Optional[MeasuredCurve] = None
    fit: Optional[FitReport] = None


@dataclass(frozen=True)
class Domain:
    """A validated domain: surfaces, how to sample around them, vehicle and speed ranges, noise, controllers."""

    name: str
    surfaces: tuple[DomainSurface, ...]
    samples_per_surface: int
    relative_spread: float
    mass: tuple[float, float]
    inertia: tuple[float, float]
    radius: tuple[float, float]
    speed: tuple[float, float]
    speed_noise: float
    omega_noise: float
    controllers: tuple[str, ...]

    def sample_surfaces(self, rng: np.random.Generator) -> list[tuple[str, Union[Burckhardt, MagicFormula]]]:
        """``samples_per_surface`` curves around each surface: every parameter scaled by a factor drawn
        uniformly in ``1 +- relative_spread``; draws with negative friction somewhere are drawn again."""
        out = []
        for surface in self.surfaces:
            base = np.array(surface.curve.params[:len(vars(surface.curve))])
            kind = type(surface.curve)
            model = "burckhardt" if kind is Burckhardt else "magic_formula"
            drawn = 0
            for _ in range(100 * self.samples_per_surface):
                if drawn == self.samples_per_surface:
                    break
                p = base * rng.uniform(1 - self.relative_spread, 1 + self.relative_spread, base.size)
                if not negative_friction_problems(model, p.tolist()):
                    out.append((surface.name, kind(*map(float, p))))
                    drawn += 1
        return out

    def sample_vehicles(self, count: int, rng: np.random.Generator) -> list[Vehicle]:
        """``count`` vehicles with mass, inertia and radius drawn uniformly in the domain's ranges."""
        return [Vehicle(mass=float(rng.uniform(*self.mass)), inertia=float(rng.uniform(*self.inertia)),
                        radius=float(rng.uniform(*self.radius))) for _ in range(count)]


def _show(value: Any) -> str:
    """``repr(value)`` capped at 60 characters: a problem names the value, not a megabyte of it."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _range(data: dict, key: str, path: str, problems: list[str]) -> tuple[float, float]:
    """A ``[min, max]`` pair with 0 < min <= max <= the limit of ``path``."""
    unit, limit = LIMITS[path]
    value = data.get(key)
    if not (isinstance(value, list) and len(value) == 2 and all(_number(v) for v in value)):
        problems.append(f"{path} = {_show(value)}: expected [min, max], two finite numbers in {unit}")
        return (1.0, 1.0)
    lo, hi = float(value[0]), float(value[1])
    if not 0 < lo <= hi <= limit:
        problems.append(f"{path} = {_show(value)}: expected 0 < min <= max <= {limit:g} ({unit})")
    return (lo, hi)


def _table(data: dict, key: str, allowed: set[str], problems: list[str]) -> dict:
    value = data.get(key)
    if not isinstance(value, dict):
        problems.append(f"[{key}] = {_show(value)}: expected a table with keys {sorted(allowed)}")
        return {}
    for extra in sorted(set(value) - allowed):
        problems.append(f"{key}.{extra[:40]}: unknown key; expected one of {sorted(allowed)}")
    return value


def _csv_path(text: Any, base: Path, path: str, problems: list[str]) -> Optional[Path]:
    """The CSV file ``text`` names, resolved inside ``base``; None (and a problem) if it leaves it."""
    return curve_path(text, base, path, "domain file", problems)


def _surface(item: Any, i: int, base: Path, problems: list[str]) -> Optional[DomainSurface]:
    where = f"surfaces[{i}]"
    if not isinstance(item, dict):
        problems.append(f"{where} = {_show(item)}: expected a table ([[surfaces]])")
        return None
    n0 = len(problems)
    name = item.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        problems.append(f"{where}.name = {_show(name)}: expected a name of 1..40 letters, digits, '_' or '-' "
                        "starting with a letter")
    kinds = [k for k in ("burckhardt", "magic_formula", "csv") if k in item]
    allowed = {"name", "burckhardt", "magic_formula", "csv", "fit"}
    for extra in sorted(set(item) - allowed):
        problems.append(f"{where}.{extra[:40]}: unknown key; expected one of {sorted(allowed)}")
    if len(kinds) != 1:
        problems.append(f"{where}: has {kinds or 'none'} of burckhardt, magic_formula, csv: expected exactly one")
        return None
    kind = kinds[0]
    if "fit" in item and (kind != "csv" or item["fit"] not in _FITS):
        problems.append(f"{where}.fit = {_show(item['fit'])}: expected one of {list(_FITS)}, and only with csv")
    if kind in _FAMILY_KEYS:
        params = item[kind]
        names = _FAMILY_KEYS[kind]
        if not isinstance(params, dict) or set(params) != set(names):
            problems.append(f"{where}.{kind} = {_show(params)}: expected a table with exactly the keys {list(names)}")
            return None
        bad = [n for n in names if not _number(params[n])]
        for n in bad:
            problems.append(f"{where}.{kind}.{n} = {_show(params[n])}: expected a finite number")
        if bad:
            return None
        values = [float(params[n]) for n in names]
        positive = ("c2",) if kind == "burckhardt" else ("B", "C", "D")
        for n, v in zip(names, values):
            if n in positive and not v > 0:
                problems.append(f"{where}.{kind}.{n} = {_show(v)}: expected a number > 0")
        if len(problems) > n0:
            return None
        for reason in negative_friction_problems(kind, values):
            problems.append(f"{where}.{kind}: {reason}")
        if len(problems) > n0:
            return None
        curve = Burckhardt(*values) if kind == "burckhardt" else MagicFormula(*values)
        return DomainSurface(name, curve, kind)
    target = _csv_path(item["csv"], base, f"{where}.csv", problems)
    if target is None or len(problems) > n0:
        return None
    try:
        measured = read_curve_csv(target)
    except CurveCsvError as exc:
        problems.extend(f"{where}.csv = {_show(item['csv'])}: {p}" for p in exc.problems[:20])
        return None
    report = fit_curve(MeasuredCurve(measured.slip, measured.mu, item["csv"]))
    choice = item.get("fit", "best")
    chosen = report.best if choice == "best" else getattr(report, choice)
    return DomainSurface(name, chosen.curve, item["csv"], measured, report)


def domain_from_data(data: dict, base: Path, source: str = "<data>") -> Domain:
    """A :class:`Domain` from parsed TOML ``data`` (CSV paths relative to ``base``); ``DomainError`` otherwise."""
    problems: list[str] = []
    for extra in sorted(set(data) - _TOP_KEYS):
        problems.append(f"{extra[:40]}: unknown key; expected one of {sorted(_TOP_KEYS)}")
    name = data.get("name", "domain")
    if not isinstance(name, str) or not _NAME.match(name):
        problems.append(f"name = {_show(name)}: expected 1..40 letters, digits, '_' or '-' starting with a letter")
    items = data.get("surfaces")
    surfaces: list[DomainSurface] = []
    if not isinstance(items, list) or not 1 <= len(items) <= MAX_SURFACES:
        count = len(items) if isinstance(items, list) else items
        problems.append(f"surfaces = {str(count)[:60]}: expected 1..{MAX_SURFACES} [[surfaces]] tables")
    else:
        for i, item in enumerate(items):
            s = _surface(item, i, base, problems)
            if s is not None:
                surfaces.append(s)
        seen: set[str] = set()
        for i, item in enumerate(items):
            n = item.get("name") if isinstance(item, dict) else None
            if isinstance(n, str) and n in seen:
                problems.append(f"surfaces[{i}].name = {_show(n)}: expected a name not used by an earlier surface")
            seen.add(n)  # type: ignore[arg-type]
    sampling = _table(data, "sampling", {"samples_per_surface", "relative_spread"}, problems)
    count = sampling.get("samples_per_surface")
    if sampling and not (isinstance(count, int) and not isinstance(count, bool)
                         and 1 <= count <= MAX_SAMPLES_PER_SURFACE):
        problems.append(f"sampling.samples_per_surface = {_show(count)}: "
                        f"expected an integer 1..{MAX_SAMPLES_PER_SURFACE}")
    spread = sampling.get("relative_spread")
    if sampling and not (_number(spread) and 0 <= spread <= MAX_RELATIVE_SPREAD):
        problems.append(f"sampling.relative_spread = {_show(spread)}: expected a number 0..{MAX_RELATIVE_SPREAD}")
    vehicle = _table(data, "vehicle", {"mass", "inertia", "radius"}, problems)
    ranges = {k: _range(vehicle, k, f"vehicle.{k}", problems) for k in ("mass", "inertia", "radius")} \
        if vehicle else {}
    speed = _range(data, "speed", "speed", problems)
    sensor = _table(data, "sensor", {"speed_noise", "omega_noise"}, problems)
    noise = {}
    for key in ("speed_noise", "omega_noise") if sensor else ():
        unit, limit = LIMITS[f"sensor.{key}"]
        value = sensor.get(key)
        if not (_number(value) and 0 <= value <= limit):
            problems.append(f"sensor.{key} = {_show(value)}: expected a standard deviation 0..{limit:g} {unit}")
        noise[key] = float(value) if _number(value) else 0.0
    controllers = data.get("controllers")
    if not (isinstance(controllers, list) and controllers and all(isinstance(c, str) for c in controllers)):
        problems.append(f"controllers = {_show(controllers)}: "
                        f"expected a non-empty list of names out of {list(CONTROLLERS)}")
        controllers = []
    for c in controllers:
        if c not in CONTROLLERS:
            problems.append(f"controllers: {_show(c)} is not a controller: expected one of {list(CONTROLLERS)}")
    if len(set(controllers)) != len(controllers):
        problems.append(f"controllers = {_show(controllers)}: expected each controller once")
    if problems:
        raise DomainError(source, problems)
    return Domain(name, tuple(surfaces), int(count), float(spread), ranges["mass"], ranges["inertia"],
                  ranges["radius"], speed, noise["speed_noise"], noise["omega_noise"], tuple(controllers))


def load_domain(path: Union[str, os.PathLike]) -> Domain:
    """Read and validate the domain file ``path``; ``DomainError`` listing every problem otherwise."""
    path = Path(path)
    source = repr(str(path))
    try:
        data = read_toml(path, "domain file")
    except TomlInputError as exc:
        raise DomainError(source, [str(exc)]) from None
    return domain_from_data(data, path.parent, source)
