"""Metrics of a braking run.

- ``rmse_slip_opt``: RMS error of the set-point the controller received (the estimator's ``slip_opt_hat``,
  or the plant's ``slip_opt_true`` for the oracle) against the plant's ``slip_opt_true``, over every
  communication point of the braking (t = 0 up to, not including, the stop point, where the run ends
  before the estimator is read).
- ``stopping_distance_m``, ``braking_time_s``: the plant's x and t at the first communication point where
  ``stopped`` is true (v fell below the stop speed), i.e. from v0 to the stop speed. NaN when the run hit
  the scenario's ``t_max`` without stopping (``stopped`` is then false).
- ``oracle_distance_m``, ``oracle_time_s``: the same system with the plant's ``slip_opt_true`` as the
  set-point. For an open-loop run (no set-point is used) it is defined as the SMC closed loop with the
  oracle set-point and the closed-loop default Tb on the same scenario: what a slip controller fed a
  perfect estimate would have achieved where the pilot's fixed torque was applied.
- ``limit_distance_m``, ``limit_time_s``: the physics limit, braking at μ* of the surface in force from v0
  to the stop speed (``common.physics_limit.limit_distance`` over the scenario's surface schedule).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from optislip.cosim.master import RunResult


def slip_opt_rmse(result: RunResult, estimate: str = "controller.slip_ref") -> float:
    """RMS error of ``estimate`` (default: the controller's set-point) against the plant's slip_opt_true."""
    ref = result.signals[estimate]
    true = result.signals["plant.slip_opt_true"]
    n = len(ref) - 1 if result.stopped else len(ref)  # the stop row holds stale set-points
    if n <= 0:
        return float("nan")
    err = ref[:n] - true[:n]
    return float(np.sqrt(np.mean(err * err)))


def stopping(result: RunResult) -> tuple[float, float]:
    """(distance m, time s) from v0 to the stop speed; NaN, NaN when the run did not stop."""
    if not result.stopped:
        return float("nan"), float("nan")
    return float(result.signals["plant.x"][-1]), float(result.t[-1])


@functools.lru_cache(maxsize=256)
def limit(scenario: Any) -> tuple[float, float]:
    """The physics limit (distance m, time s) of ``scenario`` (braking at μ* of the surface in force).

    Cached per scenario (a multi-segment schedule integrates in Python, ~0.1 s)."""
    from optislip.common.physics_limit import limit_distance

    schedule = scenario.surface_at if len(scenario.segments) > 1 else scenario.segments[0].friction
    d, t = limit_distance(schedule, v0=scenario.v0, stop_speed=scenario.stop_speed, g=scenario.vehicle.g,
                          step=scenario.step)
    return float(d), float(t)


def run_metrics(result: RunResult, scenario: Any, *, controller: str, estimator: str, fmi_version: int,
                brake_request: float, estimate: str = "controller.slip_ref",
                limit_values: tuple[float, float] | None = None) -> dict[str, Any]:
    """The JSON-able metrics of one run (without the oracle; see ``with_oracle``); ``estimate`` names the
    recorded signal scored as the estimate (an open-loop observer's ``estimator_<name>.slip_opt_hat``);
    ``limit_values`` the scenario's precomputed ``limit`` (distance, time)."""
    d, t = stopping(result)
    ld, lt = limit_values if limit_values is not None else limit(scenario)
    return {
        "scenario": scenario.name,
        "controller": controller,
        "estimator": estimator,
        "fmi_version": int(fmi_version),
        "v0": float(scenario.v0),
        "brake_request_Nm": float(brake_request),
        "stopped": bool(result.stopped),
        "steps": int(result.steps),
        "rmse_slip_opt": slip_opt_rmse(result, estimate),
        "stopping_distance_m": d,
        "braking_time_s": t,
        "limit_distance_m": ld,
        "limit_time_s": lt,
        "oracle_distance_m": float("nan"),
        "oracle_time_s": float("nan"),
    }


def with_oracle(metrics: dict[str, Any], oracle: RunResult | dict[str, Any]) -> dict[str, Any]:
    """``metrics`` with the oracle distance and time filled in from an oracle run (or its metrics)."""
    out = dict(metrics)
    if isinstance(oracle, RunResult):
        d, t = stopping(oracle)
    else:
        d, t = oracle["stopping_distance_m"], oracle["braking_time_s"]
    out["oracle_distance_m"] = float(d)
    out["oracle_time_s"] = float(t)
    return out


def json_safe(metrics: dict[str, Any]) -> dict[str, Any]:
    """NaN/Inf → None so that the metrics are strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items()}
