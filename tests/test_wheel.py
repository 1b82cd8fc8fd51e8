"""The wheel FMU (issue 15), black-box through fmpy (FMI 2 and 3): against a scalar Python reference of the
documented scheme (docs/contracts.md "Wheel FMU"), against quarter_car, and its actuator, sensors, input
checks and FMU state."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from harness.slave import FMICallException, Slave
from optislip.common.friction import SURFACES, Burckhardt, MagicFormula
from optislip.common.vehicle import Vehicle
from optislip.cosim.scenarios import default_brake_request, paper_scenario
from optislip.fmu_sources import start_values, variable_table

VERSIONS = (2, 3)
FRICTION = ("c1", "c2", "c3", "mf_B", "mf_C", "mf_D", "mf_E")
OUTPUTS = ("omega", "slip", "mu", "fx", "fx_mean", "brake_torque", "omega_meas", "brake_torque_meas",
           "slip_opt_true")
# The FMU and the reference below implement the same scheme in independent code: agreement to roundoff
# (1e-9 relative leaves room for a different libm).
RTOL = 1e-9


def wheel(built_fmus, v: int, **params) -> Slave:
    return Slave(built_fmus[("wheel", v)], "wheel").init(params)


def friction_inputs(curve: Burckhardt | MagicFormula) -> dict[str, float]:
    if isinstance(curve, Burckhardt):
        return dict(c1=curve.c1, c2=curve.c2, c3=curve.c3)
    return dict(mf_B=curve.B, mf_C=curve.C, mf_D=curve.D, mf_E=curve.E)


# ---------------------------------------------------------------------------------------------------------
# The reference: plain Python floats, one communication step at a time, as documented
# ---------------------------------------------------------------------------------------------------------

def _mu_dmu(curve: Burckhardt | MagicFormula, lam: float) -> tuple[float, float]:
    if isinstance(curve, Burckhardt):
        e = math.exp(-curve.c2 * lam)
        return curve.c1 * (1.0 - e) - curve.c3 * lam, curve.c1 * curve.c2 * e - curve.c3
    B, C, D, E = curve.B, curve.C, curve.D, curve.E
    bl = B * lam
    phi = bl - E * (bl - math.atan(bl))
    a = math.atan(phi)
    dphi = B - E * (B - B / (1.0 + bl * bl))
    return D * math.sin(C * a), D * math.cos(C * a) * C / (1.0 + phi * phi) * dphi


@dataclass
class RefWheel:
    """The documented wheel: substeps, actuator (exact lag, rate limit, clamp), implicit spin, fx_mean."""

    inertia: float = 0.45
    radius: float = 0.3
    omega0: float = 0.0
    actuator_tau: float = 0.0
    torque_rate_max: float = 0.0
    torque_max: float = 1e6
    min_speed: float = 0.1
    omega: float = 0.0
    torque: float = 0.0
    fx_mean: float = 0.0
    started: bool = False

    def _solve(self, curve, v: float, w: float, dt: float, tb: float, fz: float) -> float:
        k, rfz, r = self.inertia / dt, self.radius * fz, self.radius

        def res(w1: float) -> tuple[float, float]:
            mu, dmu = _mu_dmu(curve, (v - r * w1) / v)
            return k * (w1 - w) - rfz * mu + tb, k + rfz * dmu * r / v

        lo, hi = 0.0, v / r
        if res(lo)[0] >= 0.0:
            return lo
        if res(hi)[0] <= 0.0:
            return hi
        x, tol = min(max(w, lo), hi), 1e-10 * k * max(1.0, w)
        for _ in range(50):
            f, df = res(x)
            if abs(f) <= tol:
                break
            lo, hi = (x, hi) if f < 0.0 else (lo, x)
            nxt = x - f / df if df > 0.0 else -1.0
            x = nxt if lo < nxt < hi else 0.5 * (lo + hi)
        return x

    def step(self, curve, v: float, fz: float, cmd: float, h: float) -> None:
        ratio = h / 1e-4
        nearest = math.floor(ratio + 0.5)
        n = max(1, int(nearest if abs(ratio - nearest) <= 1e-6 * ratio else math.ceil(ratio)))
        dt = h / n
        if not self.started:
            self.omega = self.omega0 if self.omega0 > 0.0 else v / self.radius
            self.started = True
        decay = math.exp(-dt / self.actuator_tau) if self.actuator_tau > 0.0 else 0.0
        total = 0.0
        for _ in range(n):
            nxt = cmd + (self.torque - cmd) * decay
            if self.torque_rate_max > 0.0:
                lim = self.torque_rate_max * dt
                nxt = min(max(nxt, self.torque - lim), self.torque + lim)
            self.torque = min(max(nxt, 0.0), self.torque_max)
            if v >= self.min_speed:
                self.omega = self._solve(curve, v, self.omega, dt, self.torque, fz)
                total += _mu_dmu(curve, (v - self.radius * self.omega) / v)[0] * fz
        if v < self.min_speed:
            self.omega = v / self.radius
        self.fx_mean = total / n

    def outputs(self, curve, v: float, fz: float) -> dict[str, float]:
        omega = self.omega if self.started else (self.omega0 if self.omega0 > 0.0 else v / self.radius)
        slip = min(max((v - self.radius * omega) / v, 0.0), 1.0) if v >= self.min_speed else 0.0
        mu = _mu_dmu(curve, slip)[0]
        return dict(omega=omega, slip=slip, mu=mu, fx=mu * fz, fx_mean=self.fx_mean, brake_torque=self.torque)


def _inputs(k: int, h: float) -> tuple[float, float, float]:
    """A hostile but valid drive: v falls 70 -> 0 (through min_speed), Fz bounces and is 0 for a while
    (airborne), the command steps between release, moderate and far over the lock-up torque."""
    t = k * h
    v = max(0.0, 70.0 - 25.0 * t)
    fz = 0.0 if 0.3 <= t < 0.4 else 8000.0 * (1.0 + 0.3 * math.sin(9.0 * t))
    cmd = (0.0, 1500.0, 6000.0, 2500.0)[int(t / 0.25) % 4]
    return v, fz, cmd


def _run_both(fmu: Slave, ref: RefWheel, curves, n_steps: int, h: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    get = fmu.getter(*OUTPUTS[:6])
    set_ = fmu.setter("v_ground", "normal_force", "brake_torque_cmd")
    rows_f, rows_r = [], []
    for k in range(n_steps):
        curve = curves(k)
        v, fz, cmd = _inputs(k, h)
        set_([v, fz, cmd])
        fmu.set(**friction_inputs(curve))
        rows_f.append(get())
        o = ref.outputs(curve, v, fz)
        rows_r.append([o[n] for n in OUTPUTS[:6]])
        fmu.step(k * h, h)
        ref.step(curve, v, fz, cmd, h)
    return np.array(rows_f), np.array(rows_r)


@pytest.mark.parametrize("family", ("burckhardt", "magic_formula"))
def test_matches_the_reference_and_fmi2_equals_fmi3(built_fmus, family):
    params = dict(inertia=1.7, radius=0.45, actuator_tau=0.02, torque_rate_max=4e4, torque_max=5000.0)
    if family == "burckhardt":
        model, first, second = 0, SURFACES["dry_asphalt"], SURFACES["wet_asphalt"]
    else:
        model, first, second = 1, MagicFormula(10.0, 1.9, 1.0, 0.97), MagicFormula(8.0, 1.6, 0.7, 0.9)

    def curves(k: int):
        return first if k < 500 else second

    results = []
    for v in VERSIONS:
        fmu = wheel(built_fmus, v, friction_model=model, **params)
        got, want = _run_both(fmu, RefWheel(**params), curves, 3000)
        fmu.close()
        for j, name in enumerate(OUTPUTS[:6]):
            scale = max(1.0, float(np.max(np.abs(want[:, j]))))
            err = float(np.max(np.abs(got[:, j] - want[:, j])))
            assert err <= RTOL * scale, f"FMI {v} {name}: max |FMU - reference| = {err:g}"
        results.append(got)
    assert np.array_equal(results[0], results[1])
    got = results[0]
    # the drive reached the regimes it is meant to: locked, airborne (no force), free rolling below min_speed
    assert got[:, 1].max() == 1.0 and np.any((got[:, 3] == 0.0) & (got[:, 1] > 0.0)) and got[-1, 1] == 0.0
    assert got[:, 5].max() == 5000.0  # torque_max reached


def test_slip_opt_true_is_the_peak_of_the_current_curve(built_fmus):
    for v in VERSIONS:
        for model, curve in ((0, SURFACES["snow"]), (1, MagicFormula(10.0, 1.9, 1.0, 0.97))):
            w = wheel(built_fmus, v, friction_model=model)
            w.set(v_ground=50.0, normal_force=1e4, **friction_inputs(curve))
            assert w.get1("slip_opt_true") == pytest.approx(curve.peak()[0], abs=1e-7)
            w.close()


# ---------------------------------------------------------------------------------------------------------
# Against quarter_car: the same wheel, with the vehicle equation closed in Python
# ---------------------------------------------------------------------------------------------------------

def _quarter_car_run(built_fmus, fv: int, curve, tw_fn) -> tuple[float, float]:
    """quarter_car's stopping distance and time with the torque tw_fn(slip, slip_opt_true, v)."""
    p = Slave(built_fmus[("quarter_car", fv)], "plant").init(friction_inputs(curve))
    k, h = 0, 1e-3
    while not p.get1("stopped"):
        slip, lam_star, v = p.get("slip", "slip_opt_true", "v")
        p.set(brake_torque=tw_fn(slip, lam_star, v))
        p.step(k * h, h)
        k += 1
    x = p.get1("x")
    p.close()
    return x, k * h


