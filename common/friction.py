"""Tyre-road friction curves and the named road surfaces (the ONE source of surface numbers).

Two families, both vectorised in NumPy:

* Burckhardt: ``mu = c1 (1 - exp(-c2 lam)) - c3 lam`` (paper eq. 4), peak in closed form;
* Pacejka Magic Formula: ``mu = D sin(C atan(B lam - E (B lam - atan(B lam))))``, peak found numerically.

Surfaces come from Kiencke & Nielsen after Burckhardt (1993), see ``shared/research/algorithms.md`` §5.1:
the paper's three reference roads (``dry_asphalt``, ``wet_asphalt``, ``snow``) and four held-out ones.
Everything else in the project (the FMUs' scenarios, tests, the dataset) reads them from here
(``optislip.common.friction``: shared physics, below the estimator and the co-simulation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Union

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


FrictionCurve = Union[Burckhardt, MagicFormula]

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
FrictionLike = Union[Burckhardt, MagicFormula, Callable[[float, float], Union[Burckhardt, MagicFormula]]]


def check_friction(surface: Any, where: str) -> Union[Burckhardt, MagicFormula]:
    """``surface`` itself if it is a friction curve; TypeError naming ``where`` and the value otherwise."""
    if not isinstance(surface, (Burckhardt, MagicFormula)):
        raise TypeError(f"{where}: expected a Burckhardt or MagicFormula curve, got {surface!r}")
    return surface
