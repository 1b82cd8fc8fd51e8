"""Model inversion: measured (lambda, mu) pairs from v, omega and the applied brake torque.

This is the Python reference of the estimator FMUs (``slip_estimator``, ``rls_estimator``, any drop-in;
docs/contracts.md "Estimator FMU interface"). The C FMUs must reproduce it sample for sample, so every
detail is fixed here.

Equations (the paper's wheel equation, algorithms.md §2: it needs no accelerometer and, for this plant,
|J domega/dt| is < 1 % of Tw, so mu is governed by how well Tw is known, which the FMU is given exactly;
the vehicle equation mu = -dv/dt / g would need a differentiated ground speed and is biased on an aircraft
by drag and thrust):

    lambda_k = (v_k - r omega_k) / v_k
    raw_k    = (omega_k - omega_{k-1}) / (t_k - t_{k-1})          backward difference between samples
    d_k      = raw_k                         at the first difference after a (re)start
    d_k      = d_{k-1} + a (raw_k - d_{k-1}), a = dt / (tau + dt)  afterwards (tau = derivative_tau;
                                                                    tau = 0 gives d_k = raw_k)
    Tbar_k   = (integral of the brake_torque input over [t_{k-1}, t_k]) / (integrated time): held over each
               step (brake_torque_continuous false), or the straight line between its values at consecutive
               points (true: a sampled continuous signal, e.g. a measured torque behind an actuator)
    N_k      = normal_force_k if normal_force_k > 0 else M g       (0, the start value: input not connected)
    mu_k     = (J d_k + Tbar_k) / (r N_k)

Sampling schedule (:meth:`ModelInversion.communication_point`): samples are due at the instants
``n * sample_period`` (n = 0, 1, 2, ...). At a communication point ``t`` a sample is taken iff
``t >= n_next * Ts - 1e-9 * Ts``; then ``n_next = floor(t / Ts + 1e-9) + 1`` (anchored, no drift; at most one
sample per communication point, instants that fell between two points are skipped). The torque integral is
advanced in :meth:`ModelInversion.do_step` with the input held over ``[t, t + h]``. With
``brake_torque_continuous`` the torque of a point is known only at its doStep (an importer may set it after
reading the outputs), so the sample of the point is taken there: :meth:`ModelInversion.communication_point`
only records the inputs, and :meth:`ModelInversion.do_step` first adds the piece [t_prev_point, t] of the
straight line, then takes the sample due at t.

At a due sample, in this order:

1. ``invalid``: v, omega, Tbar or normal_force not finite, or v < 0, omega < 0, Tbar < 0, normal_force < 0 -> no pair; the inversion
   restarts (previous omega, derivative filter and torque integral are forgotten; the torque integral
   restarts from this point); a warning is logged.
2. ``slow``: v < min_speed -> no sample at all: nothing changes except the schedule (outputs held; the
   torque integral keeps running since the last sample).
3. ``first``: no previous sample since the start or a restart -> omega_{k-1} = omega_k, t_{k-1} = t_k,
   torque integral reset; lambda_k is reported, no pair.
4. ``pair``: the equations above; then omega_{k-1} = omega_k, t_{k-1} = t_k, torque integral reset.

A communication step longer than ``sample_period`` is warned about once (``step_warned``; status
STATUS_STEP_TOO_LONG while the estimate is otherwise valid).

Before the first taken sample, Tbar uses whatever was integrated since the start; the first sample only
initialises and resets it, so that value never enters a pair. :meth:`ModelInversion.push` takes one sample
with a given Tbar, bypassing the schedule and the integral (a stream of already-sampled signals).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from optislip.common.vehicle import Vehicle

log = logging.getLogger(__name__)

SCHEDULE_EPS = 1e-9

# The ``status`` output of the estimator FMUs (fmu_sources/estimator_common/estimator_sampling.h).
STATUS_ESTIMATING = 0          # valid: the estimator's own value
STATUS_FILLING = 1             # window filling
STATUS_BELOW_MIN_SPEED = 2     # v_meas < min_speed: no sample, outputs held
STATUS_INPUT_NOT_USABLE = 3    # NaN, Inf or negative input: sample dropped
STATUS_IMPLAUSIBLE_FRICTION = 4  # mu no tyre reaches: mass, inertia, radius or normal_force wrong
STATUS_SLIP_INCONSISTENT = 5   # slip contradicts the friction: radius wrong
STATUS_WHEEL_LOCKED = 6        # lambda ~ 1: lambda* not identifiable, last estimate held
STATUS_STEP_TOO_LONG = 7       # valid, but stepped slower than sample_period
STATUS_HELD_STATIC = 8         # valid, the last estimate held: the full window's slips lie within hold_slip_spread
STATUS_TEXT = {
    STATUS_ESTIMATING: "estimating",
    STATUS_FILLING: "filling the window",
    STATUS_BELOW_MIN_SPEED: "below min_speed",
    STATUS_INPUT_NOT_USABLE: "input not usable",
    STATUS_IMPLAUSIBLE_FRICTION: "implausible friction: check mass, inertia, radius and normal_force",
    STATUS_SLIP_INCONSISTENT: "slip inconsistent with the friction: check radius and the speed signals",
    STATUS_WHEEL_LOCKED: "wheel locked: optimal slip not identifiable, last estimate held",
    STATUS_STEP_TOO_LONG: "communication step longer than sample_period: estimate degraded",
    STATUS_HELD_STATIC: "estimate held: the window carries no new information (slip spread below hold_slip_spread)",
}
STATUS_LOG_INTERVAL = 0.25  # s of simulated time between two logged changes of valid

# Physical plausibility of a pair (slip_estimator/model.c uses the same numbers).
LOCK_SLIP = 0.98            # lambda at or above: wheel locked
MU_MAX = 1.3                # no tyre on a runway or road exceeds this friction
MU_BRAKING_MIN = -0.1       # below this while braking: the J domega/dt term or the load is wrong
MU_TORQUE_BRAKING = 0.02    # Tw / (r N) above this: braking
SLIP_NOISE = 0.05           # |lambda| within this: measurement noise (training data reach -0.033)
MU_FREE = 0.01              # |mu| below this: no friction force, the wheel rolls freely, lambda must be ~0
PLAUSIBILITY_PAIRS = 10     # a pair is judged on its medians with the window's latest PLAUSIBILITY_PAIRS - 1 pairs
FAULT_HIT = 10              # fault score per bad pair (-1 per plausible pair, floor 0)
FAULT_LATCH = 50            # score that latches the fault until reset: 5 bad pairs in a row, or > 1 in 11


def _median(x: list[float]) -> float:
    x = sorted(x)
    n = len(x)
    return x[n // 2] if n % 2 else 0.5 * (x[n // 2 - 1] + x[n // 2])


def classify_pair(lam: float, mu: float, mu_torque: float, earlier: Sequence[tuple[float, float]] = ()) -> int:
    """The plausibility class of a pair: STATUS_ESTIMATING (plausible), STATUS_WHEEL_LOCKED,
    STATUS_IMPLAUSIBLE_FRICTION or STATUS_SLIP_INCONSISTENT. ``mu_torque`` = Tbar / (r N) of the pair.
    ``earlier``: the window's pairs, oldest first; the lock is judged on the pair, the rest on the medians over the
    pair and the latest ``PLAUSIBILITY_PAIRS - 1`` of them (one pair's mu carries J times the differentiated
    wheel-speed noise, and one glitch or the step into or out of a lock gives one huge value: neither moves a
    median, while a wrong parameter moves them all)."""
    if lam >= LOCK_SLIP:
        return STATUS_WHEEL_LOCKED
    n = min(len(earlier), PLAUSIBILITY_PAIRS - 1)
    recent = [earlier[len(earlier) - 1 - i] for i in range(n)]
    lam = _median([lam] + [p[0] for p in recent])
    mu = _median([mu] + [p[1] for p in recent])
    if mu > MU_MAX or (mu < MU_BRAKING_MIN and mu_torque > MU_TORQUE_BRAKING):
        return STATUS_IMPLAUSIBLE_FRICTION
    # an unpowered wheel never turns faster than the ground (lambda < 0 beyond noise), and a wheel that
    # transmits no friction force rolls freely (lambda ~ 0): otherwise the radius (or a speed signal) is wrong
    if lam < -SLIP_NOISE or (lam > SLIP_NOISE and abs(mu) < MU_FREE):
        return STATUS_SLIP_INCONSISTENT
    return STATUS_ESTIMATING


class PlausibilityMonitor:
    """The fault bookkeeping of fmu_sources/estimator_common/plausibility.h: a bad (non-locked) pair blocks the
    estimate for ``block_pairs`` pairs and adds FAULT_HIT to a score that a plausible pair lowers by 1 (floor 0);
    at FAULT_LATCH the reason latches until reset (logged once)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """No bad pair seen."""
        self.bad_left = 0
        self.bad_status = STATUS_ESTIMATING
        self.bad_run = 0
        self.fault = STATUS_ESTIMATING

    def note(self, t: float, cls: int, lam: float, mu: float, block_pairs: int, fallback: float) -> None:
        """Book a non-locked pair of class ``cls`` (``classify_pair``)."""
        if cls != STATUS_ESTIMATING:
            self.bad_left, self.bad_status = block_pairs, cls
            if self.bad_run < FAULT_LATCH:
                self.bad_run += FAULT_HIT
            if self.bad_run >= FAULT_LATCH and self.fault == STATUS_ESTIMATING:
                self.fault = cls
                log.warning("t = %.6g s: implausible (slip, friction) pairs persist, the latest (%g, %g): %s; "
                            "the output stays at fallback_slip_opt = %g until reset", t, lam, mu, STATUS_TEXT[cls],
                            fallback)
        else:
            self.bad_run = max(self.bad_run - 1, 0)
            self.bad_left = max(self.bad_left - 1, 0)

    def blocked(self) -> Optional[int]:
        """The status while the estimate is blocked (a latched fault, or a bad pair within its block), else None."""
        if self.fault != STATUS_ESTIMATING:
            return self.fault
        if self.bad_left > 0:
            return self.bad_status
        return None


