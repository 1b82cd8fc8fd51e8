"""Foreign-plant bench (issue 14): the estimator FMU inside someone else's aircraft braking simulation.

Written apart from optislip's quarter_car, runway, controller and master: a family of aircraft main-gear
wheel plants (per-wheel loads 2-25 t, r 0.3-0.6 m, J 1-60 kg m2, Magic-Formula tyres with lambda* 0.05-0.35,
normal load varying 0.5-1.0 of static, a brake actuator with a 10-50 ms lag and rate and torque limits,
wheel-speed sensor noise and quantisation, split-mu and 1-4 surface segments), a simple PI slip controller,
and a plain fmpy loop (Gauss-Seidel or Jacobi) or libcosim (the Open Simulation Platform's library, which
steps the FMU itself: its outputs reach the loop one step late) around the estimator FMU, with its
``normal_force`` input connected or not. Each case prints the stopping distance with the estimate against the same loop with the
true lambda* of the surface under the wheel (the oracle), and how often the estimate was valid.

    OPTISLIP_CACHE=... nice -n 10 python benchmarks/foreign_plant.py [--cases N] [--seed S] [--fmu PATH]
        [--no-libcosim] [--held-torque] [--network-only] [--fixed-point] [--realisations R] [--jobs J]
        [--set NAME=VALUE ...]

The FMU is configured as its documentation tells an integrator with such tyres to (docs/contracts.md): the
wheel's mass, inertia and radius, ``brake_torque_continuous`` (the torque given is the actuator's state) and
``peak_tracking`` (Magic-Formula tyres lie outside the network's training family); ``--network-only`` runs it
without peak tracking (the network alone), ``--held-torque`` with the torque as a held one. ``--set NAME=VALUE``
(repeatable) sets any other parameter of the FMU for every run with the estimate, as an integrator may (e.g.
``--set tracking_tau=0.3``, the default before 0.4); names are checked against the FMU's parameters and values
must be finite numbers (or true / false).

``--realisations R`` runs every case (the oracle too) with R draws of the wheel-speed noise, the first the case's
own (:func:`noise_realisation`), and prints each gap as the mean over them with its range: a closed braking loop
is chaotic, so one draw can move a wheel's gap by several tenths of a percent, and only the mean tells a wheel
that loses every time from one that lost on that draw. The target line is judged on the first draw (the bench
as defined) and, with R > 1, on the means as well. ``--jobs J`` runs the wheels' draws in J processes; the
table is the same as with one.

``--fixed-point`` prints instead what the estimate is while the controller holds the slip at f lambda*
(:func:`fixed_point_map`): the map a closed loop iterates.

The FMU is the shipped model's (``cosim.export.ensure_estimator_fmu``) unless ``--fmu`` names another one.
:class:`GearCase`, :func:`random_case` and :func:`run_case` are also used by tests/test_estimator_interface.py.
"""

from __future__ import annotations

import argparse
import math
from ctypes import byref
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

G = 9.81
STEP = 1e-3          # communication step (s) = the estimator's default sample period
SUBSTEPS = 20        # plant integration substeps per communication step (explicit Euler, 50 us)
FREE_ROLL = 0.3      # s of free rolling (touchdown, spin-up done) before the brakes are applied
STOP_SPEED = 3.0     # m/s: end of the braking run (the estimator's min_speed)


# ------------------------------------------------------------------------------------------ the plant


