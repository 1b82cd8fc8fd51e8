"""The physics limit of a stop: ideal braking at the peak friction mu* of the surface in force.

Every controller and estimator is scored against it (``cosim.metrics``: ``limit_distance_m``,
``limit_time_s``); it needs only the friction curves, so it lives beside them in the lowest layer.
"""

from __future__ import annotations

from optislip.common.friction import Burckhardt, FrictionLike, MagicFormula, check_friction

__all__ = ["limit_distance"]


def limit_distance(friction: FrictionLike, *, v0: float = 80.0, stop_speed: float = 1.0, g: float = 9.81,
                   step: float = 1e-3) -> tuple[float, float]:
    """(distance m, time s) of ideal braking at mu* of the surface in force, from v0 to stop_speed.

    One surface: the closed form ``(v0^2 - vs^2) / (2 g mu*)``, ``(v0 - vs) / (g mu*)``. A schedule
    ``(t, x) -> curve``: integrated with ``step`` (mu* held over each step, which is exact for constant
    deceleration; the last step is cut at the stop speed).
    """
    if not (v0 > stop_speed >= 0) or not (g > 0) or not (step > 0):
        raise ValueError(f"need v0 > stop_speed >= 0, g > 0, step > 0; got v0={v0!r}, stop_speed={stop_speed!r}, "
                         f"g={g!r}, step={step!r}")
    if isinstance(friction, (Burckhardt, MagicFormula)) or not callable(friction):
        mu_star = check_friction(friction, "friction").peak()[1]
        if mu_star <= 0:
            raise ValueError(f"the surface's peak friction is {mu_star!r}; it cannot stop the vehicle")
        return (v0 * v0 - stop_speed * stop_speed) / (2.0 * g * mu_star), (v0 - stop_speed) / (g * mu_star)
    v, x, k = float(v0), 0.0, 0
    mu_cache: dict[tuple, float] = {}
    while True:
        t = k * step
        surf = check_friction(friction(t, x), f"friction({t}, {x})")
        key = (surf.model, surf.params)
        if key not in mu_cache:
            mu_cache[key] = float(surf.peak()[1])
        dec = g * mu_cache[key]
        if dec <= 0:
            raise ValueError(f"peak friction {mu_cache[key]!r} at t = {t} s cannot stop the vehicle")
        v_new = v - dec * step
        if v_new <= stop_speed:
            tau = (v - stop_speed) / dec
            return x + v * tau - 0.5 * dec * tau * tau, t + tau
        x += step * (v + v_new) / 2.0
        v = v_new
        k += 1
        if t > 1e5:
            raise RuntimeError("limit_distance did not stop within 1e5 s")
