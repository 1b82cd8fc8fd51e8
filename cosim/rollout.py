"""An aircraft landing rollout: JSBSim as the airframe (cosim/airframe.py) and, per braked main gear, a wheel
FMU, a slip_controller FMU and an estimator FMU, in a thin fixed-step loop (the master's ``System`` assumes an
FMU plant; the airframe is a Python object).

Per braked gear k at each communication point t_j = j h (docs/aircraft.md):

1. controller: set slip (wheel), slip_ref (the estimator's last output, the wheel's ``slip_opt_true`` for the
   oracle, or 0.10 for the fixed target), v (the axle's ground speed) and brake_request (twice the torque of
   the dry-asphalt peak at the wheel's present load, capped at torque_max); read brake_torque;
2. wheel: set v_ground and normal_force (per wheel: the gear's ground-normal force / braked wheels) from
   JSBSim and brake_torque_cmd; the runway's friction parameters when the gear enters a new segment;
3. estimator: set v_meas, omega_meas, brake_torque (the wheel's measured applied torque) and normal_force
   (unless the normal-force connection is off: then it keeps 0 and the estimator uses mass g);
4. doStep of the three, then read the wheel's outputs and the estimator's slip_opt_hat (used at t_{j+1}:
   one step of delay, as an importer's master would give it);

then JSBSim steps once with each gear's force = braked wheels x the wheel's ``fx_mean`` (the mean tyre force
over the step just taken). The FMU calls of a step are one call of the master's C kernel (``cosim.native``,
``backend="native"``, the default when it builds), or raw ctypes calls from Python through prototype-less
function pointers as in the master's generated loop (``backend="python"``); both give the same results.

References: ``controller="stock"`` is JSBSim's own brakes at full pedal (no FMU); ``estimator="fixed"`` a
fixed slip target of :data:`FIXED_SLIP_TARGET`.
"""

from __future__ import annotations

import ctypes
import functools
import math
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from optislip.common import components as registry
from optislip.common.friction import get_surface
from optislip.cosim.airframe import Airframe, AirframeConfig
from optislip.cosim.master import FMUCallError, RunNotStoppedError, _Instance

__all__ = ["FIXED_SLIP_TARGET", "AircraftRun", "run_rollout", "rollout_metrics", "airframe_config",
           "static_wheel_load", "GEAR_SIGNALS"]

#: The classic anti-skid set-point of the fixed-target reference.
FIXED_SLIP_TARGET = 0.10
G = 9.80665
#: Recorded per gear (suffixed ``[k]``): axle ground speed, normal force per wheel, slip, mu, set-point, true
#: optimal slip, applied brake torque per wheel, the gear's tyre force.
GEAR_SIGNALS = ("v_ground", "normal_force", "slip", "mu", "slip_ref", "slip_opt_true", "brake_torque", "fx")
_WHEEL_OUT = ("slip", "mu", "fx_mean", "brake_torque", "omega_meas", "brake_torque_meas", "slip_opt_true")
_FRICTION = {0: ("c1", "c2", "c3"), 1: ("mf_B", "mf_C", "mf_D", "mf_E")}
ESTIMATOR_CHOICES = ("mlp", "rls", "oracle", "fixed")
CONTROLLER_CHOICES = ("pi", "smc", "stock")


@dataclass
class AircraftRun:
    """One rollout: ``t`` (s), ``signals`` (``speed``, ``distance``, ``<gear signal>[k]``), the metrics."""

    t: np.ndarray
    signals: dict[str, np.ndarray]
    metrics: dict[str, Any]
    gear_names: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    loop_s: float = 0.0


def airframe_config(scenario: Any) -> AirframeConfig:
    """The airframe of an aircraft scenario (its ``[aircraft]`` table and step)."""
    a = scenario.aircraft
    if a is None:
        raise ValueError(f"scenario {scenario.name!r} has no [aircraft] table: not an aircraft rollout")
    return AirframeConfig(model=a.model, landing_weight=a.landing_weight, touchdown_speed=scenario.v0,
                          flaps=a.flaps, spoilers=a.spoilers, reverse_thrust=a.reverse_thrust, step=scenario.step)