def _wheel_run(built_fmus, fv: int, curve, tw_fn, veh: Vehicle, h: float = 1e-3) -> tuple[float, float]:
    """The wheel driven with v(t) from M dv/dt = -fx_mean and Fz = M g (explicit, per communication step h),
    trapezoidal x, stopped at quarter_car's stop_speed."""
    w = Slave(built_fmus[("wheel", fv)], "wheel").init(dict(inertia=veh.inertia, radius=veh.radius))
    w.set(normal_force=veh.mass * veh.g, **friction_inputs(curve))
    set_v, set_tw, get_fx = w.setter("v_ground"), w.setter("brake_torque_cmd"), w.getter("fx_mean")
    get_slip = w.getter("slip", "slip_opt_true")
    k, v, x, tw = 0, 80.0, 0.0, None
    while v >= 1.0:
        set_v([v])
        new = tw_fn(*get_slip(), v)
        if new != tw:
            set_tw([new])
            tw = new
        w.step(k * h, h)
        v1 = max(0.0, v - h * get_fx()[0] / veh.mass)
        x += h * (v + v1) / 2.0
        v, k = v1, k + 1
    w.close()
    return x, k * h


@pytest.mark.parametrize("v", VERSIONS)
def test_reproduces_quarter_car_on_scenario_d(built_fmus, v):
    scenario = paper_scenario("D")
    curve, veh = scenario.segments[0].friction, scenario.vehicle
    assert veh == Vehicle() and scenario.v0 == 80.0 and scenario.stop_speed == 1.0
    open_loop = default_brake_request(scenario, "none")  # holds the dry-asphalt peak

    def constant(*_: float) -> float:
        return open_loop

    def p_law(slip: float, lam_star: float, speed: float) -> float:
        return min(max(0.0, open_loop * (1.0 + 40.0 * (lam_star - slip))), 2.0 * open_loop)

    if v == 2:  # FMI 3 steps bit for bit like FMI 2 (test_matches_the_reference_and_fmi2_equals_fmi3)
        xq, tq = _quarter_car_run(built_fmus, v, curve, constant)
        assert 200.0 < xq < 400.0
        # at h = 1e-4 (one substep per step) the Python vehicle update is quarter_car's own: equal to roundoff
        # (measured 2e-16 relative)
        xw, tw = _wheel_run(built_fmus, v, curve, constant, veh, h=1e-4)
        assert xw == pytest.approx(xq, rel=1e-12) and tw == pytest.approx(tq, abs=1e-3)
    # at an airframe's 1 ms step v is held over the step (quarter_car moves it every 0.1 ms): measured
    # -4.3e-5 (open loop at the knife-edge peak torque: +8.9e-5)
    for law in (constant, p_law):
        xq, tq = _quarter_car_run(built_fmus, v, curve, law)
        xw, tw = _wheel_run(built_fmus, v, curve, law, veh)
        assert xw == pytest.approx(xq, rel=2e-4), (law.__name__, xw, xq)
        assert tw == pytest.approx(tq, abs=0.05)


