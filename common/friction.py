"""Tyre-road friction curves and the named road surfaces (the ONE source of surface numbers).

Two families, both vectorised in NumPy:

* Burckhardt: ``mu = c1 (1 - exp(-c2 lam)) - c3 lam`` (paper eq. 4), peak in closed form;
* Pacejka Magic Formula: ``mu = D sin(C atan(B lam - E (B lam - atan(B lam))))``, peak found numerically;
* Tabulated: measured points joined by a monotone cubic on each side of the peak (:class:`Tabulated`, the
  twin of ``fmu_sources/friction_common/friction_table.h``).

Surfaces come from Kiencke & Nielsen after Burckhardt (1993), see ``shared/research/algorithms.md`` §5.1:
the paper's three reference roads (``dry_asphalt``, ``wet_asphalt``, ``snow``) and four held-out ones.
Everything else in the project (the FMUs' scenarios, tests, the dataset) reads them from here
(``optislip.common.friction``: shared physics, below the estimator and the co-simulation).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence, Union

import numpy as np

ArrayLike = Union[float, np.ndarray]

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def burckhardt_mu(lam: ArrayLike, c1: ArrayLike, c2: ArrayLike, c3: ArrayLike) -> np.ndarray:
    """Burckhardt friction ``c1 (1 - exp(-c2 lam)) - c3 lam`` (dimensionless), broadcast over all inputs."""
    lam = np.asarray(lam, dtype=float)
    return np.asarray(c1, dtype=float) * (1.0 - np.exp(-np.asarray(c2, dtype=float) * lam)) - np.asarray(
        c3, dtype=float
    ) * lam


def burckhardt_dmu(lam: ArrayLike, c1: ArrayLike, c2: ArrayLike, c3: ArrayLike) -> np.ndarray:
    """Derivative dmu/dlam of the Burckhardt curve, ``c1 c2 exp(-c2 lam) - c3``."""
    lam = np.asarray(lam, dtype=float)
    c2 = np.asarray(c2, dtype=float)
    return np.asarray(c1, dtype=float) * c2 * np.exp(-c2 * lam) - np.asarray(c3, dtype=float)


def burckhardt_peak(c1: ArrayLike, c2: ArrayLike, c3: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
    """Optimal slip and peak friction of a Burckhardt curve, in closed form.

    ``lam* = ln(c1 c2 / c3) / c2`` clamped to [0, 1]: ``c3 <= 0`` (monotone curve, e.g. ice) gives 1,
    ``c1 c2 <= c3`` (no interior maximum, curve falls from 0) gives 0. Returns floats for scalar inputs,
    arrays for array inputs. ``c2`` must be positive.
    """
    scalar = np.ndim(c1) == 0 and np.ndim(c2) == 0 and np.ndim(c3) == 0
    c1a, c2a, c3a = np.broadcast_arrays(
        np.asarray(c1, dtype=float), np.asarray(c2, dtype=float), np.asarray(c3, dtype=float)
    )
    if np.any(~(c2a > 0)):
        raise ValueError(f"Burckhardt c2 must be > 0 (finite), got {c2a[~(c2a > 0)].ravel()[:5].tolist()}")
    lam = np.empty_like(c1a)
    mono = c3a <= 0.0
    flat = ~mono & (c1a * c2a <= c3a)
    inner = ~mono & ~flat
    lam[mono] = 1.0
    lam[flat] = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        lam[inner] = np.log(c1a[inner] * c2a[inner] / c3a[inner]) / c2a[inner]
    lam = np.clip(lam, 0.0, 1.0)
    mu = burckhardt_mu(lam, c1a, c2a, c3a)
    if scalar:
        return float(lam), float(mu)
    return lam, mu


def magic_formula_mu(lam: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, E: ArrayLike) -> np.ndarray:
    """Pacejka Magic Formula ``D sin(C atan(B lam - E (B lam - atan(B lam))))``, vectorised."""
    bl = np.asarray(B, dtype=float) * np.asarray(lam, dtype=float)
    phi = bl - np.asarray(E, dtype=float) * (bl - np.arctan(bl))
    return np.asarray(D, dtype=float) * np.sin(np.asarray(C, dtype=float) * np.arctan(phi))


def magic_formula_dmu(lam: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, E: ArrayLike) -> np.ndarray:
    """Derivative dmu/dlam of the Magic Formula curve."""
    B = np.asarray(B, dtype=float)
    C = np.asarray(C, dtype=float)
    E = np.asarray(E, dtype=float)
    bl = B * np.asarray(lam, dtype=float)
    phi = bl - E * (bl - np.arctan(bl))
    dphi = B - E * (B - B / (1.0 + bl * bl))
    return np.asarray(D, dtype=float) * np.cos(C * np.arctan(phi)) * C / (1.0 + phi * phi) * dphi


def magic_formula_peak(B: float, C: float, D: float, E: float) -> tuple[float, float]:
    """Optimal slip and peak friction of a Magic Formula curve, numerically on [0, 1].

    A 1001-point grid locates the best sample; golden-section search on its two neighbouring
    intervals refines it to ~1e-12 in slip. Ties on the grid take the smallest slip.
    """
    for name, value in (("B", B), ("C", C), ("D", D), ("E", E)):
        if not math.isfinite(value):
            raise ValueError(f"Magic Formula {name} must be finite, got {value!r}")
    grid = np.linspace(0.0, 1.0, 1001)
    mu = magic_formula_mu(grid, B, C, D, E)
    i = int(np.argmax(mu))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]

    def f(x: float) -> float:
        return float(magic_formula_mu(x, B, C, D, E))

    a, b = lo, hi
    x1 = b - _GOLDEN * (b - a)
    x2 = a + _GOLDEN * (b - a)
    f1, f2 = f(x1), f(x2)
    while b - a > 1e-12:
        if f1 < f2:
            a, x1, f1 = x1, x2, f2
            x2 = a + _GOLDEN * (b - a)
            f2 = f(x2)
        else:
            b, x2, f2 = x2, x1, f1
            x1 = b - _GOLDEN * (b - a)
            f1 = f(x1)
    lam = 0.5 * (a + b)
    # The grid sample may beat the refined point at an end of [0, 1] (monotone curves).
    if float(mu[i]) > f(lam):
        lam = float(grid[i])
    return float(lam), f(lam)


@dataclass(frozen=True)
class Burckhardt:
    """A Burckhardt friction curve ``c1 (1 - exp(-c2 lam)) - c3 lam`` (c2 in 1, all dimensionless)."""

    c1: float
    c2: float
    c3: float

    model = 0  # the plant's / runway's `friction_model` code

    def __post_init__(self) -> None:
        for name in ("c1", "c2", "c3"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"Burckhardt {name} must be a finite number, got {value!r}")
        if self.c2 <= 0:
            raise ValueError(f"Burckhardt c2 must be > 0, got {self.c2!r}")

    @property
    def params(self) -> tuple[float, float, float, float]:
        """The four runway/plant coefficient slots ``(c1, c2, c3, 0)``."""
        return (float(self.c1), float(self.c2), float(self.c3), 0.0)

    def mu(self, lam: ArrayLike) -> np.ndarray:
        """Friction at slip ``lam``."""
        return burckhardt_mu(lam, self.c1, self.c2, self.c3)

    def dmu(self, lam: ArrayLike) -> np.ndarray:
        """Slope dmu/dlam at slip ``lam``."""
        return burckhardt_dmu(lam, self.c1, self.c2, self.c3)

    def peak(self) -> tuple[float, float]:
        """``(lam*, mu*)`` in closed form, clamped to [0, 1]."""
        return burckhardt_peak(self.c1, self.c2, self.c3)  # type: ignore[return-value]


@dataclass(frozen=True)
class MagicFormula:
    """A Pacejka Magic Formula friction curve ``D sin(C atan(B lam - E (B lam - atan(B lam))))``."""

    B: float
    C: float
    D: float
    E: float

    model = 1

    def __post_init__(self) -> None:
        for name in ("B", "C", "D", "E"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"MagicFormula {name} must be a finite number, got {value!r}")

    @property
    def params(self) -> tuple[float, float, float, float]:
        """The four runway/plant coefficient slots ``(B, C, D, E)``."""
        return (float(self.B), float(self.C), float(self.D), float(self.E))

    def mu(self, lam: ArrayLike) -> np.ndarray:
        """Friction at slip ``lam``."""
        return magic_formula_mu(lam, self.B, self.C, self.D, self.E)

    def dmu(self, lam: ArrayLike) -> np.ndarray:
        """Slope dmu/dlam at slip ``lam``."""
        return magic_formula_dmu(lam, self.B, self.C, self.D, self.E)

    def peak(self) -> tuple[float, float]:
        """``(lam*, mu*)`` found numerically on [0, 1]."""
        return magic_formula_peak(self.B, self.C, self.D, self.E)


#: Most points of a tabulated curve (``FRICTION_TABLE_MAX_POINTS`` of friction_table.h).
TABLE_MAX_POINTS = 64
#: Largest mu of a tabulated curve (``FRICTION_TABLE_MAX_MU``; as ``curve_csv.MAX_MU``).
TABLE_MAX_MU = 3.0
# The refusal reasons, word for word those of friction_table.h (tests compare the two).
_T_COUNT = "expected 2 to 64 points"
_T_FINITE = "slip and mu must be finite numbers"
_T_RANGE = "slip must lie in [0, 1]"
_T_ORDER = "slip must be strictly increasing"
_T_NEG = "mu must be >= 0 (negative friction accelerates the vehicle)"
_T_BIG = "mu must be <= 3 (a larger value is a unit error)"
_T_FALLS = "more than one peak: mu falls before the largest value"
_T_RISES = "more than one peak: mu rises after the largest value"


def table_problems(slip: Sequence[float], mu: Sequence[float]) -> list[str]:
    """Every reason why the points ``(slip, mu)`` are not a valid tabulated curve; [] if none.

    The rules of friction_table.h: 2..64 points, finite, slip in [0, 1] strictly increasing, 0 <= mu <= 3,
    one peak (with p the first point of largest mu: mu never falls up to p, never rises after it; plateaus
    are allowed). Each problem names the point (0-based) and its values; the peak check runs only on
    otherwise valid points and names the first point that breaks it (the point the C reports).
    """
    try:
        s = [float(v) for v in slip]
        m = [float(v) for v in mu]
    except (TypeError, ValueError) as exc:
        return [f"slip and mu must be sequences of numbers ({exc})"]
    if len(s) != len(m):
        return [f"{len(s)} slip values and {len(m)} mu values: expected one mu per slip"]
    if not 2 <= len(s) <= TABLE_MAX_POINTS:
        return [f"{len(s)} point(s): {_T_COUNT}"]
    problems = []
    for i, (a, b) in enumerate(zip(s, m)):
        where = f"point {i} (slip = {a!r}, mu = {b!r})"
        if not (math.isfinite(a) and math.isfinite(b)):
            problems.append(f"{where}: {_T_FINITE}")
            continue
        if not 0.0 <= a <= 1.0:
            problems.append(f"{where}: {_T_RANGE}")
        if i > 0 and not a > s[i - 1]:
            problems.append(f"{where}: {_T_ORDER}")
        if b < 0.0:
            problems.append(f"{where}: {_T_NEG}")
        if b > TABLE_MAX_MU:
            problems.append(f"{where}: {_T_BIG}")
    if problems:
        return problems
    k = 0
    for i in range(1, len(m)):
        if m[i] > m[k]:
            k = i
    for i in range(1, len(m)):
        if (i <= k and m[i] < m[i - 1]) or (i > k and m[i] > m[i - 1]):
            reason = _T_FALLS if i <= k else _T_RISES
            return [f"point {i} (slip = {s[i]!r}, mu = {m[i]!r}): {reason} "
                    f"(mu = {m[k]!r} at slip = {s[k]!r})"]
    return []


def _table_knots(s: list[float], m: list[float]) -> tuple[list[float], list[float], list[float], int]:
    """Knots, values, Fritsch-Carlson slopes and peak index of valid points (friction_table_build)."""
    k = 0
    for i in range(1, len(m)):
        if m[i] > m[k]:
            k = i
    if s[0] > 0.0:  # anchored at the origin: a free-rolling tyre carries no force
        s, m, k = [0.0] + s, [0.0] + m, k + 1
    n = len(s)
    d = [(m[i + 1] - m[i]) / (s[i + 1] - s[i]) for i in range(n - 1)]
    slope = [0.0] * n
    slope[0] = d[0]
    slope[n - 1] = d[n - 2]
    for i in range(1, n - 1):
        slope[i] = 0.0 if d[i - 1] * d[i] <= 0.0 else 0.5 * (d[i - 1] + d[i])
    for i in range(n - 1):
        if d[i] == 0.0:
            slope[i] = 0.0
            slope[i + 1] = 0.0
        else:
            a = slope[i] / d[i]
            b = slope[i + 1] / d[i]
            r = a * a + b * b
            if r > 9.0:
                tau = 3.0 / math.sqrt(r)
                slope[i] = tau * a * d[i]
                slope[i + 1] = tau * b * d[i]
    return s, m, slope, k


@dataclass(frozen=True)
class Tabulated:
    """A tabulated friction curve: measured ``(slip, mu)`` points, monotone cubic on each side of the peak.

    Validated by :func:`table_problems` (ValueError listing every problem, naming ``source``). Monotone
    piecewise-cubic Hermite with Fritsch-Carlson slopes; a first slip > 0 is anchored at (0, 0); the last mu
    is held beyond the last point. Same numbers as ``fmu_sources/friction_common/friction_table.h``.
    """

    slip_points: tuple[float, ...]
    mu_points: tuple[float, ...]
    source: str = field(default="<points>", compare=False)

    model = 2  # the plant's `friction_model` code

    def __post_init__(self) -> None:
        problems = table_problems(self.slip_points, self.mu_points)
        if problems:
            raise ValueError(f"tabulated friction curve {self.source}: " + "; ".join(problems[:20])
                             + (f"; ... and {len(problems) - 20} more" if len(problems) > 20 else ""))
        object.__setattr__(self, "slip_points", tuple(float(v) for v in self.slip_points))
        object.__setattr__(self, "mu_points", tuple(float(v) for v in self.mu_points))
        s, m, slope, k = _table_knots(list(self.slip_points), list(self.mu_points))
        object.__setattr__(self, "_s", s)
        object.__setattr__(self, "_m", m)
        object.__setattr__(self, "_d", slope)
        object.__setattr__(self, "_k", k)
        object.__setattr__(self, "_arrays", (np.array(s), np.array(m), np.array(slope)))

    @classmethod
    def from_curve(cls, curve: Any) -> "Tabulated":
        """The table of a measured curve (``optislip.common.curve_csv.MeasuredCurve``), named by its source."""
        return cls(tuple(np.asarray(curve.slip, dtype=float)), tuple(np.asarray(curve.mu, dtype=float)),
                   source=str(curve.source))

    @property
    def params(self) -> tuple[float, ...]:
        """The defining numbers (slip points, then mu points): a hashable key, not the runway's four slots."""
        return self.slip_points + self.mu_points

    def mu_dmu(self, lam: float) -> tuple[float, float]:
        """``(mu, dmu/dlam)`` at one slip, in plain floats (the C's operations in the C's order)."""
        s, m, d = self._s, self._m, self._d  # type: ignore[attr-defined]
        last = len(s) - 1
        if not lam >= s[0]:
            return m[0], 0.0
        if lam >= s[last]:
            return m[last], 0.0
        lo = bisect.bisect_right(s, lam) - 1
        return _hermite(s[lo], s[lo + 1], m[lo], m[lo + 1], d[lo], d[lo + 1], lam)

    def mu(self, lam: ArrayLike) -> np.ndarray:
        """Friction at slip ``lam`` (vectorised)."""
        return self._eval(lam)[0]

    def dmu(self, lam: ArrayLike) -> np.ndarray:
        """Slope dmu/dlam at slip ``lam`` (0 outside the table)."""
        return self._eval(lam)[1]

    def _eval(self, lam: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        s, m, d = self._arrays  # type: ignore[attr-defined]
        lam = np.asarray(lam, dtype=float)
        lo = np.clip(np.searchsorted(s, lam, side="right") - 1, 0, s.size - 2)
        with np.errstate(invalid="ignore"):
            mu, dmu = _hermite(s[lo], s[lo + 1], m[lo], m[lo + 1], d[lo], d[lo + 1], lam)
            below = ~(lam >= s[0])
            above = lam >= s[-1]
        mu = np.where(below, m[0], np.where(above, m[-1], mu))
        dmu = np.where(below | above, 0.0, dmu)
        return mu, dmu

    def peak(self) -> tuple[float, float]:
        """``(lam*, mu*)``: the first point of largest mu (the interpolant never exceeds it)."""
        return self._s[self._k], self._m[self._k]  # type: ignore[attr-defined]


def _hermite(s0: Any, s1: Any, y0: Any, y1: Any, m0: Any, m1: Any, lam: Any) -> tuple[Any, Any]:
    """The cubic Hermite interval of friction_table_mu: value and slope (floats or arrays alike)."""
    h = s1 - s0
    s = (lam - s0) / h
    u = 1.0 - s
    dmu = 6.0 * s * u * (y1 - y0) / h + u * (1.0 - 3.0 * s) * m0 + s * (3.0 * s - 2.0) * m1
    mu = y0 * ((1.0 + 2.0 * s) * u * u) + h * m0 * (s * u * u) + y1 * (s * s * (3.0 - 2.0 * s)) - h * m1 * (s * s * u)
    return mu, dmu


FrictionCurve = Union[Burckhardt, MagicFormula, Tabulated]

#: Kiencke & Nielsen / Burckhardt (1993) sets; algorithms.md §5.1.
SURFACES: dict[str, Burckhardt] = {
    # The paper's three reference roads (paper Section II; never used for training).
    "dry_asphalt": Burckhardt(1.2801, 23.99, 0.52),
    "wet_asphalt": Burckhardt(0.857, 33.822, 0.347),
    "snow": Burckhardt(0.1946, 94.129, 0.0646),
    # Held-out surfaces: two in the family, one out of it (peak at 0.40), one without interior peak.
    "dry_concrete": Burckhardt(1.1973, 25.168, 0.5373),
    "wet_cobblestone": Burckhardt(0.4004, 33.708, 0.1204),
    "dry_cobblestone": Burckhardt(1.3713, 6.4565, 0.6691),
    "ice": Burckhardt(0.05, 306.39, 0.0),
}

#: The paper's reference roads, in the paper's order.
REFERENCE_ROADS: tuple[str, ...] = ("dry_asphalt", "wet_asphalt", "snow")


def get_surface(name: str) -> Burckhardt:
    """The named surface; ``ValueError`` naming the unknown name and listing the known ones."""
    try:
        return SURFACES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown surface {name!r}; known surfaces: {', '.join(SURFACES)}") from None


#: One surface, or a schedule ``(t, x) -> surface`` (the runway's surface in force at time t and position x).
FrictionLike = Union[FrictionCurve, Callable[[float, float], FrictionCurve]]


def check_friction(surface: Any, where: str) -> FrictionCurve:
    """``surface`` itself if it is a friction curve; TypeError naming ``where`` and the value otherwise."""
    if not isinstance(surface, (Burckhardt, MagicFormula, Tabulated)):
        raise TypeError(f"{where}: expected a Burckhardt, MagicFormula or Tabulated curve, got {surface!r}")
    return surface
