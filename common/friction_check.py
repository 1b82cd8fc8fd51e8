"""Friction curves that go negative for some slip in [0, 1] (a braking tyre that pushes the car forward).

``negative_friction_problems(model, params)``: ``model`` is the plant's ``friction_model`` code (0 Burckhardt
``mu = c1 (1 - exp(-c2 l)) - c3 l``, params ``(c1, c2, c3[, 0])``; 1 Magic Formula
``mu = D sin(C atan(B l - E (B l - atan(B l))))``, params ``(B, C, D, E)``). It returns one message per
problem, empty when mu >= 0 on all of 0 <= slip <= 1.
"""

from __future__ import annotations

import math
from typing import Sequence

#: Points of the dense slip grid the Magic Formula is checked on (plus both endpoints).
GRID_POINTS = 1000
#: Tolerance for rounding at mu = 0 (mu(0) is exactly 0 for both families).
MU_TOLERANCE = 1e-12


def _burckhardt(c1: float, c2: float, c3: float, lam: float) -> float:
    return c1 * (1.0 - math.exp(-c2 * lam)) - c3 * lam


def _magic(B: float, C: float, D: float, E: float, lam: float) -> float:
    bl = B * lam
    return D * math.sin(C * math.atan(bl - E * (bl - math.atan(bl))))


def negative_friction_problems(model: int, params: Sequence[float]) -> list[str]:
    """Messages for each way the curve ``(model, params)`` has mu < 0 somewhere in 0 <= slip <= 1."""
    values = [float(p) for p in params]
    if not all(math.isfinite(v) for v in values):
        return [f"friction parameters must be finite numbers, got {list(params)!r}"]
    if model == 0:
        if len(values) < 3:
            return [f"Burckhardt needs (c1, c2, c3), got {list(params)!r}"]
        c1, c2, c3 = values[:3]
        problems = []
        # with c1 >= 0 and c2 >= 0 the curve is concave and mu(0) = 0: mu >= 0 on [0, 1] iff mu(1) >= 0
        if c1 < 0:
            problems.append(f"Burckhardt c1 = {c1!r} < 0 makes mu negative for slip > 0 (expected c1 >= 0)")
        if c2 < 0:
            problems.append(f"Burckhardt c2 = {c2!r} < 0 (expected c2 >= 0)")
        if not problems:
            mu1 = _burckhardt(c1, c2, c3, 1.0)
            if mu1 < -MU_TOLERANCE:
                problems.append(
                    f"Burckhardt [{c1!r}, {c2!r}, {c3!r}] gives mu(1) = {mu1:.6g} < 0 (expected mu >= 0 for slip in [0, 1])"
                )
        return problems
    if model == 1:
        if len(values) != 4:
            return [f"Magic Formula needs (B, C, D, E), got {list(params)!r}"]
        B, C, D, E = values
        grid = [i / GRID_POINTS for i in range(GRID_POINTS + 1)]  # includes 0 and 1
        worst = min(grid, key=lambda lam: _magic(B, C, D, E, lam))
        mu = _magic(B, C, D, E, worst)
        if mu < -MU_TOLERANCE:
            return [
                f"Magic Formula B={B!r}, C={C!r}, D={D!r}, E={E!r} gives mu({worst:g}) = {mu:.6g} < 0"
                " (expected mu >= 0 for slip in [0, 1])"
            ]
        return []
    return [f"friction model must be 0 (Burckhardt) or 1 (Magic Formula), got {model!r}"]
