"""Fit Burckhardt and Magic-Formula parameters to a measured friction curve, with a fit report (NumPy only).

Both families are fitted by variable projection: the parameters that enter linearly are solved exactly
by least squares for each value of the nonlinear ones (Burckhardt: c1, c3 for a given c2; Magic Formula:
D for given B, C, E), so the search runs over 1 (Burckhardt) or 3 (Magic Formula) parameters:

* Burckhardt: a log-spaced grid over c2, then golden-section search in log c2 around the best grid point;
* Magic Formula: a grid of starts (B, C, E), the best few refined by Levenberg-Marquardt.

The report compares each fit's lambda* / mu* with the data's own peak (the largest measured point) and
flags a poor fit (:data:`POOR_RMSE_FRACTION`, :data:`POOR_SLIP_ERROR`). scipy is not needed (it is a test
dependency only). ``python -m optislip.common.friction_fit CURVE.csv`` prints the report.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Union

import numpy as np

from optislip.common.curve_csv import CurveCsvError, MeasuredCurve, curve_problems, read_curve_csv
from optislip.common.friction import Burckhardt, MagicFormula
from optislip.common.friction_check import negative_friction_problems

__all__ = ["FamilyFit", "FitReport", "fit_burckhardt", "fit_magic_formula", "fit_curve", "main",
           "POOR_RMSE_FRACTION", "PEAK_REGION_RMSES", "peak_region"]

#: A fit is poor when its RMSE exceeds this fraction of the data's peak mu (5 %: twice a typical sensor noise).
POOR_RMSE_FRACTION = 0.05
#: ... or when its lambda* lies outside the data's peak region: the slips whose measured mu is within
#: this many fit RMSEs of the largest measured mu, widened to the neighbouring points. On a flat or noisy
#: peak the largest point alone says little (noise picks it), so the region, not the point, is the test.
#: 4: the largest of ~50 noisy points sits ~2.5 sigma above the curve, a point at the true peak may sit
#: 2 sigma below it; with 2 the example's wet_mf fit (lambda* 0.092, true 0.088) was wrongly flagged.
PEAK_REGION_RMSES = 4.0

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_C2_GRID = np.geomspace(0.5, 2000.0, 241)
#: The Magic-Formula search box over (log B, log C, E): B 0.01..1e4, C 0.05..3 (above 3 the curve
#: oscillates on [0, 1]), E -100..100; keeps exp() finite on hostile data.
_MF_LOW = np.array([math.log(0.01), math.log(0.05), -100.0])
_MF_HIGH = np.array([math.log(1e4), math.log(3.0), 100.0])


@dataclass(frozen=True)
class FamilyFit:
    """One family's fit: the curve, its RMSE against the data, its peak and the errors against the data's peak."""

    family: str
    curve: Union[Burckhardt, MagicFormula]
    rmse: float
    lam_star: float
    mu_star: float
    lam_error: float  # fit lambda* - data's peak slip
    mu_error: float  # fit mu* - data's peak mu
    peak_region: tuple[float, float]  # where the data's peak may be, given this fit's RMSE
    poor: bool
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class FitReport:
    """Both families' fits of one measured curve, and the data's own peak."""

    source: str
    points: int
    data_lam_star: float
    data_mu_star: float
    burckhardt: FamilyFit
    magic_formula: FamilyFit
    fits: tuple[FamilyFit, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "fits", (self.burckhardt, self.magic_formula))

    @property
    def best(self) -> FamilyFit:
        """The fit with the smaller RMSE."""
        return min(self.fits, key=lambda f: f.rmse)

    def text(self) -> str:
        """The report as plain text (one line per family)."""
        lines = [f"measured curve {self.source}: {self.points} points, data peak lambda* = {self.data_lam_star:.4f}, "
                 f"mu* = {self.data_mu_star:.4f}"]
        for f in self.fits:
            params = ", ".join(f"{k} = {v:.6g}" for k, v in vars(f.curve).items())
            lines.append(f"  {f.family:13s} {params}: RMSE {f.rmse:.4g}, lambda* {f.lam_star:.4f} "
                         f"({f.lam_error:+.4f}), mu* {f.mu_star:.4f} ({f.mu_error:+.4f}), peak region "
                         f"[{f.peak_region[0]:.4f}, {f.peak_region[1]:.4f}]"
                         + ("  POOR FIT" if f.poor else ""))
            lines.extend(f"    note: {n}" for n in f.notes)
        lines.append(f"  best: {self.best.family}")
        return "\n".join(lines)


def _burckhardt_project(c2: float, lam: np.ndarray, mu: np.ndarray) -> tuple[float, float, float]:
    """``(c1, c3, sse)``: the least-squares c1, c3 for this c2."""
    a = np.column_stack((1.0 - np.exp(-c2 * lam), -lam))
    coef, *_ = np.linalg.lstsq(a, mu, rcond=None)
    r = a @ coef - mu
    return float(coef[0]), float(coef[1]), float(r @ r)


def fit_burckhardt(lam: np.ndarray, mu: np.ndarray) -> Burckhardt:
    """The least-squares Burckhardt curve through ``(lam, mu)`` (c2 searched in [0.5, 2000])."""
    lam = np.asarray(lam, dtype=float)
    mu = np.asarray(mu, dtype=float)
    sse = np.array([_burckhardt_project(c2, lam, mu)[2] for c2 in _C2_GRID])
    i = int(np.argmin(sse))
    a, b = math.log(_C2_GRID[max(i - 1, 0)]), math.log(_C2_GRID[min(i + 1, _C2_GRID.size - 1)])

    def f(x: float) -> float:
        return _burckhardt_project(math.exp(x), lam, mu)[2]

    x1, x2 = b - _GOLDEN * (b - a), a + _GOLDEN * (b - a)
    f1, f2 = f(x1), f(x2)
    while b - a > 1e-11:
        if f1 < f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - _GOLDEN * (b - a)
            f1 = f(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + _GOLDEN * (b - a)
            f2 = f(x2)
    c2 = math.exp(0.5 * (a + b))
    c1, c3, _ = _burckhardt_project(c2, lam, mu)
    return Burckhardt(c1, c2, c3)


def _mf_shape(p: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``sin(C atan(phi(B lam)))`` for ``p = (log B, log C, E)`` (the curve for D = 1)."""
    b, c, e = math.exp(p[0]), math.exp(p[1]), p[2]
    bl = b * lam
    return np.sin(c * np.arctan(bl - e * (bl - np.arctan(bl))))