# ---------------------------------------------------------------------------------------------------------
# Actuator and sensors
# ---------------------------------------------------------------------------------------------------------

def _torque_trace(built_fmus, fv: int, steps: int, cmd: float, **params) -> np.ndarray:
    w = wheel(built_fmus, fv, **params)
    w.set(brake_torque_cmd=cmd)  # v_ground = 0 < min_speed: the wheel rolls, only the actuator moves
    out = []
    for k in range(steps):
        w.step(k * 1e-3, 1e-3)
        out.append(w.get1("brake_torque"))
    w.close()
    return np.array(out)


@pytest.mark.parametrize("v", VERSIONS)
def test_actuator_lag_rate_and_limit(built_fmus, v):
    t = 1e-3 * np.arange(1, 301)
    lag = _torque_trace(built_fmus, v, 300, 4000.0, actuator_tau=0.05)
    np.testing.assert_allclose(lag, 4000.0 * (1.0 - np.exp(-t / 0.05)), rtol=1e-9)
    ramp = _torque_trace(built_fmus, v, 300, 4000.0, torque_rate_max=2e4)
    np.testing.assert_allclose(ramp, np.minimum(2e4 * t, 4000.0), rtol=1e-9)
    assert _torque_trace(built_fmus, v, 5, 4000.0, torque_max=1500.0).tolist() == [1500.0] * 5
    none = _torque_trace(built_fmus, v, 3, 4000.0)
    assert none.tolist() == [4000.0] * 3  # tau = 0, rate 0: the command is applied over the step
    # lag and rate together: the rate limit binds first, the lag later; never above the command
    both = _torque_trace(built_fmus, v, 300, 4000.0, actuator_tau=0.02, torque_rate_max=5e4)
    # each substep's change is the smaller of the two, so the trace lies under both pure traces (by induction:
    # the lag map is increasing) and still reaches the command
    lag2 = _torque_trace(built_fmus, v, 300, 4000.0, actuator_tau=0.02)
    assert np.all(both <= lag2 * (1 + 1e-12)) and np.all(both <= np.minimum(5e4 * t, 4000.0) * (1 + 1e-12))
    assert np.all(np.diff(both) <= 5e4 * 1e-3 * (1 + 1e-12)) and 0.999 * 4000.0 < both[-1] <= 4000.0
    assert np.any(both < lag2 * (1 - 1e-3))  # the rate limit did bind
    # release: the torque decays to 0, never below
    w = wheel(built_fmus, v, actuator_tau=0.01)
    w.set(brake_torque_cmd=3000.0)
    for k in range(100):
        w.step(k * 1e-3, 1e-3)
    w.set(brake_torque_cmd=0.0)
    for k in range(100, 300):
        w.step(k * 1e-3, 1e-3)
    assert 0.0 <= w.get1("brake_torque") < 3000.0 * math.exp(-0.19 / 0.01)
    w.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_sensors_quantise_and_add_seeded_noise(built_fmus, v):
    def trace(**params) -> np.ndarray:
        w = wheel(built_fmus, v, actuator_tau=0.05, **params)
        w.set(**friction_inputs(SURFACES["dry_asphalt"]), normal_force=5000.0, brake_torque_cmd=900.0)
        rows = []
        for k in range(400):
            w.set(v_ground=60.0 - 0.05 * k)
            rows.append(w.get("omega", "omega_meas", "brake_torque", "brake_torque_meas"))
            w.step(k * 1e-3, 1e-3)
        w.close()
        return np.array(rows)

    q = trace(omega_quantum=0.25, torque_quantum=10.0)
    assert np.all(np.abs(q[:, 1] - q[:, 0]) <= 0.125 + 1e-12) and np.all(np.abs(q[:, 3] - q[:, 2]) <= 5.0 + 1e-9)
    assert np.all(q[:, 1] / 0.25 == np.round(q[:, 1] / 0.25)) and np.all(q[:, 3] / 10 == np.round(q[:, 3] / 10))
    assert len(np.unique(q[:, 1])) > 5 and np.any(q[:, 1] != q[:, 0])
    clean = trace()
    assert np.array_equal(clean[:, 1], clean[:, 0]) and np.array_equal(clean[:, 3], clean[:, 2])
    a = trace(omega_noise_std=0.5, torque_noise_std=20.0, seed=3)
    b = trace(omega_noise_std=0.5, torque_noise_std=20.0, seed=3)
    c = trace(omega_noise_std=0.5, torque_noise_std=20.0, seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a[:, 1], c[:, 1])
    np.testing.assert_array_equal(a[:, 0], clean[:, 0])  # noise never feeds back into the physics
    for j, std in ((1, 0.5), (3, 20.0)):
        e = a[:, j] - a[:, j - 1]
        assert abs(e.mean()) < 4 * std / 20 and 0.8 * std < e.std() < 1.2 * std
    assert np.corrcoef(a[:, 1] - a[:, 0], a[:, 3] - a[:, 2])[0, 1] < 0.2  # independent draws