def static_wheel_load(af: Airframe, braked_wheels: int) -> float:
    """The static load of one braked wheel (N): the main gears' share of the weight from the gear positions
    (nose gear = the first contact of both bundled files), split over the two gears' braked wheels."""
    fdm = af.fdm
    x_nose = fdm["gear/unit[0]/x-position"]
    x_main = sum(fdm[f"gear/unit[{i}]/x-position"] for i in af.gear_index) / len(af.gear_index)
    x_cg = fdm["inertia/cg-x-in"]
    share = (x_cg - x_nose) / (x_main - x_nose)
    return fdm["inertia/weight-lbs"] * 4.4482216152605 * share / (len(af.gear_index) * braked_wheels)


def _raw(inst: _Instance, fname: str) -> Any:
    fn = ctypes.CFUNCTYPE(ctypes.c_int)(ctypes.cast(inst.f[fname], ctypes.c_void_p).value)
    fn.argtypes = None
    return fn


class _Port:
    """A group of real variables of one instance with its ctypes buffers: ``vals[i]`` and a bound call."""

    def __init__(self, inst: _Instance, names: Sequence[str], write: bool) -> None:
        v3 = inst.version == 3
        n = len(names)
        self.vr = (ctypes.c_uint * n)(*[inst.var(v).vr for v in names])
        self.vals = (ctypes.c_double * n)()
        self.n = ctypes.c_size_t(n)
        fname = ("fmi3SetFloat64" if v3 else "fmi2SetReal") if write else ("fmi3GetFloat64" if v3 else "fmi2GetReal")
        args = (ctypes.c_void_p(inst.handle), self.vr, self.n, self.vals) + ((self.n,) if v3 else ())
        self.call = functools.partial(_raw(inst, fname), *args)


def _do_step(inst: _Instance, tt: ctypes.c_double, hh: ctypes.c_double) -> Any:
    h = ctypes.c_void_p(inst.handle)
    if inst.version == 3:
        flags = [ctypes.pointer(ctypes.c_bool(False)) for _ in range(3)]
        return functools.partial(_raw(inst, "fmi3DoStep"), h, tt, hh, ctypes.c_bool(True), *flags,
                                 ctypes.pointer(ctypes.c_double(0.0)))
    return functools.partial(_raw(inst, "fmi2DoStep"), h, tt, hh, ctypes.c_int(1))


def _fmus(names: list[str], fmi_version: int, fmus: Mapping[str, Path] | None, cache_dir: Path | None,
          log: Any) -> dict[str, Path]:
    paths = {k: Path(v) for k, v in dict(fmus or {}).items()}
    missing = [n for n in names if n not in paths]
    if missing:
        from optislip.cosim.fmus import ensure_fmus

        paths.update({k: Path(v) for k, v in ensure_fmus(missing, fmi_version, cache_dir=cache_dir, log=log).items()})
    return paths


def _segment_index(segments: Sequence[Any], i: int, t: float, x: float) -> int:
    """The runway segment in force (only moves forward: segment i ends once t >= its time or x >= its distance)."""
    while i < len(segments) - 1:
        s = segments[i]
        if (s.until_time is not None and t >= s.until_time) or (s.until_distance is not None and x >= s.until_distance):
            i += 1
        else:
            break
    return i