def _mf_residual(p: np.ndarray, lam: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, float]:
    g = _mf_shape(p, lam)
    gg = float(g @ g)
    d = float(g @ mu) / gg if gg > 0 else 0.0
    return d * g - mu, d


def _levenberg_marquardt(p: np.ndarray, lam: np.ndarray, mu: np.ndarray, iterations: int = 200) -> np.ndarray:
    """Minimise the projected residual over ``p = (log B, log C, E)`` (forward-difference Jacobian)."""
    r, _ = _mf_residual(p, lam, mu)
    cost = float(r @ r)
    damping = 1e-3
    for _ in range(iterations):
        jac = np.empty((r.size, 3))
        for k in range(3):
            h = 1e-7 * max(1.0, abs(p[k]))
            if p[k] + h > _MF_HIGH[k]:
                h = -h  # a backward difference at the upper bound
            q = p.copy()
            q[k] += h
            jac[:, k] = (_mf_residual(q, lam, mu)[0] - r) / h
        jtj = jac.T @ jac
        grad = jac.T @ r
        improved = False
        while damping < 1e10:
            try:
                step = np.linalg.solve(jtj + damping * np.diag(np.diag(jtj) + 1e-12), -grad)
            except np.linalg.LinAlgError:
                break
            q = np.clip(p + step, _MF_LOW, _MF_HIGH)
            rq, _ = _mf_residual(q, lam, mu)
            cq = float(rq @ rq)
            if math.isfinite(cq) and cq < cost:
                p, r, damping, improved = q, rq, max(damping / 5.0, 1e-12), True
                break
            damping *= 4.0
        if not improved or cost - float(r @ r) < 1e-15 * max(cost, 1e-300):
            cost = float(r @ r)
            if not improved:
                break
        cost = float(r @ r)
    return p