# ---------------------------------------------------------------------------------------------------------
# Interface, input checks, FMU state
# ---------------------------------------------------------------------------------------------------------

def test_interface_units_and_validation(built_fmus):
    rows = {r["name"]: r for r in variable_table("wheel")}
    for name in ("inertia", "radius", "omega0", "actuator_tau", "torque_rate_max", "torque_max", "omega_noise_std",
                 "omega_quantum", "torque_noise_std", "torque_quantum", "seed", "min_speed", "friction_model"):
        assert rows[name]["causality"] == "parameter", name
    for name in ("v_ground", "normal_force", "brake_torque_cmd", *FRICTION):
        assert rows[name]["causality"] == "input", name
    for name in OUTPUTS:
        assert rows[name]["causality"] == "output", name
    assert all(r["unit"] for r in rows.values() if r["type"] == "Float64")
    # the friction interface is quarter_car's, so the runway FMU drives either plant
    qc = {r["name"]: r for r in variable_table("quarter_car")}
    for name in ("friction_model", *FRICTION):
        assert {k: x for k, x in rows[name].items() if k != "vr"} == {k: x for k, x in qc[name].items() if k != "vr"}
    runway_outputs = {r["name"] for r in variable_table("runway") if r["causality"] == "output"}
    assert set(FRICTION) <= runway_outputs
    # the default wheel is the paper's (one definition: quarter_car's start values)
    assert (start_values("wheel")["inertia"], start_values("wheel")["radius"]) == (
        start_values("quarter_car")["inertia"], start_values("quarter_car")["radius"])
    for v in VERSIONS:
        assert validate_fmu(str(built_fmus[("wheel", v)])) == []


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("name, bad", [("v_ground", math.nan), ("v_ground", -1.0), ("normal_force", -5.0),
                                       ("normal_force", math.inf), ("brake_torque_cmd", math.nan),
                                       ("brake_torque_cmd", -1.0)])
