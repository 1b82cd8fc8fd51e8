"""Training windows the estimator really sees: closed- and open-loop braking runs of the NumPy reference.

The paper's windows are cut along a whole friction curve (a sweep of lambda over 0.05 per window). In a
braking run the estimator sees something else: in closed loop the window sits near the set-point (lambda
almost constant), at brake onset it holds the spin-down from lambda = 0, after a surface switch it mixes two
surfaces, and in open loop it may hold a locked wheel. This module generates such windows with
:func:`estimator.reference.simulate_batch` (the exact physics and controllers of the FMUs), passes the
measured signals through the FMU's inversion (:func:`invert_batch`, the vectorised equal of
:func:`estimator.inversion.invert_signals`, checked against it by the tests) and labels each window with
lambda* of the surface in force at its newest pair (so windows that straddle a switch are labelled with the
new surface: the network learns to trust the newest pairs when the window is inconsistent).

What is randomised (:class:`ClosedLoopConfig`, every range a config key):

* surfaces: Burckhardt curves drawn uniformly from a friction box (wider than the paper's cube), a share of
  Pacejka Magic-Formula tyres; only curves with an interior peak lambda* in ``lambda_star_range`` are kept;
* runways: 1 to ``max_segments`` segments, each ending after a random time or a random distance;
* vehicles: mass, wheel inertia, radius (one vehicle per simulated batch), initial speed per run;
* controller: open loop (pilot torque a random multiple of the initial surface's steady peak torque), PI or
  SMC with the slip_controller's default gains (closed-loop Tb = twice the dry-asphalt steady torque of the
  vehicle, like the scenarios);
* set-point (closed loop): the true lambda* of the surface in force with a piecewise-constant relative and
  absolute error, a lag after each switch (an estimator still on the old surface), optional dither, the
  fallback set-point over the first window fill; or a piecewise-constant random set-point;
* sensor noise on v and omega (white, per sample), a share of runs noise-free.

All randomness comes from one seed (``numpy.random.SeedSequence``): same config, same windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable

import numpy as np

import json
from pathlib import Path

from optislip.common.components import controller as controller_spec
from optislip.common.friction import Burckhardt, MagicFormula, burckhardt_peak, get_surface
from optislip.common.vehicle import Vehicle

from .dataset import WindowSet
from .onnx_model import pad_partial_window
from .reference import simulate_batch


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Every knob of the closed-loop window generator (see the module docstring)."""

    seed: int = 7
    window: int = 50                   # P pairs (must equal the model's)
    runs: int = 1536                   # braking runs in total
    batch: int = 64                    # runs simulated at once (one vehicle per batch)
    t_max: float = 3.0                 # s simulated per run (runs are short; random v0 covers low speeds)
    step: float = 1e-3                 # communication step = sample period (the FMU default)
    stride: int = 10                   # window stride away from switches / brake onset
    dense_span: int = 80               # pairs after brake onset and after each switch cut with stride 1
    min_speed: float = 3.0             # the estimator's min_speed
    fallback_slip_opt: float = 0.1     # set-point while the estimator's window fills
    min_window_pairs: int = 0          # > 0: also partial windows at brake onset (k = this .. P-1 pairs, padded
                                       # with the oldest pair) for a model that estimates before its window is
                                       # full; the fallback then holds only until k pairs. 0: full windows only
    # surfaces
    c1: tuple[float, float] = (0.10, 1.50)
    c2: tuple[float, float] = (15.0, 120.0)
    c3: tuple[float, float] = (0.0, 0.70)
    lambda_star_range: tuple[float, float] = (0.03, 0.35)
    min_mu_at_1_ratio: float = 0.3     # mu(1) >= this * mu* (no curve collapsing to zero at lock)
    diagonal_share: float = 0.5        # share of Burckhardt curves drawn near a "road family" diagonal
    diagonal_from: tuple[float, float, float] = (0.15, 100.0, 0.05)   # snow-like end (c1, c2, c3)
    diagonal_to: tuple[float, float, float] = (1.40, 20.0, 0.60)      # dry-like end
    diagonal_jitter: float = 0.12      # Gaussian offset, as a fraction of the diagonal's extent per axis
    mf_share: float = 0.15             # share of Magic-Formula surfaces
    mf_B: tuple[float, float] = (4.0, 14.0)
    mf_C: tuple[float, float] = (1.3, 2.0)
    mf_D: tuple[float, float] = (0.1, 1.3)
    mf_E: tuple[float, float] = (-0.5, 1.0)
    max_segments: int = 5
    segment_time: tuple[float, float] = (0.25, 2.0)     # s, a time-ended segment's duration
    segment_distance: tuple[float, float] = (10.0, 120.0)  # m, a distance-ended segment's length
    distance_share: float = 0.4
    # vehicles
    mass: tuple[float, float] = (600.0, 4000.0)
    inertia: tuple[float, float] = (0.2, 2.5)
    radius: tuple[float, float] = (0.22, 0.55)
    nominal_vehicle_share: float = 0.35  # batches with the paper's vehicle
    v0: tuple[float, float] = (8.0, 95.0)
    # controllers and set-points
    controller_shares: tuple[float, float, float] = (0.2, 0.4, 0.4)   # none, pi, smc
    open_loop_torque: tuple[float, float] = (0.6, 1.8)  # x steady peak torque of the initial surface
    open_loop_exact_share: float = 0.4                  # open-loop runs at exactly 1 x (the paper's Tb)
    rel_error: float = 0.25            # set-point = lambda* (1 + a) + b, a ~ N(0, rel_error) ...
    abs_error: float = 0.015           # ... b ~ N(0, abs_error), redrawn every `error_hold` s
    error_hold: tuple[float, float] = (0.1, 1.0)
    exact_share: float = 0.3           # share of error intervals with a = b = 0 (a converged estimator)
    lag: tuple[float, float] = (0.0, 0.3)   # s the set-point keeps the old surface's lambda* after a switch
    random_ref_share: float = 0.15     # runs with a piecewise-constant random set-point instead
    random_ref: tuple[float, float] = (0.02, 0.35)
    jitter_share: float = 0.5          # runs whose set-point carries fast coloured noise (an estimator's chatter)
    jitter_std: tuple[float, float] = (0.0, 0.04)
    jitter_tau: tuple[float, float] = (0.001, 0.03)   # s, correlation time of that noise
    dither_share: float = 0.3
    dither_amplitude: tuple[float, float] = (0.0, 0.015)
    dither_frequency: tuple[float, float] = (2.0, 10.0)
    fallback_share: float = 0.8        # runs whose set-point is the fallback during the first window fill
    # sensors
    noise_share: float = 0.5
    speed_noise_std: tuple[float, float] = (0.0, 0.05)       # m/s
    wheel_speed_noise_std: tuple[float, float] = (0.0, 0.02)  # rad/s
    # Foreign loops (issue 14; every share 0 by default, which leaves the windows of earlier stages as they were):
    # aircraft main-gear wheels, a one-step-late controller (Jacobi masters), a brake actuator lag, a varying
    # normal load (the estimator then gets the normal force), other controller gains, a quantised wheel speed.
    aircraft_vehicle_share: float = 0.0     # batches with an aircraft wheel instead of a car one
    aircraft_mass: tuple[float, float] = (2000.0, 25000.0)       # kg per braked wheel (log-uniform)
    aircraft_inertia_ratio: tuple[float, float] = (0.004, 0.02)  # J / (r^2 M) (log-uniform)
    aircraft_radius: tuple[float, float] = (0.3, 0.6)            # m
    delay_share: float = 0.0                # runs whose torque reaches the plant one communication step late
    actuator_share: float = 0.0             # runs with a first-order brake actuator
    actuator_tau: tuple[float, float] = (0.01, 0.05)             # s
    load_share: float = 0.0                 # runs with a varying normal load N = M g clip(a + b cos(2 pi f t + p))
    load_mean: tuple[float, float] = (0.6, 0.85)
    load_amplitude: tuple[float, float] = (0.0, 0.2)
    load_frequency: tuple[float, float] = (0.2, 1.0)             # Hz
    gain_share: float = 0.0                 # batches with the controller's gains scaled (PI kp, ki; SMC beta)
    gain_scale: tuple[float, float] = (0.5, 2.0)                 # log-uniform factor
    quantum_share: float = 0.0              # runs with a quantised wheel speed
    wheel_speed_quantum: tuple[float, float] = (0.0, 0.05)       # rad/s

    @staticmethod
    def from_dict(d: dict[str, Any], source: str = "<dict>") -> "ClosedLoopConfig":  # noqa: C901
        """A config from a table (e.g. ``[closed_loop]`` of a TOML file); one ``ValueError`` lists every
        unknown key or wrong value."""
        known = {f.name: f for f in fields(ClosedLoopConfig)}
        base = ClosedLoopConfig()
        problems: list[str] = []
        kw: dict[str, Any] = {}
        for key, value in d.items():
            if key not in known:
                problems.append(f"{key}: unknown key (known: {', '.join(known)})")
                continue
            default = getattr(base, key)
            if isinstance(default, tuple):
                if not (isinstance(value, (list, tuple)) and len(value) == len(default)
                        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                for x in value)):
                    problems.append(f"{key} = {value!r}: expected {len(default)} finite numbers")
                    continue
                value = tuple(float(x) for x in value)
                if len(default) == 2 and value[0] > value[1] and not key.startswith("diagonal"):
                    problems.append(f"{key} = {list(value)!r}: expected [low, high] with low <= high")
                    continue
            elif isinstance(default, int):
                low = 0 if key in ("seed", "min_window_pairs") else 1
                if not (isinstance(value, int) and not isinstance(value, bool)) or value < low:
                    problems.append(f"{key} = {value!r}: expected an integer >= {low}")
                    continue
            else:
                if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                        and value >= 0):
                    problems.append(f"{key} = {value!r}: expected a finite number >= 0")
                    continue
                value = float(value)
            kw[key] = value
        cfg = replace(base, **kw) if not problems else base
        if not problems:
            problems += cfg.problems()
        if problems:
            raise ValueError(f"invalid closed-loop config {source}:\n  - " + "\n  - ".join(problems))
        return cfg

    def problems(self) -> list[str]:
        """Cross-field checks."""
        out = []
        if abs(sum(self.controller_shares) - 1.0) > 1e-9 or min(self.controller_shares) < 0:
            out.append(f"controller_shares = {list(self.controller_shares)}: expected 3 shares >= 0 summing to 1")
        for name in ("mf_share", "diagonal_share", "jitter_share", "distance_share", "nominal_vehicle_share",
                     "open_loop_exact_share", "exact_share",
                     "random_ref_share", "dither_share", "fallback_share", "noise_share",
                     "aircraft_vehicle_share", "delay_share", "actuator_share", "load_share", "gain_share",
                     "quantum_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                out.append(f"{name} = {getattr(self, name)!r}: expected a share in [0, 1]")
        if not 0.0 < self.lambda_star_range[0] < self.lambda_star_range[1] < 1.0:
            out.append(f"lambda_star_range = {list(self.lambda_star_range)}: expected 0 < low < high < 1")
        if self.c2[0] <= 0 or self.mass[0] <= 0 or self.inertia[0] <= 0 or self.radius[0] <= 0 or self.v0[0] <= 0:
            out.append("c2, mass, inertia, radius and v0 ranges must be > 0")
        if self.step <= 0 or self.t_max <= 0:
            out.append("step and t_max must be > 0")
        if not (0 < self.aircraft_mass[0] <= self.aircraft_mass[1] and 0 < self.aircraft_inertia_ratio[0]
                <= self.aircraft_inertia_ratio[1] and 0 < self.aircraft_radius[0] <= self.aircraft_radius[1]
                and 0 < self.actuator_tau[0] <= self.actuator_tau[1] and 0 < self.gain_scale[0] <= self.gain_scale[1]
                and 0.5 <= self.load_mean[0] <= self.load_mean[1] <= 1.0):
            out.append("aircraft_mass, aircraft_inertia_ratio, aircraft_radius, actuator_tau and gain_scale ranges must "
                       "be 0 < low <= high, load_mean within [0.5, 1]")
        if self.min_window_pairs > self.window:
            out.append(f"min_window_pairs = {self.min_window_pairs} exceeds window = {self.window}")
        return out

    @property
    def first_estimate_pairs(self) -> int:
        """Pairs the estimator needs before its first estimate (``min_window_pairs``, or P when 0)."""
        return self.min_window_pairs or self.window


# --------------------------------------------------------------------------------------------------------
# Random surfaces, runways, vehicles


def random_burckhardt(rng: np.random.Generator, cfg: ClosedLoopConfig) -> Burckhardt:
    """A Burckhardt curve uniform in the config's box with an interior peak in ``lambda_star_range`` and
    ``mu(1) >= min_mu_at_1_ratio * mu*`` (rejection sampling)."""
    lo_star, hi_star = cfg.lambda_star_range
    diag = rng.random() < cfg.diagonal_share
    a, b = np.asarray(cfg.diagonal_from), np.asarray(cfg.diagonal_to)
    for _ in range(10000):
        if diag:
            c1, c2, c3 = a + rng.random() * (b - a) + cfg.diagonal_jitter * np.abs(b - a) * rng.standard_normal(3)
            if c1 <= 0 or c2 <= 1.0 or c3 < 0:
                continue
        else:
            c1, c2, c3 = rng.uniform(cfg.c1[0], cfg.c1[1]), rng.uniform(cfg.c2[0], cfg.c2[1]), rng.uniform(*cfg.c3)
        lam, mu = burckhardt_peak(c1, c2, c3)
        if not (lo_star <= lam <= hi_star) or mu <= 0.03:
            continue
        if c1 * (1 - math.exp(-c2)) - c3 < cfg.min_mu_at_1_ratio * mu:
            continue
        return Burckhardt(float(c1), float(c2), float(c3))
    raise RuntimeError("could not draw a Burckhardt curve inside the configured box and peak range")


def random_magic_formula(rng: np.random.Generator, cfg: ClosedLoopConfig) -> MagicFormula:
    """A Magic-Formula tyre with an interior peak in ``lambda_star_range`` (rejection sampling)."""
    lo_star, hi_star = cfg.lambda_star_range
    for _ in range(10000):
        mf = MagicFormula(float(rng.uniform(*cfg.mf_B)), float(rng.uniform(*cfg.mf_C)), float(rng.uniform(*cfg.mf_D)),
                          float(rng.uniform(*cfg.mf_E)))
        lam, mu = mf.peak()
        if not (lo_star <= lam <= hi_star) or mu <= 0.03:
            continue
        if float(mf.mu(1.0)) < cfg.min_mu_at_1_ratio * mu or float(np.min(mf.mu(np.linspace(0, 1, 101)))) < 0:
            continue
        return mf
    raise RuntimeError("could not draw a Magic-Formula curve inside the configured ranges")


@dataclass
class Runway:
    """A random surface schedule: curves, and each segment's end (kind 1 time / 2 distance, value)."""

    curves: list
    end_kind: list[int]
    end: list[float]
    lam_star: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        self.lam_star = np.array([float(c.peak()[0]) for c in self.curves])


def random_runway(rng: np.random.Generator, cfg: ClosedLoopConfig, surfaces: Any = None) -> Runway:
    """1..max_segments segments of one friction family with random time or distance ends; ``surfaces``: an
    object whose ``draw(rng)`` gives each segment's curve instead (a domain's, ``estimator.domain_data``)."""
    n = int(rng.integers(1, cfg.max_segments + 1))
    if surfaces is not None:
        curves = [surfaces.draw(rng) for _ in range(n)]
    else:
        mf = rng.random() < cfg.mf_share
        curves = [random_magic_formula(rng, cfg) if mf else random_burckhardt(rng, cfg) for _ in range(n)]
    kinds, ends = [], []
    t_end, x_end = 0.0, 0.0
    for i in range(n - 1):
        if rng.random() < cfg.distance_share:
            x_end += rng.uniform(*cfg.segment_distance)
            kinds.append(2)
            ends.append(x_end)
        else:
            t_end += rng.uniform(*cfg.segment_time)
            kinds.append(1)
            ends.append(t_end)
    kinds.append(0)
    ends.append(0.0)
    return Runway(curves, kinds, ends)


def steady_peak_torque(curve, vehicle: Vehicle) -> float:
    """The wheel torque (N m) holding the slip at the curve's peak: mu* g (r M + J (1 - lam*) / r)."""
    lam, mu = curve.peak()
    return float(mu * vehicle.g * (vehicle.radius * vehicle.mass + vehicle.inertia * (1.0 - lam) / vehicle.radius))


# --------------------------------------------------------------------------------------------------------
# The FMU's inversion, vectorised over runs


def invert_batch(v_meas: np.ndarray, omega_meas: np.ndarray, brake_torque: np.ndarray, n_rows: np.ndarray, *,
                 vehicle: Vehicle, step: float, min_speed: float = 3.0,
                 normal_force: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The estimator FMU's inversion (:mod:`estimator.inversion`, ``derivative_tau = 0``, sample period =
    the communication step) over (T, B) signals of :func:`simulate_batch`.

    Row k of each signal is the value at the communication point t_k; ``brake_torque[k]`` is applied over
    [t_k, t_{k+1}]. A sample is *usable* when v, omega are finite and >= 0 and v >= min_speed; row k gives a
    pair when samples k-1 and k are usable (an unusable sample restarts the inversion, so the next usable one
    only initialises). The stop row (``n_rows - 1``) and everything after it give nothing (the master ends
    the run before the estimator is read there), and neither does anything after the first slow sample (the
    speed only falls). Returns ``lam``, ``mu`` (T, B) and ``pair`` (T, B) bool.
    """
    J, r, M, g = vehicle.inertia, vehicle.radius, vehicle.mass, vehicle.g
    T, B = v_meas.shape
    with np.errstate(invalid="ignore", divide="ignore"):
        finite = np.isfinite(v_meas) & np.isfinite(omega_meas)
        ok = finite & (v_meas >= 0) & (omega_meas >= 0)
        slow = ok & (v_meas < min_speed)
        rows = np.arange(T)[:, None]
        first_slow = np.where(slow.any(axis=0), np.argmax(slow, axis=0), T)
        live = (rows < (n_rows - 1)[None, :]) & (rows < first_slow[None, :])
        usable = ok & ~slow & live
        lam = (v_meas - r * omega_meas) / v_meas
        pair = np.zeros((T, B), dtype=bool)
        pair[1:] = usable[1:] & usable[:-1]
        mu = np.full((T, B), np.nan)
        load = r * M * g if normal_force is None else r * normal_force[1:]   # the FMU's normal_force input
        mu[1:] = (J * ((omega_meas[1:] - omega_meas[:-1]) / step) + brake_torque[:-1]) / load
    mu = np.where(pair, mu, np.nan)
    lam = np.where(pair, lam, np.nan)
    return {"lam": lam, "mu": mu, "pair": pair}


# --------------------------------------------------------------------------------------------------------
# The estimator FMU and the controller, batched (for estimators in the loop)


class BatchEstimator:
    """B estimator FMUs at once (FMU semantics with sample period = communication step, derivative_tau = 0):
    inversion, window of P pairs, fallback until the model's minimum fill (partial windows padded with their
    oldest pair), clip, envelope check of the model's metadata."""

    def __init__(self, model_path: str | Path, B: int, vehicle: Vehicle, step: float, *,
                 min_speed: float | None = None, default_min_speed: float = 3.0, fallback: float = 0.1,
                 lo: float = 0.02, hi: float = 0.4, fmu: dict[str, float] | None = None):
        from .onnx_model import OnnxSlipModel

        self.model = OnnxSlipModel(model_path)
        if min_speed is None:  # as the FMU: the model's declared default, else default_min_speed (FMU: 3 m/s)
            min_speed = self.model.start_values.get("min_speed", default_min_speed)
        self.P = self.model.window
        self.min_pairs = self.model.min_window_pairs
        self.B, self.veh, self.h = B, vehicle, step
        self.min_speed, self.fallback, self.lo, self.hi = min_speed, fallback, lo, hi
        # hold and low-pass as the FMU would with the model's own declared start values (a model that declares
        # none ran without them when its stage was trained: its windows stay the recorded ones)
        # ``fmu``: start values to run the policy with instead (the FMU defaults it will be deployed with)
        own = {**self.model.start_values, **(fmu or {})}
        self.hold = float(own.get("hold_slip_spread", 0.0))
        self.tau = float(own.get("output_tau", 0.0))
        self.lam64 = np.zeros((B, self.P))     # the window's slips in double precision (the FMU's spread test)
        self.have_hat = np.zeros(B, bool)
        meta = Path(model_path).with_suffix(".json")
        rng = json.loads(meta.read_text()).get("training_input_ranges") if meta.is_file() else None
        self.env = ((rng["lambda"][0], rng["lambda"][1], rng["mu"][0], rng["mu"][1]) if rng
                    else (0.0, 1.0, 0.0, math.inf))
        self.win = np.zeros((B, self.P, 2), np.float32)
        self.fill = np.zeros(B, np.int64)
        self.inside = np.zeros((B, self.P), bool)
        self.prev_ok = np.zeros(B, bool)
        self.w_prev = np.zeros(B)
        self.hat = np.full(B, fallback)

    def sample(self, v: np.ndarray, w: np.ndarray, tw_prev: np.ndarray, active: np.ndarray,
               normal_force: np.ndarray | None = None) -> np.ndarray:
        veh = self.veh
        load = veh.radius * veh.mass * veh.g if normal_force is None else veh.radius * normal_force
        ok = np.isfinite(v) & np.isfinite(w) & (v >= 0) & (w >= 0) & active
        invalid = active & ~ok
        slow = ok & (v < self.min_speed)
        use = ok & ~slow
        pair = use & self.prev_ok
        with np.errstate(invalid="ignore", divide="ignore"):
            lam = (v - veh.radius * w) / v
            mu = (veh.inertia * (w - self.w_prev) / self.h + tw_prev) / load
        if np.any(pair):
            idx = np.flatnonzero(pair)
            self.win[idx, :-1] = self.win[idx, 1:]
            self.win[idx, -1, 0] = lam[idx]
            self.win[idx, -1, 1] = mu[idx]
            self.lam64[idx, :-1] = self.lam64[idx, 1:]
            self.lam64[idx, -1] = lam[idx]
            self.inside[idx, :-1] = self.inside[idx, 1:]
            l0, l1, m0, m1 = self.env
            self.inside[idx, -1] = (lam[idx] >= l0) & (lam[idx] <= l1) & (mu[idx] >= m0) & (mu[idx] <= m1)
            self.fill[idx] = np.minimum(self.fill[idx] + 1, self.P)
            full = idx[self.fill[idx] >= self.min_pairs]
            if full.size:
                x = self.win[full].copy()
                inside = self.inside[full].copy()
                for r in np.flatnonzero(self.fill[full] < self.P):  # partial: its real pairs are the newest
                    k = self.P - int(self.fill[full[r]])
                    x[r] = pad_partial_window(x[r, k:], self.P)
                    inside[r, :k] = inside[r, k]
                y = self.model.predict(x.reshape(full.size, -1)).astype(np.float64)
                y = np.where(np.isfinite(y), np.clip(y, self.lo, self.hi), self.fallback)
                y = np.where(inside.all(axis=1), y, self.fallback)
                if self.hold > 0:   # a full window without new information keeps the last estimate (FMU status 8)
                    w64 = self.lam64[full]
                    static = ((self.fill[full] >= self.P) & self.have_hat[full]
                              & (w64.max(axis=1) - w64.min(axis=1) < self.hold))
                    y = np.where(static, self.hat[full], y)
                if self.tau > 0:
                    a = self.h / (self.tau + self.h)
                    filt = self.have_hat[full] & ~(static if self.hold > 0 else False)
                    y = np.where(filt, self.hat[full] + a * (y - self.hat[full]), y)
                self.hat[full] = y
                self.have_hat[full] = True
            notfull = idx[self.fill[idx] < self.min_pairs]
            self.hat[notfull] = self.fallback
        self.hat[invalid] = self.fallback
        # Restart after an invalid sample; a usable sample becomes the previous one; slow: nothing changes.
        self.prev_ok = np.where(invalid, False, np.where(use, True, self.prev_ok))
        self.w_prev = np.where(use, w, self.w_prev)
        return self.hat.copy()