class _NativeGears:
    """The FMU calls of one step, every gear, as one call of the master's C kernel (``cosim.native``: the same
    calls as the Python loop, so the same results; calls on different instances are independent, so their
    order across gears does not matter). Bus: t, speed, distance, then per gear the wheel outputs W (7), the
    controller inputs C (4) and output CO, the wheel inputs WI (3), the estimator inputs EI (4) and output EO;
    the kernel records the bus at t_k (before the doSteps) into row k."""

    W, C, CO, WI, EI, EO, PER = 0, 7, 11, 12, 15, 19, 20

    def __init__(self, gears: list[tuple[_Instance, _Instance, _Instance | None]], mode: int, fixed: float,
                 h: float, rows: int) -> None:
        from optislip.cosim import native

        dll = native.load_kernel()
        self.n_bus = 3 + self.PER * len(gears)
        self.bus = (ctypes.c_double * self.n_bus)()
        self.rec = np.zeros((rows, self.n_bus))
        self._keep: list[Any] = []
        self.labels: list[str] = []

        def vrs(inst: _Instance, names: Sequence[str]) -> int:
            arr = (ctypes.c_uint32 * len(names))(*[inst.var(v).vr for v in names])
            self._keep.append(arr)
            return ctypes.addressof(arr)

        def call(inst: _Instance, kind: str, names: Sequence[str], off: int) -> dict[str, Any]:
            v3 = inst.version == 3
            fname = {"get": "fmi3GetFloat64" if v3 else "fmi2GetReal",
                     "set": "fmi3SetFloat64" if v3 else "fmi2SetReal"}[kind]
            code = {("get", False): native.GET_REAL2, ("get", True): native.GET_REAL3,
                    ("set", False): native.SET_REAL2, ("set", True): native.SET_REAL3}[(kind, v3)]
            return {"code": code, "n": len(names), "off": off, "fn": native._fn_address(inst, fname),
                    "handle": inst.handle, "vr": vrs(inst, names), "label": f"{inst.name} {fname}"}

        def step(inst: _Instance) -> dict[str, Any]:
            v3 = inst.version == 3
            fname = "fmi3DoStep" if v3 else "fmi2DoStep"
            return {"code": native.DOSTEP3 if v3 else native.DOSTEP2, "fn": native._fn_address(inst, fname),
                    "handle": inst.handle, "label": f"{inst.name} {fname}"}

        def copy(dst: int, src: int) -> dict[str, Any]:
            return {"code": native.COPY, "off": dst, "src": src, "label": "copy"}

        first: list[dict[str, Any]] = []
        sets: list[dict[str, Any]] = []
        steps: list[dict[str, Any]] = []
        gets: list[dict[str, Any]] = []
        self.base = []
        for g, (w, c, e) in enumerate(gears):
            b = 3 + self.PER * g
            self.base.append(b)
            W, C, CO, WI, EI, EO = (b + o for o in (self.W, self.C, self.CO, self.WI, self.EI, self.EO))
            first.append(call(w, "get", _WHEEL_OUT, W))
            sets.append(copy(C, W))  # slip
            if mode == 0:
                sets.append(copy(C + 1, EO))  # the estimator's output of the previous step
            elif mode == 1:
                sets.append(copy(C + 1, W + 6))  # the wheel's true optimal slip
            else:
                self.bus[C + 1] = fixed
            sets += [call(c, "set", ("slip", "slip_ref", "v", "brake_request"), C),
                     call(c, "get", ("brake_torque",), CO), copy(WI + 2, CO),
                     call(w, "set", ("v_ground", "normal_force", "brake_torque_cmd"), WI)]
            steps += [step(c), step(w)]
            gets.append(call(w, "get", _WHEEL_OUT, W))
            if e is not None:
                first.append(call(e, "get", ("slip_opt_hat",), EO))
                sets += [copy(EI + 1, W + 4), copy(EI + 2, W + 5),
                         call(e, "set", ("v_meas", "omega_meas", "brake_torque", "normal_force"), EI)]
                steps.append(step(e))
                gets.append(call(e, "get", ("slip_opt_hat",), EO))
        body = sets + [{"code": native.RECORD, "label": "record"}] + steps + gets
        self.body, self.body_labels = self._pack(native.Op, body)
        self.first, self.first_labels = self._pack(native.Op, first)
        # one argument block per list: a call converts one pointer (12 arguments cost ~3 us a step)
        fn = ctypes.CFUNCTYPE(ctypes.c_int)(ctypes.cast(dll.optislip_run_args, ctypes.c_void_p).value)
        fn.argtypes = None  # prototype-less: the argument is a c_void_p holding the block's address
        self.k = ctypes.c_int64(0)
        self.fail_op = ctypes.c_int64(-1)
        self.fail_status = ctypes.c_int(0)

        def block(ops: Any, n_ops: int) -> Any:
            args = native.RunArgs(ops=ctypes.addressof(ops), n_ops=n_ops, loop=0, bus=ctypes.addressof(self.bus),
                                  n_bus=self.n_bus, h=h, rec=self.rec.ctypes.data, rec_rows=rows,
                                  k_io=ctypes.addressof(self.k), kend=rows, fail_op=ctypes.addressof(self.fail_op),
                                  fail_status=ctypes.addressof(self.fail_status))
            self._keep.append(args)
            return functools.partial(fn, ctypes.c_void_p(ctypes.addressof(args)))

        self.run_body = block(self.body, len(body))
        self.run_first = block(self.first, len(first))

    def _pack(self, op_type: Any, ops: list[dict[str, Any]]) -> tuple[Any, list[str]]:
        arr = (op_type * max(1, len(ops)))()
        for i, o in enumerate(ops):
            for key, value in o.items():
                if key != "label":
                    setattr(arr[i], key, value)
        self._keep.append(arr)
        return arr, [o["label"] for o in ops]

    def failure(self, code: int, labels: list[str], t: float) -> FMUCallError:
        """The error of a kernel return code other than 0 (the failed call and its status)."""
        what = labels[self.fail_op.value] if 0 <= self.fail_op.value < len(labels) else f"op {self.fail_op.value}"
        return FMUCallError(f"{what} returned status {self.fail_status.value} at t = {t:.6g} s (native kernel"
                            f" code {code})")