@dataclass(frozen=True)
class Surface:
    """Magic-Formula tyre on one surface: mu(lambda) = D sin(C atan(B lambda - E (B lambda - atan(B lambda))))."""

    B: float
    C: float
    D: float
    E: float

    def mu(self, lam: float) -> float:
        """Friction coefficient at slip ``lam`` (sign follows the slip)."""
        b = self.B * lam
        return self.D * math.sin(self.C * math.atan(b - self.E * (b - math.atan(b))))

    def lambda_star(self) -> float:
        """The slip of peak friction (grid search, 1e-4 resolution; cached)."""
        if self not in _LAMBDA_STAR:
            _LAMBDA_STAR[self] = self._lambda_star()
        return _LAMBDA_STAR[self]

    def _lambda_star(self) -> float:
        grid = np.linspace(1e-4, 1.0, 10000)
        b = self.B * grid
        mu = self.D * np.sin(self.C * np.arctan(b - self.E * (b - np.arctan(b))))
        return float(grid[int(np.argmax(mu))])


_LAMBDA_STAR: dict[Surface, float] = {}


def surface_with_peak(lam_star: float, mu_peak: float, C: float = 1.65, E: float = 0.2) -> Surface:
    """A Magic-Formula surface whose peak lies at ``lam_star`` with friction ``mu_peak``."""
    # the peak of D sin(C atan(x - E (x - atan x))) is at a fixed x* for given C, E: B = x* / lam_star
    x = np.linspace(1e-4, 50.0, 200000)
    f = np.sin(C * np.arctan(x - E * (x - np.arctan(x))))
    return Surface(B=float(x[int(np.argmax(f))]) / lam_star, C=C, D=mu_peak, E=E)


@dataclass(frozen=True)
class GearCase:
    """One aircraft main-gear wheel and its rollout."""

    name: str
    load_t: float                 # static load of this wheel (t); the estimator's mass
    radius: float                 # m
    inertia: float                # kg m2
    segments: tuple[tuple[float, Surface], ...]  # (start distance m, surface) under this wheel
    other_surface: Optional[Surface] = None      # split-mu: the other main gear's surface (None: same)
    load_profile: tuple[float, float, float] = (0.7, 0.2, 0.5)  # N/N0 = a + b cos(2 pi f t), in [0.5, 1]
    actuator_tau: float = 0.03    # s
    torque_rate: float = 4e5      # N m / s
    torque_max_factor: float = 1.6  # torque limit = factor * r * N0 * max peak mu
    omega_noise: float = 0.05     # rad/s (std)
    omega_quantum: float = 0.02   # rad/s (encoder resolution)
    v0: float = 60.0              # m/s at brake application
    seed: int = 0

    @property
    def static_load(self) -> float:
        """N0 = m g (N)."""
        return self.load_t * 1000.0 * G

    def normal_force(self, t: float) -> float:
        """The wheel's load on the ground at time t (N): 0.5-1.0 of static (lift, pitch, weight transfer)."""
        a, b, f = self.load_profile
        return self.static_load * min(1.0, max(0.5, a + b * math.cos(2.0 * math.pi * f * t)))

    def surface_at(self, x: float) -> Surface:
        """The surface under the wheel at distance x (m) from brake application."""
        s = self.segments[0][1]
        for start, surf in self.segments:
            if x >= start:
                s = surf
        return s


def random_case(rng: np.random.Generator, k: int) -> GearCase:
    """A random wheel of the family (loads 2-25 t, r 0.3-0.6 m, J 1-60 kg m2, lambda* 0.05-0.35, ...)."""
    load = float(rng.uniform(2.0, 25.0))
    radius = float(rng.uniform(0.3, 0.6))
    inertia = float(np.clip(1.0 + 59.0 * (load - 2.0) / 23.0 * rng.uniform(0.6, 1.0), 1.0, 60.0))
    n_seg = int(rng.integers(1, 5))
    starts = np.sort(rng.uniform(30.0, 200.0, n_seg - 1))
    surfaces = [surface_with_peak(float(rng.uniform(0.05, 0.35)), float(rng.uniform(0.3, 1.1))) for _ in range(n_seg)]
    segs = tuple(zip([0.0, *starts.tolist()], surfaces))
    other = surface_with_peak(float(rng.uniform(0.05, 0.35)), float(rng.uniform(0.3, 1.1))) if rng.random() < 0.5 else None
    return GearCase(name=f"case{k}", load_t=load, radius=radius, inertia=inertia, segments=segs, other_surface=other,
                    load_profile=(float(rng.uniform(0.6, 0.8)), float(rng.uniform(0.05, 0.2)), float(rng.uniform(0.2, 1.0))),
                    actuator_tau=float(rng.uniform(0.01, 0.05)), torque_rate=float(rng.uniform(1e5, 1e6)) * load / 10.0,
                    omega_noise=float(rng.uniform(0.0, 0.1)), omega_quantum=float(rng.uniform(0.0, 0.05)),
                    v0=float(rng.uniform(40.0, 70.0)), seed=int(rng.integers(0, 2**31 - 1)))