@dataclass(frozen=True)
class InversionSample:
    """Result of one due sample. ``kind``: "pair", "first", "slow" or "invalid"; ``lam``/``mu`` are NaN where
    the kind does not define them (mu only for "pair"; lam for "pair" and "first")."""

    kind: str
    t: float
    lam: float = math.nan
    mu: float = math.nan
    torque_mean: float = math.nan
    omega_dot: float = math.nan
    mu_torque: float = math.nan
    normal_force: float = 0.0       # the normal_force input of a pair (0: not connected)

    @property
    def is_pair(self) -> bool:
        """True when a (lambda, mu) pair was produced."""
        return self.kind == "pair"


def _check_positive(name: str, value: float, allow_zero: bool = False) -> float:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return float(value)


class ModelInversion:
    """The estimator FMUs' sampling and model inversion (see the module docstring for every rule)."""

    def __init__(self, vehicle: Vehicle = Vehicle(), *, sample_period: float = 1e-3, min_speed: float = 3.0,
                 derivative_tau: float = 0.0, brake_torque_continuous: bool = False):
        self.vehicle = vehicle
        if not isinstance(brake_torque_continuous, (bool, np.bool_)):
            raise ValueError(f"brake_torque_continuous must be true or false, got {brake_torque_continuous!r}")
        self.brake_torque_continuous = bool(brake_torque_continuous)
        self.sample_period = _check_positive("sample_period", sample_period)
        self.min_speed = _check_positive("min_speed", min_speed, allow_zero=True)
        self.derivative_tau = _check_positive("derivative_tau", derivative_tau, allow_zero=True)
        self._Mg = vehicle.mass * vehicle.g
        self.reset()

    def reset(self) -> None:
        """Back to the freshly instantiated state."""
        self._next_index = 0
        self._have_prev = False
        self._t_prev = 0.0
        self._w_prev = 0.0
        self._have_d = False
        self._d = 0.0
        self._torque_int = 0.0
        self._torque_time = 0.0
        self._have_tb_prev = False
        self._tb_prev = 0.0
        self._t_tb_prev = 0.0
        self._point: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # t, v, omega, N of the point
        self._t_now = 0.0
        self.n_invalid = 0
        self.step_warned = False

    # -- schedule and torque integral (FMU behaviour) ------------------------------------------------------
    def due(self, t: float) -> bool:
        """Whether a sample is due at communication point ``t``."""
        return t >= self._next_index * self.sample_period - SCHEDULE_EPS * self.sample_period

    def communication_point(self, t: float, v_meas: float, omega_meas: float,
                            normal_force: float = 0.0) -> Optional[InversionSample]:
        """Take the sample due at communication point ``t`` (inputs already set; ``normal_force`` 0: not
        connected); None if none is due."""
        self._t_now = float(t)
        self._point = (float(t), v_meas, omega_meas, normal_force)
        if self.brake_torque_continuous:
            return None  # sampled in do_step, once the point's torque is known
        if not self.due(t):
            return None
        self._next_index = math.floor(t / self.sample_period + SCHEDULE_EPS) + 1
        if self._torque_time > 0.0:
            tbar = self._torque_int / self._torque_time
        else:
            tbar = 0.0  # nothing integrated yet: only possible at a first sample, where Tbar is not used
        return self._sample(t, v_meas, omega_meas, tbar, normal_force)

    def do_step(self, h: float, brake_torque: float) -> Optional[InversionSample]:
        """The doStep of a communication step of length ``h`` from the last point: a held ``brake_torque`` is
        integrated over it; a continuous one is the torque at the point, its line from the previous point is
        integrated and the sample due at the point taken (returned; None otherwise). Warns once when ``h``
        exceeds ``sample_period``."""
        if h > self.sample_period * (1.0 + SCHEDULE_EPS) and not self.step_warned:
            self.step_warned = True
            log.warning("communication step %g s is longer than sample_period = %g s: the estimate degrades "
                        "(status %d); step at most every sample_period", h, self.sample_period, STATUS_STEP_TOO_LONG)
        t = self._t_now
        self._t_now = t + h
        if not self.brake_torque_continuous:
            self._torque_int += brake_torque * h
            self._torque_time += h
            return None
        if self._have_tb_prev and t > self._t_tb_prev:
            self._torque_int += 0.5 * (self._tb_prev + brake_torque) * (t - self._t_tb_prev)
            self._torque_time += t - self._t_tb_prev
        self._tb_prev, self._t_tb_prev, self._have_tb_prev = brake_torque, t, True
        sample = None
        if self.due(t):
            self._next_index = math.floor(t / self.sample_period + SCHEDULE_EPS) + 1
            tbar = self._torque_int / self._torque_time if self._torque_time > 0.0 else 0.0
            _, v, w, fn = self._point
            sample = self._sample(t, v, w, tbar, fn)
        return sample

    # -- one sample ------------------------------------------------------------------------------------------
    def push(self, t: float, v_meas: float, omega_meas: float, brake_torque_mean: float,
             normal_force: float = 0.0) -> InversionSample:
        """Take one sample at time ``t`` with the mean torque over [t_prev, t] given directly."""
        return self._sample(t, v_meas, omega_meas, brake_torque_mean, normal_force)

    def _restart(self) -> None:
        self._have_prev = False
        self._have_tb_prev = False
        self._have_d = False
        self._d = 0.0
        self._torque_int = 0.0
        self._torque_time = 0.0

    def _sample(self, t: float, v: float, w: float, tbar: float, fn: float = 0.0) -> InversionSample:
        finite = all(isinstance(q, (int, float, np.floating)) and math.isfinite(q) for q in (v, w, tbar, fn))
        if not finite or v < 0.0 or w < 0.0 or tbar < 0.0 or fn < 0.0:
            self.n_invalid += 1
            log.warning("estimator inputs at t = %.6g s are not usable (v_meas = %r m/s, omega_meas = %r rad/s, "
                        "mean brake_torque = %r N.m, normal_force = %r N; expected finite values >= 0): sample dropped",
                        t, v, w, tbar, fn)
            self._restart()
            return InversionSample("invalid", t)
        if v < self.min_speed or v == 0.0:
            return InversionSample("slow", t)
        veh = self.vehicle
        lam = (v - veh.radius * w) / v
        if not self._have_prev:
            self._have_prev = True
            self._t_prev, self._w_prev = t, w
            self._torque_int = 0.0
            self._torque_time = 0.0
            return InversionSample("first", t, lam=lam)
        dt = t - self._t_prev
        if not dt > 0.0:
            raise ValueError(f"sample times must increase: t = {t!r} after {self._t_prev!r}")
        raw = (w - self._w_prev) / dt
        if not self._have_d:
            self._d, self._have_d = raw, True
        else:
            self._d += dt / (self.derivative_tau + dt) * (raw - self._d)
        load = fn if fn > 0.0 else self._Mg  # the wheel's load; 0 = not connected: the static mass * g
        mu = (veh.inertia * self._d + tbar) / (veh.radius * load)
        self._t_prev, self._w_prev = t, w
        self._torque_int = 0.0
        self._torque_time = 0.0
        return InversionSample("pair", t, lam=lam, mu=mu, torque_mean=tbar, omega_dot=self._d,
                               mu_torque=tbar / (veh.radius * load), normal_force=float(fn))