def fit_magic_formula(lam: np.ndarray, mu: np.ndarray, starts: int = 6) -> MagicFormula:
    """The least-squares Magic Formula curve through ``(lam, mu)``: grid starts, the best ``starts`` refined."""
    lam = np.asarray(lam, dtype=float)
    mu = np.asarray(mu, dtype=float)
    grid = [np.array([math.log(b), math.log(c), e])
            for b in np.geomspace(1.0, 300.0, 24) for c in (1.1, 1.4, 1.7, 2.0, 2.4)
            for e in (-2.0, -0.5, 0.0, 0.5, 0.9)]
    costs = []
    for p in grid:
        r, d = _mf_residual(p, lam, mu)
        costs.append(float(r @ r) if d > 0 else math.inf)
    order = np.argsort(costs)
    best_p, best_cost = grid[int(order[0])], math.inf
    for i in order[:starts]:
        p = _levenberg_marquardt(grid[int(i)].copy(), lam, mu)
        r, _ = _mf_residual(p, lam, mu)
        if float(r @ r) < best_cost:
            best_p, best_cost = p, float(r @ r)
    _, d = _mf_residual(best_p, lam, mu)
    return MagicFormula(math.exp(best_p[0]), math.exp(best_p[1]), d, float(best_p[2]))


def peak_region(lam: np.ndarray, mu: np.ndarray, tolerance: float) -> tuple[float, float]:
    """The slips where the peak of ``(lam, mu)`` may lie: the points with ``mu >= max - tolerance``,
    widened to their outer neighbours (the peak of the underlying curve may lie between two samples)."""
    near = np.flatnonzero(mu >= mu.max() - tolerance)
    lo, hi = max(int(near[0]) - 1, 0), min(int(near[-1]) + 1, lam.size - 1)
    return float(lam[lo]), float(lam[hi])


def _family_fit(family: str, curve: Union[Burckhardt, MagicFormula], lam: np.ndarray, mu: np.ndarray,
                data_peak: tuple[float, float]) -> FamilyFit:
    rmse = float(np.sqrt(np.mean((curve.mu(lam) - mu) ** 2)))
    lam_star, mu_star = curve.peak()
    notes = []
    poor = False
    if rmse > POOR_RMSE_FRACTION * data_peak[1]:
        poor = True
        notes.append(f"RMSE {rmse:.4g} > {POOR_RMSE_FRACTION:g} x data peak mu {data_peak[1]:.4g}")
    region = peak_region(lam, mu, PEAK_REGION_RMSES * rmse)
    if not region[0] <= lam_star <= region[1]:
        poor = True
        notes.append(f"lambda* {lam_star:.4f} is outside the data's peak region [{region[0]:.4f}, {region[1]:.4f}] "
                     f"(points within {PEAK_REGION_RMSES:g} RMSE of the largest mu, and their neighbours)")
    model = "burckhardt" if isinstance(curve, Burckhardt) else "magic_formula"
    negative = negative_friction_problems(model, vars(curve))
    if negative:
        poor = True
        notes.extend(negative)
    return FamilyFit(family, curve, rmse, float(lam_star), float(mu_star), float(lam_star - data_peak[0]),
                     float(mu_star - data_peak[1]), region, poor, tuple(notes))


def fit_curve(curve: MeasuredCurve) -> FitReport:
    """Fit both families to ``curve`` and report; ``CurveCsvError`` if the points are not a valid curve."""
    problems = curve_problems(curve.slip, curve.mu)
    if problems:
        raise CurveCsvError(curve.source, problems)
    lam, mu = curve.slip, curve.mu
    peak = curve.data_peak()
    return FitReport(curve.source, int(lam.size), peak[0], peak[1],
                     _family_fit("burckhardt", fit_burckhardt(lam, mu), lam, mu, peak),
                     _family_fit("magic_formula", fit_magic_formula(lam, mu), lam, mu, peak))


def main(argv: list[str] | None = None) -> int:
    """``python -m optislip.common.friction_fit CURVE.csv ...``: print each curve's fit report."""
    args = sys.argv[1:] if argv is None else argv
    if not args or any(a.startswith("-") for a in args):
        print("usage: python -m optislip.common.friction_fit CURVE.csv [CURVE.csv ...]", file=sys.stderr)
        return 2
    status = 0
    for path in args:
        try:
            print(fit_curve(read_curve_csv(path)).text())
        except CurveCsvError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