class PISlipController:
    """A plain PI slip controller (someone else's): torque = r N0 (kp e + ki int e), e = ref - lambda_meas,
    clamped to [0, torque_max] with conditional integration (anti-windup)."""

    def __init__(self, scale: float, torque_max: float, kp: float = 3.0, ki: float = 60.0):
        self.scale, self.torque_max, self.kp, self.ki = scale, torque_max, kp, ki
        self.integral = 0.0

    def command(self, ref: float, lam_meas: float, h: float) -> float:
        """The torque command for the next step."""
        e = ref - lam_meas
        u = self.scale * (self.kp * e + self.ki * (self.integral + e * h))
        if 0.0 < u < self.torque_max:
            self.integral += e * h
        return min(max(u, 0.0), self.torque_max)


# ------------------------------------------------------------------------------------------ the estimator


class EstimatorFMU:
    """The estimator FMU through fmpy's FMU2Slave/FMU3Slave, as any importer would drive it."""

    def __init__(self, fmu: Path, params: dict[str, float]):
        from fmpy import extract, read_model_description

        self.md = read_model_description(str(fmu))
        self.version = int(self.md.fmiVersion[0])
        self.dir = extract(str(fmu))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages: list[str] = []
        ident = self.md.coSimulation.modelIdentifier
        if self.version == 2:
            from fmpy.fmi2 import FMU2Slave

            from fmpy.fmi1 import calloc, free
            from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                                   fmi2CallbackLoggerTYPE)
            from fmpy.logging import addLoggerProxy

            self.s = FMU2Slave(guid=self.md.guid, unzipDirectory=self.dir, modelIdentifier=ident, instanceName="est")
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(lambda c, n, st, cat, msg: self.messages.append(msg.decode()))
            cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            addLoggerProxy(byref(cb))
            self._cb = cb  # keep the callbacks alive as long as the instance
            self.s.instantiate(callbacks=cb, loggingOn=True)
            self.s.setupExperiment(startTime=0.0)
            self.s.enterInitializationMode()
            self._set_real, self._get_real, self._get_int = self.s.setReal, self.s.getReal, self.s.getInteger
        else:
            from fmpy.fmi3 import FMU3Slave

            self.s = FMU3Slave(guid=self.md.guid, unzipDirectory=self.dir, modelIdentifier=ident, instanceName="est")
            self.s.instantiate(loggingOn=True, logMessage=lambda env, st, cat, msg: self.messages.append(msg.decode()))
            self.s.enterInitializationMode(startTime=0.0)
            self._set_real, self._get_real, self._get_int = self.s.setFloat64, self.s.getFloat64, self.s.getInt32
        types = {v.name: v.type for v in self.md.modelVariables}
        for name, value in params.items():
            if types[name] == "Boolean":
                self.s.setBoolean([self.vr[name]], [bool(value)])
            else:
                self._set_real([self.vr[name]], [float(value)])
        self.s.exitInitializationMode()

    def set(self, **values: float) -> None:
        """Set real inputs by name."""
        self._set_real([self.vr[n] for n in values], [float(v) for v in values.values()])

    def read(self) -> tuple[float, bool, int]:
        """(slip_opt_hat, valid, status)."""
        hat = self._get_real([self.vr["slip_opt_hat"]])[0]
        valid = bool(self.s.getBoolean([self.vr["valid"]])[0])
        status = int(self._get_int([self.vr["status"]])[0]) if "status" in self.vr else -1
        return hat, valid, status

    def step(self, t: float, h: float) -> None:
        self.s.doStep(t, h)

    def close(self) -> None:
        self.s.terminate()
        self.s.freeInstance()
        import shutil

        shutil.rmtree(self.dir, ignore_errors=True)


