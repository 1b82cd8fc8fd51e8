"""Is a friction curve non-negative on the whole slip range 0 <= slip <= 1? (the ONE definition).

Negative friction accelerates a braking vehicle (a Burckhardt set with c3 > c1 sped the plant up to
1845 m/s), so the plant FMU refuses such curves, and scenario files are checked with the same function.
``fmu_sources/friction_common/friction_check.h`` is the C twin of :func:`negative_friction_problems`:
the same criterion with the same floating-point operations, so both refuse exactly the same sets.

The criterion is exact (no grid):

* Burckhardt ``mu(l) = c1 (1 - exp(-c2 l)) - c3 l`` with ``c1, c2 >= 0`` is concave with ``mu(0) = 0``,
  so its minimum on [0, 1] is at an end point: ``mu >= 0`` on [0, 1] iff ``mu(1) = c1 (1 - exp(-c2)) - c3 >= 0``.
* Magic Formula ``mu(l) = D sin(C atan(phi(B l)))``, ``phi(b) = b - E (b - atan b)``, ``B, C, D >= 0``:
  ``phi(0) = 0`` and ``phi'(b) = 1 - E + E / (1 + b^2)``, so ``phi`` rises on [0, B] for ``E <= 1`` and,
  for ``E > 1``, rises up to ``b0 = sqrt(1 / (E - 1))`` and falls after it. The values of
  ``atan(phi(B l))`` on [0, 1] therefore fill ``[min(0, a_end), a_max]`` with ``a_end = atan(phi(B))`` and
  ``a_max = atan(phi(min(B, b0)))``; with ``B, C, D > 0``, ``mu >= 0`` everywhere iff ``a_end >= 0`` and
  ``C a_max <= pi``. ``B = 0``, ``C = 0`` or ``D = 0`` give ``mu = 0`` everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

__all__ = ["negative_friction_problems", "MODEL_CODES", "PARAMETER_NAMES"]

#: friction model names -> the plant's / runway's ``friction_model`` code
MODEL_CODES = {"burckhardt": 0, "magic_formula": 1}
#: the coefficient names of each model code, in the order of the plant's inputs
PARAMETER_NAMES = {0: ("c1", "c2", "c3"), 1: ("B", "C", "D", "E")}


def _phi(b: float, e: float) -> float:
    return b - e * (b - math.atan(b))


def _model_code(model: int | str) -> int:
    if isinstance(model, str) and model.lower() in MODEL_CODES:
        return MODEL_CODES[model.lower()]
    if isinstance(model, int) and not isinstance(model, bool) and model in PARAMETER_NAMES:
        return model
    raise ValueError(f"friction model {model!r}: expected 0 / 'burckhardt' or 1 / 'magic_formula'")


def _coefficients(code: int, params: Sequence[float] | Mapping[str, float]) -> list[float]:
    names = PARAMETER_NAMES[code]
    if isinstance(params, Mapping):
        # Magic Formula coefficients by their plant input names (mf_B, ...) too
        keyed = {n: params[n] if n in params else params.get(f"mf_{n}") for n in names}
        missing = [n for n, value in keyed.items() if value is None]
        if missing:
            raise ValueError(f"friction parameters {dict(params)!r}: missing {missing} (expected {list(names)})")
        values = [keyed[n] for n in names]
    else:
        values = list(params)
        # the plant's 4-slot layout: Burckhardt (c1, c2, c3, unused)
        if not (len(values) == len(names) or (code == 0 and len(values) == 4)):
            raise ValueError(f"friction parameters {values!r}: expected {len(names)} values {list(names)}")
        values = values[:len(names)]
    out = []
    for name, value in zip(names, values):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"friction parameter {name} = {value!r}: expected a number")
        out.append(float(value))
    return out


def negative_friction_problems(model: int | str, params: Sequence[float] | Mapping[str, float]) -> list[str]:
    """The reasons why the curve has ``mu < 0`` somewhere in 0 <= slip <= 1 (or is not finite); [] if none.

    ``model``: 0 / ``"burckhardt"`` (``params`` c1, c2, c3; a 4th unused slot is allowed) or
    1 / ``"magic_formula"`` (``params`` B, C, D, E); ``params`` as a sequence in that order or a mapping by
    those names (Magic Formula also by the plant's input names mf_B, mf_C, mf_D, mf_E). Raises ValueError for an unknown model or a wrong number / type of parameters.
    """
    code = _model_code(model)
    names = PARAMETER_NAMES[code]
    p = _coefficients(code, params)
    bad = [f"{n} = {v!r}: expected a finite value" for n, v in zip(names, p) if not math.isfinite(v)]
    if bad:
        return bad
    if code == 0:
        c1, c2, c3 = p
        if c1 < 0.0 or c2 < 0.0:
            return [f"Burckhardt c1 = {c1!r}, c2 = {c2!r}: expected c1 >= 0 and c2 >= 0"]
        mu1 = c1 * (1.0 - math.exp(-c2)) - c3
        if mu1 < 0.0:
            return [f"Burckhardt c1 = {c1!r}, c2 = {c2!r}, c3 = {c3!r} give mu(slip = 1) = {mu1:.6g} < 0 "
                    "(negative friction accelerates the vehicle): expected c3 <= c1 (1 - exp(-c2))"]
        return []
    b, c, d, e = p
    if b < 0.0 or c < 0.0 or d < 0.0:
        return [f"Magic Formula B = {b!r}, C = {c!r}, D = {d!r}: expected B, C, D >= 0"]
    if b == 0.0 or c == 0.0 or d == 0.0:
        return []  # mu = 0 everywhere
    problems = []
    if math.atan(_phi(b, e)) < 0.0:
        problems.append(f"Magic Formula B = {b!r}, E = {e!r}: phi(slip = 1) = B - E (B - atan B) < 0, so mu < 0 "
                        "near full slip (negative friction accelerates the vehicle): expected E <= B / (B - atan B)")
        return problems  # the C twin reports the first problem only; so does this
    bm = b
    if e > 1.0:
        bm = min(bm, math.sqrt(1.0 / (e - 1.0)))
    a_max = math.atan(_phi(bm, e))
    if c * a_max > math.pi:
        problems.append(f"Magic Formula B = {b!r}, C = {c!r}, E = {e!r}: C atan(phi) reaches {c * a_max:.6g} > pi "
                        "on 0 <= slip <= 1, so mu = D sin(C atan(phi)) < 0 there (negative friction accelerates "
                        "the vehicle): expected C atan(phi) <= pi")
    return problems