def test_bad_inputs_are_refused_with_a_message(built_fmus, v, name, bad):
    w = wheel(built_fmus, v)
    w.set(v_ground=40.0, normal_force=1e4, **friction_inputs(SURFACES["dry_asphalt"]))
    w.step(0.0, 1e-3)
    with pytest.raises(FMICallException):
        w.set(**{name: bad})
    assert name in w.last_error(), w.messages
    assert math.isfinite(w.get1("omega"))  # getters still work after the refusal
    w.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_negative_friction_curve_is_refused(built_fmus, v):
    w = wheel(built_fmus, v)
    w.set(c1=0.1, c2=1.0, c3=5.0)  # mu(1) < 0
    with pytest.raises(FMICallException):
        w.get("mu")
    assert "c1, c2, c3" in w.last_error() and "mu(slip = 1)" in w.last_error()
    w.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_state_get_set_and_serialize_round_trip(built_fmus, v):
    params = dict(actuator_tau=0.03, torque_rate_max=3e4, omega_noise_std=0.2, torque_noise_std=15.0, seed=11,
                  omega_quantum=0.01)
    curve = SURFACES["wet_asphalt"]

    def fresh() -> Slave:
        w = wheel(built_fmus, v, **params)
        w.set(**friction_inputs(curve))
        return w

    def run(w: Slave, k0: int, n: int) -> list[list[float]]:
        set_, get = w.setter("v_ground", "normal_force", "brake_torque_cmd"), w.getter(*OUTPUTS)
        rows = []
        for k in range(k0, k0 + n):
            set_(list(_inputs(k, 1e-3)))
            w.step(k * 1e-3, 1e-3)
            rows.append(get())
        return rows

    w = fresh()
    run(w, 0, 200)
    state = w.fmu.getFMUState()
    blob = w.fmu.serializeFMUState(state)
    first = run(w, 200, 300)
    assert first != run(w, 500, 300)
    w.fmu.setFMUState(state)
    assert run(w, 200, 300) == first
    w.fmu.freeFMUState(state)
    w.close()
    other = fresh()
    restored = other.fmu.deserializeFMUState(blob)
    other.fmu.setFMUState(restored)
    assert run(other, 200, 300) == first  # another instance continues bit for bit
    other.fmu.freeFMUState(restored)
    other.close()