class EstimatorLibcosim:
    """The estimator FMU inside a libcosim execution (libcosimpy): libcosim instantiates, initialises and steps
    it; the loop writes its inputs through an override manipulator and reads its outputs from a last-value
    observer after each step (so the estimate of the sample at t is available from t + h on)."""

    def __init__(self, fmu: Path, params: dict[str, float]):
        from fmpy import read_model_description
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimManipulator import CosimManipulator
        from libcosimpy.CosimObserver import CosimObserver
        from libcosimpy.CosimSlave import CosimLocalSlave

        log_output_level(CosimLogLevel.ERROR)
        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.messages: list[str] = []
        self.ex = CosimExecution.from_step_size(step_size=int(round(STEP * 1e9)))
        self.idx = self.ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu), instance_name="est"))
        types = {v.name: v.type for v in md.modelVariables}
        for name, value in params.items():
            if types[name] == "Boolean":
                self.ex.boolean_initial_value(self.idx, self.vr[name], bool(value))
            else:
                self.ex.real_initial_value(self.idx, self.vr[name], float(value))
        self.manip = CosimManipulator.create_override()
        self.ex.add_manipulator(self.manip)
        self.obs = CosimObserver.create_last_value()
        self.ex.add_observer(self.obs)
        self._pending: dict[str, float] = {}

    def set(self, **values: float) -> None:
        """Inputs for the next step (written when it starts)."""
        self._pending.update(values)

    def read(self) -> tuple[float, bool, int]:
        """(slip_opt_hat, valid, status) after the last step."""
        hat = self.obs.last_real_values(self.idx, [self.vr["slip_opt_hat"]])[0]
        valid = bool(self.obs.last_boolean_values(self.idx, [self.vr["valid"]])[0])
        status = int(self.obs.last_integer_values(self.idx, [self.vr["status"]])[0])
        return hat, valid, status

    def step(self, t: float, h: float) -> None:
        names = list(self._pending)
        self.manip.slave_real_values(self.idx, [self.vr[n] for n in names], [self._pending[n] for n in names])
        self.ex.step(1)

    def close(self) -> None:
        self.ex.stop()


# ------------------------------------------------------------------------------------------ the loop


@dataclass
class RunOutcome:
    """One braking run."""

    distance: float                 # m from brake application to STOP_SPEED
    stopped: bool
    valid_fraction: float           # while braking
    status_counts: dict[int, int] = field(default_factory=dict)
    first_fault_after_braking: Optional[float] = None  # s after brake application of the first status 4/5
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    slip_opt_hat: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    messages: list[str] = field(default_factory=list)   # the estimator FMU's log messages