def run_rollout(scenario: Any, *, controller: str = "pi", estimator: str | Path = "mlp", normal_force: bool = True,
                fmi_version: int = 2, fmus: Mapping[str, Path] | None = None, cache_dir: Path | None = None,
                controller_params: Mapping[str, float] | None = None,
                estimator_params: Mapping[str, float] | None = None, max_time: float | None = None,
                log: Any = None, backend: str = "auto") -> AircraftRun:
    """Run aircraft scenario ``scenario`` (with an ``[aircraft]`` table) to its stop speed (see the module
    docstring). ``controller``: pi, smc or stock (JSBSim's brakes); ``estimator``: mlp, rls, oracle, fixed
    or the path of an estimator FMU; ``normal_force``: connect the gear's normal force to the estimator;
    ``controller_params`` / ``estimator_params``: start values over the defaults (gains, ``derivative_tau``);
    ``max_time`` (s) ends the run early (tests); ``backend``: ``native`` (the FMU calls of a step in the
    master's C kernel), ``python`` (ctypes calls from Python; the same results) or ``auto`` (native when the
    kernel builds). Raises FMUCallError on a failed FMU call."""
    t_start = time.perf_counter()
    if backend not in ("auto", "native", "python"):
        raise ValueError(f"backend must be auto, native or python, got {backend!r}")
    if controller not in CONTROLLER_CHOICES:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLER_CHOICES)}, got {controller!r}")
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    est = str(estimator)
    drop_in: Path | None = None
    if controller != "stock" and est not in ESTIMATOR_CHOICES:
        drop_in = Path(estimator)
        if drop_in.suffix.lower() != ".fmu" or not drop_in.is_file():
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATOR_CHOICES)} or the path of an existing"
                             f" .fmu file, got {est!r}")
        est = drop_in.name
    table = scenario.aircraft
    cfg = airframe_config(scenario)
    h = float(scenario.step)
    kmax = int(round((max_time if max_time is not None else scenario.t_max) / h))
    stop_speed = float(scenario.stop_speed)
    if controller == "stock":
        return _stock_rollout(scenario, cfg, kmax, stop_speed, t_start)

    wheel_model = registry.WHEELS[registry.DEFAULT_WHEEL].fmu_model
    ctrl_model = registry.controller(controller).fmu_model
    need = [wheel_model, ctrl_model]
    est_model = registry.estimator_fmus().get(est)
    if est_model:
        need.append(est_model)
    paths = _fmus(need, fmi_version, fmus, cache_dir, log)
    est_path = drop_in if drop_in is not None else (paths[est_model] if est_model else None)

    af = Airframe(cfg, brakes="external")
    messages: list = []
    insts: list[_Instance] = []
    try:
        n_w = table.braked_wheels
        fz_static = static_wheel_load(af, n_w)
        lanes = [scenario.segments, scenario.right_segments or scenario.segments]
        family = scenario.segments[0].friction.model
        ctrl_start = {"mode": registry.controller(controller).mode, "brake_request": table.torque_max,
                      "kp": table.kp, "ki": table.ki, "smc_eps": table.smc_eps}
        ctrl_start.update(controller_params or {})
        gears = []
        for k, state in enumerate(af.states):
            seg = lanes[min(k, 1)][0].friction
            wheel_start = {"inertia": table.wheel_inertia, "radius": table.wheel_radius,
                           "omega0": state.v_ground / table.wheel_radius, "actuator_tau": table.actuator_tau,
                           "torque_rate_max": table.torque_rate_max, "torque_max": table.torque_max,
                           "omega_noise_std": table.omega_noise_std, "torque_noise_std": table.torque_noise_std,
                           "seed": table.seed + k, "friction_model": family,
                           "v_ground": state.v_ground, "normal_force": state.normal_force / n_w}
            wheel_start.update({n: float(p) for n, p in zip(_FRICTION[family], seg.params)})
            w = _Instance(f"wheel{k}", paths[wheel_model], messages, log)
            c = _Instance(f"controller{k}", paths[ctrl_model], messages, log)
            e = _Instance(f"estimator{k}", est_path, messages, log) if est_path is not None else None
            est_start = {"mass": fz_static / G, "inertia": table.wheel_inertia, "radius": table.wheel_radius, "g": G}
            if e is not None and "brake_torque_continuous" in e.vars:
                # the estimator reads the wheel's applied torque, the brake actuator's state: a continuous signal
                est_start["brake_torque_continuous"] = True
            est_start.update(estimator_params or {})
            for inst, start in ((w, wheel_start), (c, ctrl_start), (e, est_start)):
                if inst is None:
                    continue
                insts.append(inst)
                inst.instantiate()
                inst.set_start_values(start)
                inst.initialize(0.0, scenario.t_max)
            gears.append((w, c, e))
        tt, hh = ctypes.c_double(0.0), ctypes.c_double(h)
        lanes_state = [[lanes[min(g, 1)], 0] for g in range(len(gears))]
        plan = []
        for k, (w, c, e) in enumerate(gears):
            wout = _Port(w, _WHEEL_OUT, False)
            wout.call()
            win = _Port(w, ("v_ground", "normal_force", "brake_torque_cmd"), True)
            wfric = _Port(w, _FRICTION[family], True)
            cin = _Port(c, ("slip", "slip_ref", "v", "brake_request"), True)
            cout = _Port(c, ("brake_torque",), False)
            steps = [_do_step(c, tt, hh), _do_step(w, tt, hh)]
            ein = eout = None
            if e is not None:
                ein = _Port(e, ("v_meas", "omega_meas", "brake_torque", "normal_force"), True)
                eout = _Port(e, ("slip_opt_hat",), False)
                steps.append(_do_step(e, tt, hh))
                eout.call()
            plan.append((wout, win, wfric, cin, cout, ein, eout, steps))
        # the controller's authority follows the load: twice the torque of the dry-asphalt peak at the wheel's
        # present normal force (the quarter car's default rule, with a load that changes), capped at torque_max
        request_gain = 2.0 * get_surface("dry_asphalt").peak()[1] * table.wheel_radius
        torque_max = table.torque_max
        ref_kind = "oracle" if est == "oracle" else "fixed" if est == "fixed" else "estimator"
        ncol = 3 + len(GEAR_SIGNALS) * len(gears)
        rec = array("d")
        extend = rec.extend
        inf = math.inf
        n_fric = len(_FRICTION[family])
        # Per gear, everything the step needs as locals (bound calls and ctypes buffers): the loop is hot.
        hot = []
        for wout, win, wfric, cin, cout, ein, eout, steps in plan:
            hot.append((wout.vals, wout.call, win.vals, win.call, cin.vals, cin.call, cout.vals, cout.call,
                        ein.vals if ein else None, ein.call if ein else None, eout.vals if eout else None,
                        eout.call if eout else None, tuple(steps)))
        mode = 1 if ref_kind == "oracle" else 2 if ref_kind == "fixed" else 0
        has_est = est_path is not None

        def ends(g: int) -> tuple[float, float]:
            lane, i = lanes_state[g]
            if i >= len(lane) - 1:
                return inf, inf
            seg = lane[i]
            return (seg.until_distance if seg.until_distance is not None else inf,
                    seg.until_time if seg.until_time is not None else inf)

        def switch(t: float, x: float) -> tuple[float, float]:
            """Set the friction of the gears that entered a new segment; the next switching distance, time."""
            for g, (_, _, wfric, *_rest) in enumerate(plan):
                lane = lanes_state[g]
                i = _segment_index(lane[0], lane[1], t, x)
                if i != lane[1]:
                    lane[1] = i
                    for j, p in enumerate(lane[0][i].friction.params[:n_fric]):
                        wfric.vals[j] = p
                    if wfric.call() > 1:
                        raise FMUCallError(f"wheel{g}: setting the friction parameters failed at t = {t:.6g} s")
            e = [ends(g) for g in range(len(plan))]
            return min(v[0] for v in e), min(v[1] for v in e)

        next_x, next_t = switch(0.0, 0.0)
        states = af.states
        get_speed, get_dist, x0 = af._vg.get_double_value, af._dist.get_double_value, af._x0
        af_step = af.step
        forces = [0.0] * len(hot)
        fixed = FIXED_SLIP_TARGET
        k = 0
        stopped = False
        if backend == "auto":
            from optislip.cosim import native

            backend = "native" if native.available() else "python"
        if backend == "native":
            ng = _NativeGears(gears, mode, fixed, h, kmax + 1)
            data, stopped, t_loop = _native_loop(ng, af, switch, next_x, next_t, h, kmax, stop_speed, n_w,
                                                 request_gain, torque_max, normal_force, has_est)
        else:
            t_loop = time.perf_counter()
        while backend == "python":
            speed = get_speed() * 0.3048
            x = get_dist() - x0
            t = k * h
            if x >= next_x or t >= next_t:
                next_x, next_t = switch(t, x)
            extend((t, speed, x))
            tt.value = t
            for g, (wo, wget, wi, wset, ci, cset, co, cget, ei, eset, eo, eget, steps) in enumerate(hot):
                _, vg, fn, _ = states[g]
                ref = eo[0] if mode == 0 else wo[6] if mode == 1 else fixed
                fzw = fn / n_w
                tb = request_gain * fzw
                ci[0] = wo[0]
                ci[1] = ref
                ci[2] = vg
                ci[3] = tb if tb < torque_max else torque_max
                s1 = cset() | cget()
                wi[0] = vg
                wi[1] = fzw
                wi[2] = co[0]
                s1 |= wset()
                if has_est:
                    ei[0] = vg
                    ei[1] = wo[4]
                    ei[2] = wo[5]
                    ei[3] = fzw if normal_force else 0.0
                    s1 |= eset()
                extend((vg, fzw, wo[0], wo[1], ref, wo[6], wo[3], wo[2] * n_w))
                for step in steps:
                    s1 |= step()
                s1 |= wget()
                if has_est:
                    s1 |= eget()
                if s1 > 1:
                    raise FMUCallError(f"gear {g}: an FMU call failed at t = {t:.6g} s (step {k})"
                                       + "".join(f"\n    FMU log [{m[1]}] {m[0]}: {m[3]}" for m in messages[-3:]))
                forces[g] = wo[2] * n_w
            if speed < stop_speed:
                stopped = True
                break
            if k >= kmax:
                break
            states = af_step(forces)
            k += 1
        if backend == "python":
            t_loop = time.perf_counter() - t_loop
            data = np.frombuffer(rec, dtype=np.float64).reshape(-1, ncol).copy()
    finally:
        for inst in insts:
            inst.free()
        af.close()
    run = _to_run(data, af.gear_names, scenario, controller, est, fmi_version, normal_force, stopped)
    run.loop_s = t_loop
    run.metrics["backend"] = backend
    run.wall_s = time.perf_counter() - t_start
    if not np.isfinite(data).all():
        bad = np.argwhere(~np.isfinite(data))[0]
        raise FMUCallError(f"a recorded signal is not finite at t = {data[bad[0], 0]:.6g} s (column {bad[1]})")
    if not stopped and max_time is None:
        raise RunNotStoppedError(f"scenario {scenario.name!r} ({controller}, {est}): the aircraft was still at"
                                 f" {run.signals['speed'][-1]:.2f} m/s > stop_speed {stop_speed:g} m/s at t_max ="
                                 f" {scenario.t_max:g} s; raise t_max", None)
    return run


