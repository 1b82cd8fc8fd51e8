"""The RLS optimal-slip baseline (de Castro et al. 2011/2012 as reconstructed in algorithms.md §3.2-§3.3).

Linear parameterisation ``mu(lam) ~ theta^T phi(lam)``, ``phi = [1 - exp(-a1 lam), 1 - exp(-a2 lam), lam]``
with fixed rates a1 = 27.54, a2 = 77.35 (the minimax-fit choice of §3.2), identified by exponentially
weighted RLS; the peak of the fitted curve on a grid is the optimal-slip estimate, rate-limited.

Update order at each pair k (lambda_k, mu_k) at time t_k (the C rls_estimator must do exactly this):

0. plausibility (``inversion.classify_pair`` on the medians with the latest 9 non-locked pairs): a locked pair
   skips steps 1-7 and the entry below (``valid`` false, status 6, output as usual: the estimate held); any other
   pair enters the 9-pair ring and is booked by ``inversion.PlausibilityMonitor`` (block of 10 pairs, latched
   fault); an implausible or inconsistent pair, or any pair once a fault is latched, skips steps 1-7; while the
   monitor blocks, the output is ``fallback_slip_opt`` and ``valid`` false;
1. if ``lambda_k < lambda_min`` (0.005) (or v < min_speed, which the inversion already filters): skip
   steps 2-7, theta, P and lam_hat stay as they are;
2. ``phi = [1 - exp(-a1 lambda_k), 1 - exp(-a2 lambda_k), lambda_k]``; ``Pphi = P phi`` (row i:
   P[i][0] phi[0] + P[i][1] phi[1] + P[i][2] phi[2]); ``den = forgetting + phi . Pphi``; ``K = Pphi / den``;
3. ``err = mu_k - phi . theta`` (old theta); ``theta = theta + K err``;
4. ``P[i][j] = (P[i][j] - K[i] Pphi[j]) / forgetting`` for all i, j (uses P phi from step 2, i.e. phi^T P by
   symmetry);
5. ``tr = P[0][0] + P[1][1] + P[2][2]``; if ``tr > trace_max`` (1e3): ``P[i][j] *= trace_max / tr``;
6. ``lam_new = grid[i*]``, grid[i] = 0.020 + 0.001 i (i = 0..280, computed as ``lo + i step``), i* the FIRST
   index of the maximum of ``theta . phi(grid[i])``;
7. ``lam_hat += clip(lam_new - lam_hat, -rate_limit Te, +rate_limit Te)``, Te = ``sample_period``.

Output at every taken sample (pairs, skipped pairs and first samples alike):
``slip_opt_hat = clip(lam_hat + d(t_k), slip_opt_min, slip_opt_max)`` with the optional dither
``d(t) = dither_amplitude sin(2 pi dither_frequency t)`` (0 when ``dither`` is False).
Initial state: ``theta = THETA0`` (the least-squares fit of wet asphalt, computed from
:mod:`optislip.common.friction` on 2001 points of [0, 1]), ``P = p0 I`` (p0 = 10), ``lam_hat = 0.10``.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from optislip.common.friction import Burckhardt, get_surface
from optislip.common.vehicle import Vehicle

from . import inversion as inv
from .streaming import StreamingEstimator

A1 = 27.54
A2 = 77.35
FORGETTING = 0.995
P0 = 10.0
TRACE_MAX = 1e3
LAMBDA_MIN = 0.005
GRID_LO, GRID_STEP, GRID_N = 0.02, 0.001, 281   # 0.020 ... 0.300
RATE_LIMIT = 1.0
INITIAL_SLIP_OPT = 0.10
DITHER_AMPLITUDE = 0.01
DITHER_FREQUENCY = 5.0


def regressor(lam, a1: float = A1, a2: float = A2) -> np.ndarray:
    """phi(lam) = [1 - exp(-a1 lam), 1 - exp(-a2 lam), lam]; shape (..., 3)."""
    lam = np.asarray(lam, dtype=float)
    return np.stack([1.0 - np.exp(-a1 * lam), 1.0 - np.exp(-a2 * lam), lam], axis=-1)


def fit_theta(curve: Burckhardt, a1: float = A1, a2: float = A2, points: int = 2001) -> np.ndarray:
    """Least-squares theta of the linear parameterisation on ``points`` slips of [0, 1] (algorithms.md §3.2)."""
    lam = np.linspace(0.0, 1.0, points)
    theta, *_ = np.linalg.lstsq(regressor(lam, a1, a2), curve.mu(lam), rcond=None)
    return theta


#: The prior theta0: wet asphalt fitted by least squares.
THETA0 = fit_theta(get_surface("wet_asphalt"))

GRID = GRID_LO + GRID_STEP * np.arange(GRID_N)


class RLSEstimator(StreamingEstimator):
    """The RLS baseline with the streaming interface of :class:`estimator.streaming.StreamingEstimator`.

    ``window_fill`` counts the RLS updates done (saturating at 2**31 - 1); ``window_full`` is always True
    (the prior gives an estimate from the start).
    """

    def __init__(self, vehicle: Vehicle = Vehicle(), *, a1: float = A1, a2: float = A2,
                 forgetting: float = FORGETTING, p0: float = P0, trace_max: float = TRACE_MAX,
                 lambda_min: float = LAMBDA_MIN, rate_limit: float = RATE_LIMIT,
                 initial_slip_opt: float = INITIAL_SLIP_OPT, theta0: np.ndarray | None = None,
                 dither: bool = False, dither_amplitude: float = DITHER_AMPLITUDE,
                 dither_frequency: float = DITHER_FREQUENCY, **kwargs):
        checks = (("a1", a1, a1 > 0), ("a2", a2, a2 > 0), ("forgetting", forgetting, 0 < forgetting <= 1),
                  ("p0", p0, p0 > 0), ("trace_max", trace_max, trace_max > 0), ("lambda_min", lambda_min, lambda_min >= 0),
                  ("rate_limit", rate_limit, rate_limit >= 0), ("initial_slip_opt", initial_slip_opt, 0 <= initial_slip_opt <= 1),
                  ("dither_amplitude", dither_amplitude, dither_amplitude >= 0),
                  ("dither_frequency", dither_frequency, dither_frequency >= 0))
        for name, value, ok in checks:
            if not isinstance(value, (int, float)) or not math.isfinite(value) or not ok:
                raise ValueError(f"RLSEstimator {name} = {value!r} is out of range")
        self.a1, self.a2 = float(a1), float(a2)
        self.forgetting, self.p0, self.trace_max = float(forgetting), float(p0), float(trace_max)
        self.lambda_min, self.rate_limit = float(lambda_min), float(rate_limit)
        self.initial_slip_opt = float(initial_slip_opt)
        self.theta0 = (fit_theta(get_surface("wet_asphalt"), self.a1, self.a2) if theta0 is None and (a1, a2) != (A1, A2)
                       else np.array(THETA0 if theta0 is None else theta0, dtype=float).reshape(3))
        self.dither, self.dither_amplitude, self.dither_frequency = bool(dither), float(dither_amplitude), float(dither_frequency)
        self._grid_phi = regressor(GRID, self.a1, self.a2)
        super().__init__(vehicle, **kwargs)

    def _reset_estimator(self) -> None:
        self.theta = self.theta0.copy()
        self.P = np.eye(3) * self.p0
        self.lam_hat = self.initial_slip_opt
        self.updates = 0
        self.slip_opt_hat = self.clip(self.lam_hat)
        self.plausibility = inv.PlausibilityMonitor()
        self._recent: deque[tuple[float, float]] = deque(maxlen=inv.PLAUSIBILITY_PAIRS - 1)  # for the medians

    @property
    def window_fill(self) -> int:
        return min(self.updates, 2**31 - 1)

    @property
    def window_full(self) -> bool:
        return True

    def _output(self, t: float) -> None:
        d = self.dither_amplitude * math.sin(2.0 * math.pi * self.dither_frequency * t) if self.dither else 0.0
        self.slip_opt_hat = self.clip(self.lam_hat + d)

    def _sample_without_pair(self, t: float) -> None:
        if self.plausibility.fault != inv.STATUS_ESTIMATING:
            self._fall_back(t, self.plausibility.fault)
            return
        self._set_validity(t, True, self._ok_status())
        self._output(t)

    def _pair(self, lam: float, mu: float, t: float, mu_torque: float = math.nan) -> None:
        cls = inv.classify_pair(lam, mu, mu_torque, self._recent)
        fault = self.plausibility.fault
        if cls == inv.STATUS_WHEEL_LOCKED:  # no information on lambda*: no update, the estimate held
            if fault != inv.STATUS_ESTIMATING:
                self._fall_back(t, fault)
            else:
                self._set_validity(t, False, inv.STATUS_WHEEL_LOCKED)
                self._output(t)
            return
        self.plausibility.note(t, cls, lam, mu, inv.PLAUSIBILITY_PAIRS, self.fallback_slip_opt)
        self._recent.append((lam, mu))
        if cls == inv.STATUS_ESTIMATING and self.plausibility.fault == inv.STATUS_ESTIMATING and lam >= self.lambda_min:
            self._update(lam, mu)
        blocked = self.plausibility.blocked()
        if blocked is not None:  # while a bad pair is among the judged ones, or a fault is latched
            self._fall_back(t, blocked)
            return
        self._set_validity(t, True, self._ok_status())
        self._output(t)

    def _update(self, lam: float, mu: float) -> None:
        phi = np.array([1.0 - math.exp(-self.a1 * lam), 1.0 - math.exp(-self.a2 * lam), lam])
        P = self.P
        pphi = P @ phi
        den = self.forgetting + float(phi @ pphi)
        K = pphi / den
        err = mu - float(phi @ self.theta)
        self.theta = self.theta + K * err
        P = (P - np.outer(K, pphi)) / self.forgetting
        tr = P[0, 0] + P[1, 1] + P[2, 2]
        if tr > self.trace_max:
            P = P * (self.trace_max / tr)
        self.P = P
        lam_new = float(GRID[int(np.argmax(self._grid_phi @ self.theta))])
        step = self.rate_limit * self.inversion.sample_period
        self.lam_hat += min(max(lam_new - self.lam_hat, -step), step)
        self.updates += 1

    def fitted_mu(self, lam) -> np.ndarray:
        """The current fitted friction curve theta . phi(lam)."""
        return regressor(lam, self.a1, self.a2) @ self.theta