def run_case(case: GearCase, fmu: Optional[Path], *, coupling: str = "gauss-seidel", connect_normal_force: bool = True,
             estimator_params: Optional[dict[str, float]] = None, t_max: float = 40.0,
             torque_continuous: bool = True, held_ref: Optional[float] = None,
             peak_tracking: bool = False) -> RunOutcome:
    """One rollout: free rolling for FREE_ROLL s, then PI slip control at the estimate (``fmu``) or at the
    true lambda* (``fmu`` None). ``coupling``: ``gauss-seidel`` (the controller sees the estimate of this
    point), ``jacobi`` (of the previous point) or ``libcosim`` (the FMU stepped by libcosim; its estimate of
    a point is read after the step, so the controller sees the previous point's, as with ``jacobi``).
    ``estimator_params`` override the wheel's true mass, inertia and radius given to the FMU (to test wrong
    parameters). ``torque_continuous``: tell the FMU that ``brake_torque`` is a sampled continuous signal (the
    actuator's state), as its documentation says to; False feeds it as a held torque. ``held_ref``: the controller
    tracks this fixed set-point instead (the estimate is still computed and recorded: :func:`fixed_point_map`).
    ``peak_tracking``: switch on the FMU's peak tracker (documented for tyres outside the training family)."""
    if coupling not in ("gauss-seidel", "jacobi", "libcosim"):
        raise ValueError(f"coupling = {coupling!r}: expected 'gauss-seidel', 'jacobi' or 'libcosim'")
    rng = np.random.default_rng(case.seed)
    r, J, N0 = case.radius, case.inertia, case.static_load
    m = case.load_t * 1000.0           # the mass this wheel decelerates (per-wheel share)
    peak = max(s.D for _, s in case.segments)
    torque_max = case.torque_max_factor * r * N0 * peak
    ctrl = PISlipController(scale=r * N0, torque_max=torque_max)
    est = None
    if fmu is not None:
        params = {"mass": m, "inertia": J, "radius": r}
        if torque_continuous:  # the torque given is the actuator's state, sampled (docs/contracts.md)
            params["brake_torque_continuous"] = True
        if peak_tracking:
            params["peak_tracking"] = True
        params.update(estimator_params or {})
        est = EstimatorLibcosim(fmu, params) if coupling == "libcosim" else EstimatorFMU(fmu, params)
    v, w, x_brake, t = case.v0, case.v0 / r, 0.0, 0.0
    tb_applied = 0.0
    hat_prev, hat = 0.1, 0.1
    n = int(round(t_max / STEP))
    ts, hats, sts, valids = [], [], [], []
    dt = STEP / SUBSTEPS
    stopped = False
    for k in range(n):
        t = k * STEP
        braking = t >= FREE_ROLL
        fn = case.normal_force(t)
        w_meas = w + rng.normal(0.0, case.omega_noise) if case.omega_noise > 0 else w
        if case.omega_quantum > 0:
            w_meas = round(w_meas / case.omega_quantum) * case.omega_quantum
        w_meas = max(w_meas, 0.0)
        v_meas = v
        lam_meas = (v_meas - r * w_meas) / v_meas if v_meas > 0 else 0.0
        surf = case.surface_at(x_brake)
        if est is not None:
            inputs = {"v_meas": v_meas, "omega_meas": w_meas}
            if connect_normal_force:
                inputs["normal_force"] = fn
            est.set(**inputs)
            if coupling == "libcosim":   # the output of the last step: the estimate of the previous point
                hat, valid, status = est.read() if k > 0 else (0.1, False, 1)
                ref = hat
            else:
                hat, valid, status = est.read()
                ref = hat if coupling == "gauss-seidel" else hat_prev
                hat_prev = hat
            ts.append(t), hats.append(hat), sts.append(status), valids.append(valid)
        else:
            ref = surf.lambda_star()
        if held_ref is not None:
            ref = held_ref
        cmd = ctrl.command(ref, lam_meas, STEP) if braking else 0.0
        if est is not None:
            est.set(brake_torque=tb_applied)   # the torque applied over this step (the actuator's state now)
            est.step(t, STEP)
        # plant and actuator over [t, t + STEP]
        other = case.other_surface
        for _ in range(SUBSTEPS):
            lam = (v - r * w) / v
            fx = fn * surf.mu(lam)
            # split-mu: the other main gear brakes at its own peak on its own surface
            fx_other = fn * (other.D if other is not None else surf.mu(lam)) if braking else 0.0
            dw = (r * fx - tb_applied) / J
            w = max(w + dt * dw, 0.0)
            v = v - dt * (fx + fx_other) / (2.0 * m)
            if braking:
                x_brake += dt * v
            # actuator: first-order lag, rate limit, saturation
            rate = (cmd - tb_applied) / case.actuator_tau
            rate = min(max(rate, -case.torque_rate), case.torque_rate)
            tb_applied = min(max(tb_applied + dt * rate, 0.0), torque_max)
            if v <= STOP_SPEED:
                break
        if v <= STOP_SPEED:
            stopped = True
            break
    messages: list[str] = []
    if est is not None:
        messages = list(est.messages)
        est.close()
    sts_a = np.array(sts, dtype=int)
    ts_a = np.array(ts)
    mask = ts_a >= FREE_ROLL
    counts = {int(s): int(c) for s, c in zip(*np.unique(sts_a[mask], return_counts=True))} if sts else {}
    fault = np.nonzero(np.isin(sts_a, (4, 5)) & mask)[0] if sts else np.zeros(0, int)
    first_fault = float(ts_a[fault[0]] - FREE_ROLL) if fault.size else None
    fault_any = np.nonzero(np.isin(sts_a, (4, 5)))[0] if sts else np.zeros(0, int)
    if first_fault is None and fault_any.size:
        first_fault = float(ts_a[fault_any[0]] - FREE_ROLL)  # already during free rolling (negative)
    vf = float(np.mean(np.array(valids)[mask])) if sts and mask.any() else float("nan")
    return RunOutcome(distance=x_brake, stopped=stopped, valid_fraction=vf, status_counts=counts,
                      first_fault_after_braking=first_fault, t=ts_a, slip_opt_hat=np.array(hats), status=sts_a,
                      messages=messages)


