"""NumPy reference of the closed loop: quarter-car plant + slip controller, independent of the FMUs.

The plant uses exactly the integration scheme of docs/contracts.md ("The plant integration scheme") and the
controller exactly its "Slip controller equations", with the Gauss-Seidel order of the master
(friction at t_k from x(t_k) -> set-point -> controller output from the inputs at t_k -> plant step).

* :func:`simulate_reference` runs one vehicle in plain Python floats (fast for one run: no array overhead);
* :func:`simulate_batch` runs B independent vehicles as NumPy arrays (for data generation);
* the physics limit (braking at mu* of the surface in force) is ``optislip.common.physics_limit``.

The two simulators are separate implementations of the same equations; tests compare them.

Default controller gains are the start values of ``fmu_sources/slip_controller/model.toml`` (read through
``fmu_sources.start_values`` when that exists, else with tomllib); they are never repeated here.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Callable, Sequence, Union

import numpy as np

from optislip.common.components import CONTROLLERS as CONTROLLER_SPECS
from optislip.common.components import controller as controller_spec
from optislip.common.friction import Burckhardt, FrictionLike, MagicFormula, Tabulated, check_friction
from optislip.common.vehicle import Vehicle

SUBSTEP_MAX = 1e-4          # contract: n = ceil(h / 1e-4), or the nearest integer within 1e-6 relative, >= 1
SUBSTEP_REL_TOL = 1e-6      # h = 1e-3 + 2e-10 (a time built by repeated addition) still takes 10 substeps
NEWTON_MAX_ITER = 50
NEWTON_RTOL = 1e-10
#: Controller name -> the slip_controller FMU mode its law is (the registry, common/components.py).
CONTROLLERS = {name: spec.mode for name, spec in CONTROLLER_SPECS.items()}
CONTROLLER_KEYS = ("kp", "ki", "smc_beta", "smc_eps", "smc_k0", "gain_scheduling", "schedule_speed",
                   "schedule_min_ratio")
_CONTROLLER_TOML = Path(__file__).resolve().parents[1] / "fmu_sources" / "slip_controller" / "model.toml"


def substeps(step: float) -> int:
    """Number of plant substeps per communication step (contract; the quarter_car FMU uses the same rule)."""
    ratio = step / SUBSTEP_MAX
    nearest = math.floor(ratio + 0.5)
    return max(1, int(nearest if abs(ratio - nearest) <= SUBSTEP_REL_TOL * ratio else math.ceil(ratio)))


def controller_defaults() -> dict[str, Any]:
    """Start values of the slip_controller parameters (``fmu_sources/slip_controller/model.toml``)."""
    if not _CONTROLLER_TOML.is_file():
        raise FileNotFoundError(
            f"the slip controller's default gains come from {_CONTROLLER_TOML}, which does not exist; "
            f"pass controller_params with all of {', '.join(CONTROLLER_KEYS)}"
        )
    try:
        from optislip.fmu_sources import start_values  # type: ignore

        values = dict(start_values("slip_controller"))
    except ImportError:
        with open(_CONTROLLER_TOML, "rb") as fh:
            table = tomllib.load(fh)
        values = {v["name"]: v["start"] for v in table.get("variables", []) if "start" in v}
    missing = [k for k in CONTROLLER_KEYS if k not in values]
    if missing:
        raise KeyError(f"slip_controller start values lack {missing}; found {sorted(values)}")
    return {k: values[k] for k in CONTROLLER_KEYS}


def _controller_params(overrides: dict[str, Any] | None) -> dict[str, float]:
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(CONTROLLER_KEYS))
    if unknown:
        raise ValueError(f"unknown controller_params {unknown}; expected keys among {', '.join(CONTROLLER_KEYS)}")
    params = overrides if all(k in overrides for k in CONTROLLER_KEYS) else {**controller_defaults(), **overrides}
    for k in CONTROLLER_KEYS:
        if k == "gain_scheduling":
            continue
        v = params[k]
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"controller_params[{k!r}] must be a finite number, got {v!r}")
    if params["schedule_speed"] <= 0 or params["smc_eps"] <= 0:
        raise ValueError(f"schedule_speed and smc_eps must be > 0, got {params['schedule_speed']!r}, "
                         f"{params['smc_eps']!r}")
    return params


# ----------------------------------------------------------------------------------------------------------
# One vehicle, plain floats
# ----------------------------------------------------------------------------------------------------------

def _mu_dmu_fn(surface: Union[Burckhardt, MagicFormula, Tabulated]) -> Callable[[float], tuple[float, float]]:
    """A scalar (mu, dmu/dlam) function of slip for a curve (math module: ~10x faster than NumPy scalars)."""
    if isinstance(surface, Tabulated):
        return surface.mu_dmu  # the C's operations in the C's order
    if isinstance(surface, Burckhardt):
        c1, c2, c3 = float(surface.c1), float(surface.c2), float(surface.c3)

        def f(lam: float) -> tuple[float, float]:
            e = math.exp(-c2 * lam)
            return c1 * (1.0 - e) - c3 * lam, c1 * c2 * e - c3
        return f
    B, C, D, E = (float(p) for p in surface.params)

    def g(lam: float) -> tuple[float, float]:
        bl = B * lam
        atb = math.atan(bl)
        phi = bl - E * (bl - atb)
        aphi = math.atan(phi)
        dphi = B - E * (B - B / (1.0 + bl * bl))
        return D * math.sin(C * aphi), D * math.cos(C * aphi) * C / (1.0 + phi * phi) * dphi
    return g


def _solve_omega(v: float, w: float, Tw: float, dt: float, veh: Vehicle,
                 mu_dmu: Callable[[float], tuple[float, float]]) -> float:
    """Implicit-Euler wheel speed: the root of R(w+) = J (w+ - w)/dt - r mu(lam(w+)) M g + Tw on [0, v/r].

    Safeguarded Newton from w (clipped to the bracket); bisection when a step leaves the bracket;
    |R| <= 1e-10 (J/dt) max(1, w); at most 50 iterations. R is increasing wherever the Newton slope is
    positive; if R >= 0 at w+ = 0 the wheel is locked (0), if R <= 0 at v/r it rolls freely (v/r).
    """
    J, r, M, g = veh.inertia, veh.radius, veh.mass, veh.g
    a = J / dt
    rMg = r * M * g
    top = v / r
    tol = NEWTON_RTOL * a * max(1.0, w)

    def res(wp: float) -> tuple[float, float]:
        lam = (v - r * wp) / v
        mu, dmu = mu_dmu(lam)
        return a * (wp - w) - rMg * mu + Tw, a + rMg * dmu * r / v

    f_lo, _ = res(0.0)
    if f_lo >= 0.0:
        return 0.0
    f_hi, _ = res(top)
    if f_hi <= 0.0:
        return top
    lo, hi = 0.0, top
    wp = min(max(w, 0.0), top)
    for _ in range(NEWTON_MAX_ITER):
        f, df = res(wp)
        if abs(f) <= tol:
            break
        if f < 0.0:
            lo = wp
        else:
            hi = wp
        nxt = wp - f / df if df > 0.0 else -1.0
        if not (lo < nxt < hi):
            nxt = 0.5 * (lo + hi)
        wp = nxt
    return wp


def _oracle_cache() -> Callable[[Union[Burckhardt, MagicFormula]], float]:
    cache: dict[tuple, float] = {}

    def peak(surface: Union[Burckhardt, MagicFormula]) -> float:
        key = (surface.model, surface.params)
        if key not in cache:
            cache[key] = float(surface.peak()[0])
        return cache[key]
    return peak


def simulate_reference(friction: FrictionLike, *, controller: str = "smc", brake_request: float = 11000.0,
                       slip_ref: Union[None, float, Callable[[float, float, float], float]] = None,
                       v0: float = 80.0, slip0: float = 0.0, step: float = 1e-3, stop_speed: float = 1.0,
                       vehicle: Vehicle = Vehicle(), t_max: float = 200.0,
                       controller_params: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """One closed-loop (or open-loop) braking run; returns arrays sampled at the communication points.

    Row k holds, at ``t = k * step``: the plant state (``v``, ``omega``, ``x``) and outputs (``slip``,
    ``mu`` = mu(slip), ``slip_opt_true`` = lambda* of the surface in force), the set-point ``slip_ref`` and the
    controller output (``u``, ``brake_torque`` = Tb u) computed from them and applied over [t_k, t_k + step].
    The last row is the first communication point at which the plant has ``stopped`` (v < stop_speed; the
    state is frozen there) or ``t >= t_max``.

    ``friction``: a curve, or a callable ``(t, x) -> curve`` evaluated at each communication point.
    ``slip_ref``: None = the oracle (true lambda* of the surface in force), a constant, or a callable
    ``(t, v, slip) -> float``. ``controller``: "none" (u = 1), "pi" or "smc".
    """
    for name, value, ok in (("step", step, step > 0), ("v0", v0, v0 > 0), ("stop_speed", stop_speed, stop_speed >= 0),
                            ("slip0", slip0, 0 <= slip0 <= 1), ("brake_request", brake_request, brake_request >= 0),
                            ("t_max", t_max, t_max > 0)):
        if not isinstance(value, (int, float)) or not math.isfinite(value) or not ok:
            raise ValueError(f"{name} = {value!r} is out of range")
    mode = controller_spec(controller).mode  # ValueError naming an unknown controller
    cp = _controller_params(controller_params) if mode else None
    veh = vehicle
    r = veh.radius
    n_sub = substeps(step)
    dt = step / n_sub
    peak = _oracle_cache()
    schedule = callable(friction) and not isinstance(friction, (Burckhardt, MagicFormula, Tabulated))
    fixed = None if schedule else check_friction(friction, "friction")
    fixed_fn = None if fixed is None else _mu_dmu_fn(fixed)
    fn_cache: dict[tuple, Callable] = {}

    v, w, x = float(v0), float(v0) * (1.0 - float(slip0)) / r, 0.0
    stopped = False
    integ = 0.0   # PI integrator state I
    sigma = 0.0   # SMC conditional-integrator state
    Tb = float(brake_request)
    rows: list[tuple] = []
    k = 0
    while True:
        t = k * step
        if schedule:
            surf = check_friction(friction(t, x), f"friction({t}, {x})")
            key = (surf.model, surf.params)
            mu_dmu = fn_cache.get(key)
            if mu_dmu is None:
                mu_dmu = fn_cache.setdefault(key, _mu_dmu_fn(surf))
        else:
            surf, mu_dmu = fixed, fixed_fn
        lam = (v - r * w) / v if v > 0 else 0.0
        mu_now = mu_dmu(lam)[0]
        lam_star = peak(surf)
        if slip_ref is None:
            ref = lam_star
        elif callable(slip_ref):
            ref = float(slip_ref(t, v, lam))
        else:
            ref = float(slip_ref)
        # Controller output from the inputs at t (direct feedthrough).
        e = ref - lam
        if mode == 0:
            u = u_raw = 1.0
        else:
            rho = min(max(v / cp["schedule_speed"], cp["schedule_min_ratio"]), 1.0) if cp["gain_scheduling"] else 1.0
            if mode == 1:
                u_raw = cp["kp"] * rho * e + cp["ki"] * rho * integ
            else:
                eps_s = cp["smc_eps"] / rho
                sat = min(max((e + cp["smc_k0"] * sigma) / eps_s, -1.0), 1.0)
                u_raw = 0.5 + cp["smc_beta"] * sat
            u = min(max(u_raw, 0.0), 1.0)
        Tw = Tb * u
        rows.append((t, v, w, x, lam, mu_now, Tw, u, lam_star, ref))
        if stopped or t >= t_max:
            break
        # Controller doStep: explicit Euler with the inputs at t.
        if mode == 1:
            if (0.0 < u_raw < 1.0) or (u_raw >= 1.0 and e < 0.0) or (u_raw <= 0.0 and e > 0.0):
                integ += e * step
        elif mode == 2:
            sigma += step * (-cp["smc_k0"] * sigma + eps_s * sat)
        # Plant doStep: n substeps, inputs held.
        for _ in range(n_sub):
            w = _solve_omega(v, w, Tw, dt, veh, mu_dmu)
            lam_p = (v - r * w) / v
            v_new = v - dt * mu_dmu(lam_p)[0] * veh.g
            x += dt * (v + v_new) / 2.0
            v = v_new
            if v < stop_speed:
                stopped = True
                break
        k += 1
    arr = np.array(rows, dtype=float)
    names = ("t", "v", "omega", "x", "slip", "mu", "brake_torque", "u", "slip_opt_true", "slip_ref")
    out = {n: arr[:, i].copy() for i, n in enumerate(names)}
    out["stopped"] = np.zeros(len(rows), dtype=bool)
    if stopped:
        out["stopped"][-1] = True
    return out


# ----------------------------------------------------------------------------------------------------------
# B vehicles at once, NumPy arrays
# ----------------------------------------------------------------------------------------------------------

def _as_batch(curves: Sequence[Union[Burckhardt, MagicFormula]]) -> tuple[np.ndarray, np.ndarray]:
    model = np.array([check_friction(c, f"friction[{i}]").model for i, c in enumerate(curves)], dtype=np.int64)
    if np.any(model == 2):
        raise ValueError(f"friction[{int(np.argmax(model == 2))}]: simulate_batch takes Burckhardt and Magic Formula "
                         "curves; run a tabulated curve with simulate_reference")
    params = np.array([c.params for c in curves], dtype=float).reshape(-1, 4)
    return model, params


def _mu_dmu_vec(lam: np.ndarray, model: np.ndarray, p: np.ndarray, any_mf: bool) -> tuple[np.ndarray, np.ndarray]:
    c1, c2, c3 = p[:, 0], p[:, 1], p[:, 2]
    e = np.exp(-c2 * lam)
    mu = c1 * (1.0 - e) - c3 * lam
    dmu = c1 * c2 * e - c3
    if any_mf:
        B, C, D, E = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
        bl = B * lam
        phi = bl - E * (bl - np.arctan(bl))
        aphi = np.arctan(phi)
        mf = model == 1
        mu = np.where(mf, D * np.sin(C * aphi), mu)
        dmu = np.where(mf, D * np.cos(C * aphi) * C / (1.0 + phi * phi) * (B - E * (B - B / (1.0 + bl * bl))), dmu)
    return mu, dmu


def _peaks(model: np.ndarray, params: np.ndarray, cache: dict) -> np.ndarray:
    out = np.empty(model.shape[0])
    for i in range(model.shape[0]):
        key = (int(model[i]), tuple(params[i]))
        if key not in cache:
            curve = Burckhardt(*key[1][:3]) if key[0] == 0 else MagicFormula(*key[1])
            cache[key] = float(curve.peak()[0])
        out[i] = cache[key]
    return out


def simulate_batch(friction: Union[Sequence[Union[Burckhardt, MagicFormula]],
                                   Callable[[float, np.ndarray], tuple[np.ndarray, np.ndarray]]],
                   *, controller: str = "smc", brake_request: Union[float, np.ndarray] = 11000.0,
                   slip_ref: Union[None, float, np.ndarray, Callable[[float, np.ndarray, np.ndarray], np.ndarray]] = None,
                   v0: Union[float, np.ndarray] = 80.0, slip0: Union[float, np.ndarray] = 0.0, step: float = 1e-3,
                   stop_speed: float = 1.0, vehicle: Vehicle = Vehicle(), t_max: float = 200.0,
                   controller_params: dict[str, Any] | None = None, batch: int | None = None,
                   torque_delay: Union[bool, np.ndarray] = False, actuator_tau: Union[float, np.ndarray] = 0.0,
                   load_ratio: Callable[[float], np.ndarray] | None = None,
                   observer: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """B independent braking runs at once (same equations and order as :func:`simulate_reference`).

    ``friction``: a sequence of B curves (families may be mixed), or a callable ``(t, x) -> (model, params)``
    with ``x`` shape (B,), ``model`` (B,) int (0 Burckhardt, 1 Magic Formula) and ``params`` (B, 4) (the
    runway's p1..p4 slots), evaluated at each communication point (then pass ``batch=B``).
    ``brake_request``, ``v0``, ``slip0`` and a constant ``slip_ref`` may be scalars or (B,) arrays;
    a callable ``slip_ref(t, v, slip)`` takes and returns (B,) arrays.

    Foreign-loop conditions (per run; all off by default, and then nothing changes):
    ``torque_delay`` (B,) bool: the torque computed at t_k is applied one step later (a Jacobi master: the
    controller's output reaches the plant one communication step late); ``actuator_tau`` (B,) s > 0: a
    first-order brake actuator between the commanded and the applied torque (exact exponential per substep);
    ``load_ratio(t) -> (B,)``: the wheel's normal force as a fraction of M g over [t, t + step] (lift, load
    transfer), in the tyre force of both equations. ``brake_torque`` is then the applied torque at t_k (the
    value an importer hands the estimator for [t_k, t_k+1]) and ``normal_force`` (T, B) is recorded.
    ``observer``: a dict that gets ``applied_prev`` (the torque held over the previous step) and
    ``normal_force`` (at t_k) before ``slip_ref`` is called at t_k (an estimator in the loop needs them).

    Returns (T, B) arrays for t (T,), v, omega, x, slip, mu, brake_torque, u, slip_opt_true, slip_ref, stopped;
    after a run stops its rows repeat the frozen state, and ``n_rows`` (B,) gives each run's row count (the
    row count :func:`simulate_reference` would return for it). The loop ends when every run has stopped or
    t >= t_max.
    """
    if not (step > 0 and math.isfinite(step)):
        raise ValueError(f"step = {step!r} is out of range (expected > 0)")
    mode = controller_spec(controller).mode  # ValueError naming an unknown controller
    cp = _controller_params(controller_params) if mode else None
    schedule = callable(friction)
    if schedule:
        if batch is None:
            raise ValueError("a friction callable needs batch=B (the number of runs)")
        B = int(batch)
    else:
        fixed_model, fixed_params = _as_batch(list(friction))
        B = fixed_model.shape[0]
    if B < 1:
        raise ValueError("simulate_batch needs at least one run")
    veh = vehicle
    J, r, M, g = veh.inertia, veh.radius, veh.mass, veh.g
    n_sub = substeps(step)
    dt = step / n_sub
    a = J / dt
    rMg = r * M * g

    def vec(value: Any, name: str) -> np.ndarray:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (B,)).copy()
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite, got {arr}")
        return arr

    Tb = vec(brake_request, "brake_request")
    v = vec(v0, "v0")
    s0 = vec(slip0, "slip0")
    if np.any(v <= 0) or np.any((s0 < 0) | (s0 > 1)) or np.any(Tb < 0):
        raise ValueError("need v0 > 0, 0 <= slip0 <= 1 and brake_request >= 0 for every run")
    w = v * (1.0 - s0) / r
    x = np.zeros(B)
    stopped = np.zeros(B, dtype=bool)
    integ = np.zeros(B)
    sigma = np.zeros(B)
    n_rows = np.zeros(B, dtype=np.int64)
    was_stopped = np.zeros(B, dtype=bool)
    cache: dict = {}
    delay = np.broadcast_to(np.asarray(torque_delay, dtype=bool), (B,))
    tau = np.broadcast_to(np.asarray(actuator_tau, dtype=float), (B,))
    if np.any(tau < 0) or not np.all(np.isfinite(tau)):
        raise ValueError("actuator_tau must be finite and >= 0 for every run")
    foreign = bool(delay.any() or tau.any() or load_ratio is not None)
    lagged = tau > 0
    decay = np.exp(-dt / np.where(lagged, tau, 1.0))
    applied = None          # the torque at the actuator's output (foreign loop only)
    cmd_prev = None         # the previous step's computed torque (delayed runs)
    names = ("v", "omega", "x", "slip", "mu", "brake_torque", "u", "slip_opt_true", "slip_ref", "stopped")
    cols: dict[str, list[np.ndarray]] = {n: [] for n in names + (("normal_force",) if foreign else ())}
    ts: list[float] = []
    k = 0
    while True:
        t = k * step
        if schedule:
            model, params = friction(t, x.copy())
            model = np.broadcast_to(np.asarray(model, dtype=np.int64), (B,))
            params = np.asarray(params, dtype=float).reshape(B, 4)
        else:
            model, params = fixed_model, fixed_params
        any_mf = bool(np.any(model == 1))
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.where(v > 0, (v - r * w) / v, 0.0)
        mu_now, _ = _mu_dmu_vec(lam, model, params, any_mf)
        lam_star = _peaks(model, params, cache)
        if foreign:
            load = (np.ones(B) if load_ratio is None
                    else np.broadcast_to(np.asarray(load_ratio(t), dtype=float), (B,)).copy())
            if observer is not None:
                observer["applied_prev"] = np.zeros(B) if applied is None else applied.copy()
                observer["normal_force"] = load * M * g
        if slip_ref is None:
            ref = lam_star
        elif callable(slip_ref):
            ref = np.broadcast_to(np.asarray(slip_ref(t, v.copy(), lam.copy()), dtype=float), (B,))
        else:
            ref = np.broadcast_to(np.asarray(slip_ref, dtype=float), (B,))
        e = ref - lam
        if mode == 0:
            u_raw = np.ones(B)
        else:
            rho = (np.clip(v / cp["schedule_speed"], cp["schedule_min_ratio"], 1.0) if cp["gain_scheduling"]
                   else np.ones(B))
            if mode == 1:
                u_raw = cp["kp"] * rho * e + cp["ki"] * rho * integ
            else:
                eps_s = cp["smc_eps"] / rho
                sat = np.clip((e + cp["smc_k0"] * sigma) / eps_s, -1.0, 1.0)
                u_raw = 0.5 + cp["smc_beta"] * sat
        u = np.clip(u_raw, 0.0, 1.0)
        Tw = Tb * u
        if foreign:
            cmd = np.where(delay, Tw if cmd_prev is None else cmd_prev, Tw)
            cmd_prev = Tw
            if applied is None:         # a lagged actuator starts released (brake onset), the others at once
                applied = np.where(lagged, 0.0, cmd)
            applied = np.where(lagged, applied, cmd)
            Tw = applied                # held over the step where there is no lag; the lag runs in the substeps
            cols["normal_force"].append(load * M * g)
        ts.append(t)
        for name, val in (("v", v), ("omega", w), ("x", x), ("slip", lam), ("mu", mu_now), ("brake_torque", Tw),
                          ("u", u), ("slip_opt_true", lam_star), ("slip_ref", ref), ("stopped", stopped)):
            cols[name].append(np.array(val, copy=True))
        # A run's last row is the first one at which it has stopped.
        n_rows[~was_stopped] = k + 1
        was_stopped = stopped.copy()
        if np.all(stopped) or t >= t_max:
            break
        active = ~stopped
        if mode == 1:
            cond = ((u_raw > 0) & (u_raw < 1)) | ((u_raw >= 1) & (e < 0)) | ((u_raw <= 0) & (e > 0))
            integ = np.where(active & cond, integ + e * step, integ)
        elif mode == 2:
            sigma = np.where(active, sigma + step * (-cp["smc_k0"] * sigma + eps_s * sat), sigma)
        rMg_k = rMg * load if foreign else rMg
        g_k = g * load if foreign else g
        for _ in range(n_sub):
            run = ~stopped
            if not np.any(run):
                break
            if foreign and lagged.any():   # applied -> cmd, exact over the substep; held within it
                applied = np.where(lagged, cmd + (applied - cmd) * decay, applied)
                Tw = applied
            all_run = bool(run.all())
            vs = v if all_run else np.where(run, v, 1.0)   # stopped runs: dummy values, results discarded
            top = vs / r
            tol = NEWTON_RTOL * a * np.maximum(1.0, w)

            def res(wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                lam_ = (vs - r * wp) / vs
                mu_, dmu_ = _mu_dmu_vec(lam_, model, params, any_mf)
                return a * (wp - w) - rMg_k * mu_ + Tw, a + rMg_k * dmu_ * r / vs

            # One evaluation on the stacked points (locked end, free end, Newton start) instead of three.
            pts = np.stack([np.zeros(B), top, np.clip(w, 0.0, top)])
            F, DF = res(pts)
            locked = F[0] >= 0.0
            free = ~locked & (F[1] <= 0.0)
            lo, hi = np.zeros(B), top.copy()
            wp, f, df = pts[2], F[2], DF[2]
            todo = ~locked & ~free
            # Same iteration count as _solve_omega: at most NEWTON_MAX_ITER evaluations.
            for it in range(NEWTON_MAX_ITER):
                todo = todo & (np.abs(f) > tol)
                if not np.any(todo):
                    break
                lo = np.where(todo & (f < 0), wp, lo)
                hi = np.where(todo & (f >= 0), wp, hi)
                with np.errstate(divide="ignore", invalid="ignore"):
                    nxt = np.where(df > 0, wp - f / df, -1.0)
                bad = ~((lo < nxt) & (nxt < hi))
                nxt = np.where(bad, 0.5 * (lo + hi), nxt)
                wp = np.where(todo, nxt, wp)
                if it < NEWTON_MAX_ITER - 1:
                    f, df = res(wp)
            wp = np.where(locked, 0.0, np.where(free, top, wp))
            lam_p = (vs - r * wp) / vs
            mu_p, _ = _mu_dmu_vec(lam_p, model, params, any_mf)
            v_new = vs - dt * mu_p * g_k
            if all_run:
                x = x + dt * (vs + v_new) / 2.0
                w, v = wp, v_new
            else:
                x = np.where(run, x + dt * (vs + v_new) / 2.0, x)
                w = np.where(run, wp, w)
                v = np.where(run, v_new, v)
            stopped = stopped | (run & (v_new < stop_speed))
        k += 1
    out = {name: np.stack(vals) for name, vals in cols.items()}
    out["t"] = np.array(ts)
    out["n_rows"] = n_rows
    return out