def _native_loop(ng: _NativeGears, af: Airframe, switch: Any, next_x: float, next_t: float, h: float, kmax: int,
                 stop_speed: float, n_w: int, request_gain: float, torque_max: float, normal_force: bool,
                 has_est: bool) -> tuple[np.ndarray, bool, float]:
    """The step loop of :func:`run_rollout` with the FMU calls in the C kernel: (record in the Python loop's
    column layout, stopped, loop seconds)."""
    bus = ng.bus
    code = ng.run_first()
    if code:
        raise ng.failure(code, ng.first_labels, 0.0)
    get_speed, get_dist, x0 = af._vg.get_double_value, af._dist.get_double_value, af._x0
    af_step = af.step
    kk = ng.k
    run_body = ng.run_body
    gears = [(b, b + ng.C + 2, b + ng.C + 3, b + ng.WI, b + ng.WI + 1, b + ng.EI, b + ng.EI + 3, b + ng.W + 2)
             for b in ng.base]
    forces = [0.0] * len(gears)
    states = af.states
    k = 0
    stopped = False
    t_loop = time.perf_counter()
    while True:
        speed = get_speed() * 0.3048
        x = get_dist() - x0
        t = k * h
        if x >= next_x or t >= next_t:
            next_x, next_t = switch(t, x)
        bus[0] = t
        bus[1] = speed
        bus[2] = x
        for g, (_, cv, creq, wv, wfz, ev, efz, _) in enumerate(gears):
            _, vg, fn, _ = states[g]
            fzw = fn / n_w
            tb = request_gain * fzw
            bus[cv] = vg
            bus[creq] = tb if tb < torque_max else torque_max
            bus[wv] = vg
            bus[wfz] = fzw
            if has_est:
                bus[ev] = vg
                bus[efz] = fzw if normal_force else 0.0
        kk.value = k
        code = run_body()
        if code:
            raise ng.failure(code, ng.body_labels, t)
        if speed < stop_speed:
            stopped = True
            break
        if k >= kmax:
            break
        for g, gear in enumerate(gears):
            forces[g] = bus[gear[7]] * n_w
        states = af_step(forces)
        k += 1
    t_loop = time.perf_counter() - t_loop
    rec = ng.rec[:k + 1]
    cols = [rec[:, 0], rec[:, 1], rec[:, 2]]
    for b in ng.base:
        cols += [rec[:, b + ng.WI], rec[:, b + ng.WI + 1], rec[:, b + ng.W], rec[:, b + ng.W + 1],
                 rec[:, b + ng.C + 1], rec[:, b + ng.W + 6], rec[:, b + ng.W + 3], rec[:, b + ng.W + 2] * n_w]
    return np.column_stack(cols), stopped, t_loop