def noise_realisation(case: GearCase, r: int) -> GearCase:
    """The case with its ``r``-th draw of wheel-speed noise (r = 0: the case itself); all else unchanged."""
    if r < 0:
        raise ValueError(f"r = {r}: expected a realisation index >= 0")
    if r == 0:
        return case
    return replace(case, seed=int(np.random.SeedSequence([case.seed, r]).generate_state(1)[0] & 0x7FFFFFFF))


def _bench_draw(job: tuple) -> tuple[float, list[float], float, dict[int, int]]:
    """One draw of one wheel for :func:`main`: the oracle's distance, each variant's gap (%), and the first
    variant's valid fraction and status counts. A module-level function, so that worker processes can run it."""
    case, r, fmu, variants, held_torque, network_only, settings = job
    drawn = noise_realisation(case, r)
    ref = run_case(drawn, None)
    runs = [run_case(drawn, fmu, coupling=c, connect_normal_force=fn, torque_continuous=not held_torque,
                     peak_tracking=not network_only, estimator_params=settings or None) for _, c, fn in variants]
    return (ref.distance, [100 * (o.distance / ref.distance - 1) for o in runs], runs[0].valid_fraction,
            runs[0].status_counts)


def fixed_point_map(case: GearCase, fmu: Path, factors: Sequence[float] = (0.6, 0.8, 0.9, 1.0, 1.1, 1.25), *,
                    t_max: float = 1.8, estimator_params: Optional[dict[str, float]] = None
                    ) -> list[tuple[float, float, float]]:
    """The estimator's answer while the controller holds the slip at ``f`` lambda* of the first surface, for each
    ``f``: (f, mean estimate / lambda*, its standard deviation / lambda*) over the last second. A loop that feeds
    the estimate back settles where the estimate equals the set-point; an estimator that knows lambda* gives 1
    for every f, one that says "the peak is where the slip is" gives f."""
    lam_star = case.segments[0][1].lambda_star()
    out = []
    for f in factors:
        o = run_case(case, fmu, held_ref=f * lam_star, t_max=t_max, estimator_params=estimator_params)
        m = (o.t > t_max - 1.0) & (o.t < t_max)
        out.append((f, float(np.mean(o.slip_opt_hat[m])) / lam_star, float(np.std(o.slip_opt_hat[m])) / lam_star))
    return out