class ControllerMirror:
    """The slip controller's law (docs/contracts.md), replicated to know the torque an in-loop estimator will
    be given at the next sample (simulate_batch only exposes it afterwards; callers check it against the
    simulator's ``brake_torque``)."""

    def __init__(self, controller: str, brake_request: np.ndarray, step: float):
        from .reference import _controller_params

        self.mode = controller_spec(controller).mode  # ValueError naming an unknown controller
        self.cp = _controller_params(None) if self.mode else None
        self.tb = np.asarray(brake_request, dtype=float)
        self.h = step
        self.integ = np.zeros(self.tb.shape)
        self.sigma = np.zeros(self.tb.shape)

    def torque(self, ref: np.ndarray, slip: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Torque applied over [t, t + h] for the inputs at t; advances the controller state."""
        cp, e = self.cp, ref - slip
        if self.mode == 0:
            return self.tb * 1.0
        rho = (np.clip(v / cp["schedule_speed"], cp["schedule_min_ratio"], 1.0) if cp["gain_scheduling"]
               else np.ones_like(v))
        if self.mode == 1:
            u_raw = cp["kp"] * rho * e + cp["ki"] * rho * self.integ
            cond = ((u_raw > 0) & (u_raw < 1)) | ((u_raw >= 1) & (e < 0)) | ((u_raw <= 0) & (e > 0))
            self.integ = np.where(cond, self.integ + e * self.h, self.integ)
            return self.tb * np.clip(u_raw, 0.0, 1.0)
        eps_s = cp["smc_eps"] / rho
        sat = np.clip((e + cp["smc_k0"] * self.sigma) / eps_s, -1.0, 1.0)
        self.sigma = self.sigma + self.h * (-cp["smc_k0"] * self.sigma + eps_s * sat)
        return self.tb * np.clip(0.5 + cp["smc_beta"] * sat, 0.0, 1.0)


# --------------------------------------------------------------------------------------------------------
# One batch of runs


def _segment_index(rw: Runway, t: float, x: float, idx: int) -> int:
    while idx < len(rw.curves) - 1:
        kind, end = rw.end_kind[idx], rw.end[idx]
        if (kind == 1 and t >= end) or (kind == 2 and x >= end):
            idx += 1
        else:
            break
    return idx


def simulate_runs(rng: np.random.Generator, cfg: ClosedLoopConfig, controller: str, n: int,
                  vehicle: Vehicle, *, policy: str | Path | None = None, policy_share: float = 0.0,
                  policy_fmu: dict[str, float] | None = None,
                  policy_rng: np.random.Generator | None = None, surfaces: Any = None) -> dict[str, Any]:
    """Simulate ``n`` random runs with one controller and vehicle; returns the batch output of
    :func:`simulate_batch` plus ``v_meas``, ``omega_meas`` (noisy), ``segment`` (T, B) and the runways.

    ``policy``: an estimator ONNX model; in closed loop, a share ``policy_share`` of the runs then takes its
    set-point from that estimator in the loop (:class:`BatchEstimator` on the noisy measurements, as the FMU),
    so the windows are the ones the estimator itself induces (on-policy data, DAgger-style); its random draws
    come from ``policy_rng`` so that the other runs are the same as without a policy. ``surfaces``: see
    :func:`random_runway`."""
    runways = [random_runway(rng, cfg, surfaces) for _ in range(n)]
    seg = np.zeros(n, dtype=np.int64)
    models = np.array([rw.curves[0].model for rw in runways])
    max_seg = max(len(rw.curves) for rw in runways)
    ptab = np.zeros((n, max_seg, 4))
    lstab = np.zeros((n, max_seg))
    for i, rw in enumerate(runways):
        for j, c in enumerate(rw.curves):
            ptab[i, j] = c.params
            lstab[i, j] = rw.lam_star[j]
    seg_log: list[np.ndarray] = []
    x_now = np.zeros(n)

    def friction(t: float, x: np.ndarray):
        for i, rw in enumerate(runways):
            seg[i] = _segment_index(rw, t, float(x[i]), int(seg[i]))
        x_now[:] = x
        seg_log.append(seg.copy())
        return models, ptab[np.arange(n), seg]

    # Set-point model (closed loop).
    P = cfg.window
    random_ref = rng.random(n) < cfg.random_ref_share
    fallback = rng.random(n) < cfg.fallback_share
    dither_amp = np.where(rng.random(n) < cfg.dither_share, rng.uniform(*cfg.dither_amplitude, n), 0.0)
    dither_f = rng.uniform(*cfg.dither_frequency, n)
    lag = rng.uniform(*cfg.lag, n)
    jit_std = np.where(rng.random(n) < cfg.jitter_share, rng.uniform(*cfg.jitter_std, n), 0.0)
    jit_a = np.exp(-cfg.step / rng.uniform(*cfg.jitter_tau, n))
    jit = np.zeros(n)
    state = {"a": np.zeros(n), "b": np.zeros(n), "next": np.zeros(n), "ref": rng.uniform(*cfg.random_ref, n),
             "last_seg": np.zeros(n, dtype=np.int64), "switch_t": np.full(n, -1e9), "shown": lstab[:, 0].copy()}

    def slip_ref(t: float, v: np.ndarray, slip: np.ndarray) -> np.ndarray:
        redraw = t >= state["next"]
        if np.any(redraw):
            k = int(redraw.sum())
            exact = rng.random(k) < cfg.exact_share
            state["a"][redraw] = np.where(exact, 0.0, rng.normal(0.0, cfg.rel_error, k))
            state["b"][redraw] = np.where(exact, 0.0, rng.normal(0.0, cfg.abs_error, k))
            state["ref"][redraw] = rng.uniform(*cfg.random_ref, k)
            state["next"][redraw] = t + rng.uniform(*cfg.error_hold, k)
        changed = seg != state["last_seg"]
        state["switch_t"][changed] = t
        state["last_seg"][:] = seg
        cur = lstab[np.arange(n), seg]
        # After a switch the set-point keeps showing the old lambda* for `lag` seconds.
        follow = (t - state["switch_t"]) >= lag
        state["shown"] = np.where(follow, cur, state["shown"])
        ref = state["shown"] * (1.0 + state["a"]) + state["b"]
        ref = np.where(random_ref, state["ref"], ref)
        ref = ref + dither_amp * np.sin(2 * np.pi * dither_f * t)
        jit[:] = jit_a * jit + np.sqrt(1.0 - jit_a ** 2) * jit_std * rng.standard_normal(n)
        ref = ref + jit
        ref = np.where(fallback & (t < (cfg.first_estimate_pairs + 1) * cfg.step), cfg.fallback_slip_opt, ref)
        return np.clip(ref, 0.01, 0.6)

    v0 = rng.uniform(*cfg.v0, n)
    if controller == "none":
        base = np.array([steady_peak_torque(rw.curves[0], vehicle) for rw in runways])
        factor = np.where(rng.random(n) < cfg.open_loop_exact_share, 1.0, rng.uniform(*cfg.open_loop_torque, n))
        tb = base * factor
        ref_arg = 0.1  # unused by the open loop
    else:
        tb = 2.0 * steady_peak_torque(get_surface("dry_asphalt"), vehicle)
        ref_arg = slip_ref
    fl = _foreign_loop(rng, cfg, n, controller)
    mirror = est = None
    if policy is not None and controller != "none" and policy_share > 0:
        prng = policy_rng if policy_rng is not None else np.random.default_rng(0)
        on = prng.random(n) < policy_share
        T_alloc = int(math.ceil(cfg.t_max / cfg.step)) + 2
        pv = prng.standard_normal((T_alloc, n))
        pw = prng.standard_normal((T_alloc, n))
        psv = prng.uniform(*cfg.speed_noise_std, n) * (prng.random(n) < cfg.noise_share)
        psw = prng.uniform(*cfg.wheel_speed_noise_std, n) * (prng.random(n) < cfg.noise_share)
        est = BatchEstimator(policy, n, vehicle, cfg.step, default_min_speed=cfg.min_speed, fmu=policy_fmu,
                             fallback=cfg.fallback_slip_opt)
        mirror = ControllerMirror(controller, np.broadcast_to(tb, (n,)), cfg.step)
        pst = {"k": 0, "tw": np.zeros(n), "log": [], "hat_prev": np.full(n, cfg.fallback_slip_opt)}
        synthetic = slip_ref
        observer = fl["observer"]

        def in_loop_ref(t: float, v: np.ndarray, slip: np.ndarray) -> np.ndarray:
            k = pst["k"]
            w = v * (1.0 - slip) / vehicle.radius
            w_meas = _quantised(w + psw * pw[k], fl["quantum"])
            if observer is None:
                hat = est.sample(v + psv * pv[k], w_meas, pst["tw"], v >= 1.0)
            else:   # foreign loop: the estimator gets the torque the actuator applied and the normal force
                hat = est.sample(v + psv * pv[k], w_meas, observer["applied_prev"], v >= 1.0,
                                 normal_force=observer["normal_force"] if fl["load_ratio"] is not None else None)
                # a one-step-late loop sees the estimate of the previous point (Jacobi)
                hat, pst["hat_prev"] = np.where(fl["delay"], pst["hat_prev"], hat), hat
            ref = np.where(on, hat, synthetic(t, v, slip))
            if observer is None:
                pst["tw"] = mirror.torque(ref, slip, v)
                pst["log"].append(pst["tw"])
            pst["k"] = k + 1
            return ref
        ref_arg = in_loop_ref
    out = simulate_batch(friction, controller=controller, brake_request=tb, slip_ref=ref_arg, v0=v0,
                         step=cfg.step, vehicle=vehicle, t_max=cfg.t_max, batch=n, **fl["batch_kw"])
    T = out["v"].shape[0]
    noisy = rng.random(n) < cfg.noise_share
    sv = np.where(noisy, rng.uniform(*cfg.speed_noise_std, n), 0.0)
    sw = np.where(noisy, rng.uniform(*cfg.wheel_speed_noise_std, n), 0.0)
    out["v_meas"] = out["v"] + sv[None, :] * rng.standard_normal((T, n))
    out["omega_meas"] = _quantised(out["omega"] + sw[None, :] * rng.standard_normal((T, n)), fl["quantum"])
    if est is not None:
        # The on-policy runs' measurements are the ones their estimator saw.
        out["v_meas"] = np.where(on, out["v"] + psv * pv[:T], out["v_meas"])
        out["omega_meas"] = np.where(on, _quantised(out["omega"] + psw * pw[:T], fl["quantum"]), out["omega_meas"])
    if est is not None and fl["observer"] is None:
        tw = np.stack(pst["log"])[:T]
        for b in range(n):
            m = int(out["n_rows"][b])
            if not np.allclose(tw[:m, b], out["brake_torque"][:m, b], rtol=1e-9, atol=1e-6):
                raise RuntimeError("the mirrored controller torque differs from the simulator's")
    if est is not None:
        out["on_policy"] = on
    out["segment"] = np.stack(seg_log[:T])
    out["runways"] = runways
    return out


def _foreign_loop(rng: np.random.Generator, cfg: ClosedLoopConfig, n: int, controller: str) -> dict[str, Any]:
    """The per-run foreign-loop conditions of :class:`ClosedLoopConfig` (delay, actuator, load, gains,
    quantisation) as :func:`simulate_batch` keywords; draws nothing when every share is 0 (earlier configs)."""
    off = {"batch_kw": {}, "observer": None, "quantum": None, "delay": np.zeros(n, bool), "load_ratio": None}
    shares = (cfg.delay_share, cfg.actuator_share, cfg.load_share, cfg.gain_share, cfg.quantum_share)
    if not any(shares):
        return off
    delay = rng.random(n) < cfg.delay_share
    tau = np.where(rng.random(n) < cfg.actuator_share, rng.uniform(*cfg.actuator_tau, n), 0.0)
    loaded = rng.random(n) < cfg.load_share
    a = np.where(loaded, rng.uniform(*cfg.load_mean, n), 1.0)
    b = np.where(loaded, rng.uniform(*cfg.load_amplitude, n), 0.0)
    f = rng.uniform(*cfg.load_frequency, n)
    phase = rng.uniform(0.0, 2.0 * math.pi, n)
    quantum = np.where(rng.random(n) < cfg.quantum_share, rng.uniform(*cfg.wheel_speed_quantum, n), 0.0)
    params = None
    if controller != "none" and rng.random() < cfg.gain_share:
        from .reference import controller_defaults

        d = controller_defaults()
        lo, hi = math.log(cfg.gain_scale[0]), math.log(cfg.gain_scale[1])
        k1, k2 = math.exp(rng.uniform(lo, hi)), math.exp(rng.uniform(lo, hi))
        params = ({"kp": d["kp"] * k1, "ki": d["ki"] * k2} if controller == "pi"
                  else {"smc_eps": d["smc_eps"] * k1})

    def load_ratio(t: float) -> np.ndarray:
        return np.clip(a + b * np.cos(2.0 * math.pi * f * t + phase), 0.5, 1.0)

    load = load_ratio if loaded.any() else None
    observer: dict[str, np.ndarray] = {}
    kw = {"torque_delay": delay, "actuator_tau": tau, "load_ratio": load, "observer": observer,
          "controller_params": params}
    return {"batch_kw": kw, "observer": observer, "quantum": quantum if quantum.any() else None, "delay": delay,
            "load_ratio": load}


def _quantised(w: np.ndarray, quantum: np.ndarray | None) -> np.ndarray:
    """A wheel-speed encoder's output: ``w`` rounded to ``quantum`` (per run; 0 = not quantised)."""
    if quantum is None:
        return w
    q = np.where(quantum > 0, quantum, 1.0)
    return np.where(quantum > 0, np.round(w / q) * q, w)


def windows_from_runs(out: dict[str, Any], cfg: ClosedLoopConfig, vehicle: Vehicle, rng: np.random.Generator,
                      curve_offset: int = 0) -> WindowSet:
    """Windows of P consecutive pairs of every run of :func:`simulate_runs`, labelled with lambda* of the
    surface in force at the newest pair: stride 1 over the first ``dense_span`` windows after brake onset and
    after each surface switch, ``stride`` elsewhere (random phase); with ``min_window_pairs`` also the
    partial windows of the first k = min_window_pairs .. P-1 pairs, padded with the oldest pair."""
    P = cfg.window
    inv = invert_batch(out["v_meas"], out["omega_meas"], out["brake_torque"], out["n_rows"], vehicle=vehicle,
                       step=cfg.step, min_speed=cfg.min_speed, normal_force=out.get("normal_force"))
    parts = []
    for b in range(out["v"].shape[1]):
        rows = np.flatnonzero(inv["pair"][:, b])
        if rows.size < P:
            continue
        lam = inv["lam"][rows, b]
        mu = inv["mu"][rows, b]
        label = out["slip_opt_true"][rows, b]
        segs = out["segment"][rows, b]
        ends = np.arange(P - 1, rows.size)        # index of the newest pair of each window
        keep = ((ends - (P - 1)) % cfg.stride) == rng.integers(cfg.stride)
        keep |= ends < P - 1 + cfg.dense_span
        switch = np.flatnonzero(np.diff(segs) != 0) + 1     # pair index of the first pair on a new surface
        for s in switch:
            keep |= (ends >= s) & (ends < s + cfg.dense_span)
        ends = ends[keep]
        if cfg.min_window_pairs:  # partial windows at brake onset, padded with their oldest pair (pair 0)
            ends = np.concatenate([np.arange(cfg.min_window_pairs - 1, P - 1), ends])
        idx = np.maximum(ends[:, None] - (P - 1) + np.arange(P)[None, :], 0)
        x = np.empty((ends.size, 2 * P), dtype=np.float32)
        x[:, 0::2] = lam[idx]
        x[:, 1::2] = mu[idx]
        parts.append(WindowSet(x, label[ends].astype(np.float32), np.full(ends.size, curve_offset + b, np.int64)))
    return WindowSet.concat(parts, 2 * P)


def random_vehicle(rng: np.random.Generator, cfg: ClosedLoopConfig) -> Vehicle:
    """The paper's vehicle (share ``nominal_vehicle_share``) or a random one (log-uniform mass, inertia)."""
    if rng.random() < cfg.nominal_vehicle_share:
        return Vehicle()
    lu = lambda lo_hi: float(math.exp(rng.uniform(math.log(lo_hi[0]), math.log(lo_hi[1]))))  # noqa: E731
    if cfg.aircraft_vehicle_share > 0 and rng.random() < cfg.aircraft_vehicle_share:
        mass, radius = lu(cfg.aircraft_mass), float(rng.uniform(*cfg.aircraft_radius))
        return Vehicle(mass=mass, inertia=lu(cfg.aircraft_inertia_ratio) * radius ** 2 * mass, radius=radius)
    return Vehicle(mass=lu(cfg.mass), inertia=lu(cfg.inertia), radius=float(rng.uniform(*cfg.radius)))


def build_closed_loop_windows(cfg: ClosedLoopConfig = ClosedLoopConfig(), *,
                              log: Callable[[str], None] | None = None, policy: str | Path | None = None,
                              policy_share: float = 0.0, policy_fmu: dict[str, float] | None = None,
                              surfaces: Any = None) -> WindowSet:
    """All windows of ``cfg.runs`` random runs (batches of ``cfg.batch``), deterministic for ``cfg.seed``
    (and the policy model). ``curve`` of each window is its run index. ``policy``/``policy_share``,
    ``surfaces``: see :func:`simulate_runs`."""
    import time

    seqs = np.random.SeedSequence(cfg.seed).spawn(max(1, math.ceil(cfg.runs / cfg.batch)))
    names = ("none", "pi", "smc")
    parts = []
    done = 0
    t0 = time.perf_counter()
    for i, sq in enumerate(seqs):
        rng = np.random.default_rng(sq)
        n = min(cfg.batch, cfg.runs - done)
        if n <= 0:
            break
        controller = names[int(rng.choice(3, p=np.asarray(cfg.controller_shares)))]
        vehicle = random_vehicle(rng, cfg)
        out = simulate_runs(rng, cfg, controller, n, vehicle, policy=policy, policy_share=policy_share,
                            policy_fmu=policy_fmu,
                            policy_rng=np.random.default_rng([cfg.seed, i, 7919]), surfaces=surfaces)
        ws = windows_from_runs(out, cfg, vehicle, rng, curve_offset=done)
        parts.append(ws)
        done += n
        if log is not None:
            log(f"closed-loop batch {i + 1}/{len(seqs)}: {controller}, M = {vehicle.mass:.0f} kg, "
                f"J = {vehicle.inertia:.2f}, r = {vehicle.radius:.2f}: {len(ws)} windows "
                f"({time.perf_counter() - t0:.0f} s)")
    return WindowSet.concat(parts, 2 * cfg.window)