def _stock_rollout(scenario: Any, cfg: AirframeConfig, kmax: int, stop_speed: float, t_start: float) -> AircraftRun:
    rows = []
    with Airframe(cfg, brakes="stock") as af:
        k = 0
        t_loop = time.perf_counter()
        while True:
            rows.append([k * cfg.step, af.speed, af.distance] +
                        [v for s in af.states for v in (s.v_ground, s.normal_force, math.nan, math.nan, math.nan,
                                                        math.nan, math.nan, math.nan)])
            if af.speed < stop_speed or k >= kmax:
                break
            af.step()
            k += 1
        t_loop = time.perf_counter() - t_loop
        run = _to_run(np.array(rows), af.gear_names, scenario, "stock", "none", 0, False, af.speed < stop_speed,
                      braked_wheels=1)
    run.loop_s, run.wall_s = t_loop, time.perf_counter() - t_start
    return run


def _to_run(data: np.ndarray, gear_names: list[str], scenario: Any, controller: str, estimator: str,
            fmi_version: int, normal_force: bool, stopped: bool, braked_wheels: int | None = None) -> AircraftRun:
    signals = {"speed": data[:, 1], "distance": data[:, 2]}
    for g in range(len(gear_names)):
        for j, name in enumerate(GEAR_SIGNALS):
            signals[f"{name}[{g}]"] = data[:, 3 + g * len(GEAR_SIGNALS) + j]
    n_w = braked_wheels if braked_wheels is not None else scenario.aircraft.braked_wheels
    metrics = rollout_metrics(data[:, 0], signals, len(gear_names), n_w)
    metrics.update({"scenario": scenario.name, "aircraft": scenario.aircraft.model, "controller": controller,
                    "estimator": estimator, "fmi_version": fmi_version, "normal_force_connected": bool(normal_force),
                    "stopped": bool(stopped), "gears": list(gear_names), "v0": float(scenario.v0),
                    "steps": int(len(data) - 1)})
    return AircraftRun(data[:, 0], signals, metrics, list(gear_names))


def rollout_metrics(t: np.ndarray, signals: Mapping[str, np.ndarray], n_gears: int, braked_wheels: int,
                    min_speed: float = 3.0) -> dict[str, Any]:
    """Stopping time and distance (at the last recorded point), RMSE of the set-point against the true optimal
    slip while the axle runs above ``min_speed`` (the estimators' own threshold), the normal-load range per gear
    (N, the gear's load = braked_wheels x the per-wheel signal)."""
    out: dict[str, Any] = {"braking_time_s": float(t[-1]), "stopping_distance_m": float(signals["distance"][-1])}
    rmse = []
    loads = []
    for g in range(n_gears):
        ref, true = signals[f"slip_ref[{g}]"], signals[f"slip_opt_true[{g}]"]
        sel = (signals[f"v_ground[{g}]"] > min_speed) & np.isfinite(ref)
        rmse.append(float(np.sqrt(np.mean((ref[sel] - true[sel]) ** 2))) if sel.any() else math.nan)
        fz = signals[f"normal_force[{g}]"] * braked_wheels
        loads.append([float(fz.min()), float(fz.max())])
    out["rmse_slip_opt"] = rmse
    out["normal_load_range_n"] = loads
    return out