# ------------------------------------------------------------------------------------------ main


def _print_rows(cases: Sequence[GearCase], results, variants: list, realisations: int,
                gaps: dict[str, list[float]], mean_gaps: dict[str, list[float]]) -> None:
    """Print one row per case from ``results`` (the :func:`_bench_draw` outcomes, in order), filling ``gaps``
    (the first draw) and ``mean_gaps`` (the mean over the draws)."""
    for case in cases:
        draws: dict[str, list[float]] = {n: [] for n, _, _ in variants}
        for r in range(realisations):
            d_ref, draw_gaps, valid_fraction, status_counts = next(results)
            if r == 0:
                d_true, first_valid, first_status = d_ref, valid_fraction, status_counts
            for (name, _, _), gap in zip(variants, draw_gaps):
                draws[name].append(gap)
        for name, _, _ in variants:
            gaps[name].append(draws[name][0])
            mean_gaps[name].append(float(np.mean(draws[name])))
        lams = ",".join(f"{s.lambda_star():.2f}" for _, s in case.segments)
        if realisations == 1:
            cells = " ".join(f"{draws[n][0]:+10.2f}%" for n, _, _ in variants)
        else:
            cells = " ".join(f"{np.mean(draws[n]):+.2f}%({min(draws[n]):+.2f}..{max(draws[n]):+.2f})"
                             for n, _, _ in variants)
        print(f"{case.name:6s} {case.load_t:6.1f} {case.radius:5.2f} {case.inertia:5.1f} {lams:21s} "
              f"{'yes' if case.other_surface else 'no ':5s} | {d_true:8.1f} | {cells} | "
              f"{100 * first_valid:5.1f}  status {first_status}", flush=True)


#: The estimator parameters this bench sets from the wheel: ``--set`` may not override them.
WHEEL_PARAMETERS = ("mass", "inertia", "radius")