def invert_signals(t: np.ndarray, v_meas: np.ndarray, omega_meas: np.ndarray, brake_torque: np.ndarray, *,
                   vehicle: Vehicle = Vehicle(), sample_period: float = 1e-3, min_speed: float = 3.0,
                   derivative_tau: float = 0.0, normal_force: np.ndarray | None = None,
                   brake_torque_continuous: bool = False) -> dict[str, np.ndarray]:
    """Run the FMU-exact inversion over signals at communication points ``t`` (row k: inputs at t_k;
    ``normal_force``: the wheel load at t_k, None: not connected;
    ``brake_torque[k]`` is the torque applied over [t_k, t_{k+1}], or with ``brake_torque_continuous`` the
    torque at t_k), e.g. an output of
    :func:`estimator.reference.simulate_reference`. Returns the pairs: ``t``, ``lam``, ``mu``, ``torque_mean``,
    ``omega_dot`` (one entry per pair)."""
    t = np.asarray(t, dtype=float)
    inv = ModelInversion(vehicle, sample_period=sample_period, min_speed=min_speed, derivative_tau=derivative_tau,
                         brake_torque_continuous=brake_torque_continuous)
    pairs: list[InversionSample] = []
    for k in range(t.size):
        fn = 0.0 if normal_force is None else float(normal_force[k])
        s = inv.communication_point(float(t[k]), float(v_meas[k]), float(omega_meas[k]), fn)
        if s is not None and s.is_pair:
            pairs.append(s)
        if k + 1 < t.size or brake_torque_continuous:  # a continuous torque's last point is sampled in its doStep
            h = float(t[k + 1] - t[k]) if k + 1 < t.size else sample_period
            s = inv.do_step(h, float(brake_torque[k]))
            if s is not None and s.is_pair:
                pairs.append(s)
    return {name: np.array([getattr(p, name) for p in pairs], dtype=float)
            for name in ("t", "lam", "mu", "torque_mean", "omega_dot", "mu_torque")}