def parse_settings(texts: Sequence[str], fmu: Path) -> tuple[dict[str, float], list[str]]:
    """``NAME=VALUE`` texts as estimator parameters: (the settings, the problems). NAME must be a parameter of
    ``fmu`` other than :data:`WHEEL_PARAMETERS`; VALUE a finite number, or true / false for a Boolean one."""
    from fmpy import read_model_description

    from optislip.common.start_values import parse_start_values

    params = {v.name: v.type for v in read_model_description(str(fmu)).modelVariables if v.causality == "parameter"}
    return parse_start_values(texts, params, option="--set", reserved=WHEEL_PARAMETERS)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the bench and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=3, help="number of random wheels (default 3)")
    ap.add_argument("--seed", type=int, default=14, help="random seed of the wheel family (default 14)")
    ap.add_argument("--fmu", type=Path, default=None, help="estimator FMU (default: the shipped model's)")
    ap.add_argument("--no-libcosim", action="store_true", help="skip the libcosim column (needs libcosimpy)")
    ap.add_argument("--fixed-point", action="store_true",
                    help="print each case's fixed-point map instead (the estimate with the slip held at f lambda*)")
    ap.add_argument("--held-torque", action="store_true",
                    help="give the FMU the actuator's torque as a held torque (brake_torque_continuous false)")
    ap.add_argument("--network-only", action="store_true",
                    help="run the FMU without peak tracking (peak_tracking false: the network's estimate alone)")
    ap.add_argument("--realisations", type=int, default=1,
                    help="draws of the wheel-speed noise per case; gaps print as mean (min..max) (default 1)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes for the runs (default 1)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="an estimator FMU parameter for every run with the estimate (repeatable), e.g. "
                         "tracking_tau=0.3; the oracle's runs do not use the FMU")
    args = ap.parse_args(argv)
    if args.cases < 1 or args.cases > 1000:
        ap.error(f"--cases {args.cases}: expected 1 .. 1000")
    if args.realisations < 1 or args.realisations > 100:
        ap.error(f"--realisations {args.realisations}: expected 1 .. 100")
    if args.jobs < 1 or args.jobs > 64:
        ap.error(f"--jobs {args.jobs}: expected 1 .. 64")
    fmu = args.fmu
    if fmu is not None and not fmu.is_file():
        ap.error(f"--fmu {fmu}: no such file (expected an estimator FMU)")
    if fmu is None:
        from optislip.cosim.export import ensure_estimator_fmu

        fmu = ensure_estimator_fmu()
    settings, problems = parse_settings(args.set, fmu)
    if problems:
        ap.error("; ".join(problems))
    rng = np.random.default_rng(args.seed)
    variants = [("GS+Fn", "gauss-seidel", True), ("GS-noFn", "gauss-seidel", False), ("Jac+Fn", "jacobi", True),
                ("Jac-noFn", "jacobi", False)]
    if not args.no_libcosim:
        variants.append(("libcosim+Fn", "libcosim", True))
    print(f"estimator FMU: {fmu}; peak_tracking {'off' if args.network_only else 'on'}, "
          f"brake_torque_continuous {'off' if args.held_torque else 'on'}"
          + "".join(f", {n} {v}" for n, v in settings.items()))
    if args.fixed_point:
        print("case   lam*   estimate / lam* (std) with the slip held at f lam*, f = 0.6 0.8 0.9 1.0 1.1 1.25")
        for k in range(args.cases):
            case = random_case(rng, k)
            cells = " ".join(f"{f:.2f}->{m:.2f}({sd:.2f})"
                             for f, m, sd in fixed_point_map(case, fmu, estimator_params=settings or None))
            print(f"{case.name:6s} {case.segments[0][1].lambda_star():.3f}  {cells}", flush=True)
        return 0
    print("case   load_t  r_m   J     lam*(segments)        split  | d_true_m | "
          + " ".join(f"{n:>11s}" for n, _, _ in variants) + " | valid% (GS+Fn)")
    gaps: dict[str, list[float]] = {n: [] for n, _, _ in variants}        # the first draw: the bench as defined
    mean_gaps: dict[str, list[float]] = {n: [] for n, _, _ in variants}   # the mean over the draws
    cases = [random_case(rng, k) for k in range(args.cases)]
    jobs = [(case, r, fmu, variants, args.held_torque, args.network_only, settings)
            for case in cases for r in range(args.realisations)]
    pool = None
    if args.jobs > 1:
        import multiprocessing

        pool = multiprocessing.Pool(args.jobs)
    try:
        results = pool.imap(_bench_draw, jobs) if pool is not None else map(_bench_draw, jobs)  # in order
        _print_rows(cases, results, variants, args.realisations, gaps, mean_gaps)
    finally:  # a run that raised must not leave the other workers running
        if pool is not None:
            pool.terminate()
            pool.join()
    connected = [n for n, _, fn in variants if fn]
    tables = [("", gaps)] if args.realisations == 1 else [("first draw ", gaps),
                                                          (f"mean of {args.realisations} draws ", mean_gaps)]
    for label, table in tables:
        print((label + "max").ljust(61) + "| " + " ".join(f"{max(g):+10.2f}%" for g in table.values()))
        print((label + "mean").ljust(61) + "| " + " ".join(f"{np.mean(g):+10.2f}%" for g in table.values()))
    for label, table in tables:
        ok = all(max(table[n]) <= 0.5 and np.mean(table[n]) <= 0.2 for n in connected)
        beyond = {n: sum(g > 0.5 for g in table[n]) for n in connected}
        print(f"target ({label or ''}normal force connected, every coupling): every case <= +0.5 %, mean <= +0.2 %: "
              f"{'met' if ok else 'NOT met'}; cases beyond +0.5 %: "
              + ", ".join(f"{n} {c}" for n, c in beyond.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
