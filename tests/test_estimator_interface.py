"""The estimator FMU as a drop-in for other people's braking simulations (issue 14), checked from outside.

normal_force input (connected / not connected), a continuous (sampled) brake torque, the status output and its enumeration, physical
plausibility checks that reveal wrong mass, radius and inertia within the first second of braking (on the
foreign aircraft plant of benchmarks/foreign_plant.py, written apart from optislip's plant and master),
wheel-lock hold, the one-time warning for communication steps longer than sample_period (also through
fmpy.simulate_fmu as documented), and rate-limited logging of changes of valid.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import re
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from optislip.common.vehicle import Vehicle
from optislip.estimator import inversion as inv

pytestmark = [pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler"), pytest.mark.slow]

ROOT = Path(__file__).resolve().parent.parent
VEH = Vehicle()
MG = VEH.mass * VEH.g
TS = 1e-3
FALLBACK = 0.1


def _foreign_plant():
    """benchmarks/foreign_plant.py, loaded once from its file (benchmarks/ is not a package)."""
    name = "optislip_bench_foreign_plant"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "foreign_plant.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # dataclasses resolve their annotations through sys.modules
        spec.loader.exec_module(mod)
    return sys.modules[name]


@pytest.fixture(scope="module")
def shipped_fmus() -> dict[int, Path]:
    from optislip.cosim.export import ensure_estimator_fmu

    return {v: ensure_estimator_fmu(fmi_version=v) for v in (2, 3)}


@pytest.fixture(scope="module")
def drivers(shipped_fmus, tmp_path_factory):
    """Opens an FmuDriver (tests/test_slip_estimator_fmu.py) on the shipped estimator."""
    from test_slip_estimator_fmu import FmuDriver, unzip

    dirs = {v: unzip(p, tmp_path_factory.mktemp(f"ship{v}")) for v, p in shipped_fmus.items()}

    def open_(version: int, params: dict | None = None):
        return FmuDriver(shipped_fmus[version], dirs[version], params)

    return open_


def braking_signals(n: int = 400, h: float = TS, lam0: float = 0.08):
    """Smooth plausible braking signals: v falling from 50 m/s, slip around lam0, mu ~ 0.5."""
    t = np.arange(n) * h
    v = 50.0 - 5.0 * t
    lam = lam0 + 0.03 * np.sin(2 * np.pi * 3.0 * t)
    w = v * (1.0 - lam) / VEH.radius
    tw = 0.5 * VEH.radius * MG + 300.0 * np.cos(2 * np.pi * 2.0 * t)
    return t, v, w, tw


# ---------------------------------------------------------------------------------------- normal_force


@pytest.mark.parametrize("version", [2, 3])
def test_normal_force_not_connected_is_mass_g_and_connected_load_scales_mu(drivers, version):
    from optislip.estimator.streaming import MLPEstimator
    from optislip.models import DEFAULT_MODEL

    t, v, w, tw = braking_signals()
    runs = {}
    for name, fn in {"unset": None, "zero": np.zeros_like(t), "mg": np.full_like(t, MG),
                     "varying": MG * (0.75 + 0.2 * np.cos(2 * np.pi * 1.5 * t))}.items():
        d = drivers(version)
        runs[name] = d.run(t, v, w, tw, fn)
        d.close()
    for name in ("zero", "mg"):  # 0 = not connected = the static load mass * g, bit for bit
        for key in ("slip_opt_hat", "mu_meas", "valid", "status"):
            np.testing.assert_array_equal(runs[name][key], runs["unset"][key])
    fn = MG * (0.75 + 0.2 * np.cos(2 * np.pi * 1.5 * t))
    a, b = runs["unset"], runs["varying"]
    pair = np.arange(t.size) >= 1  # the first sample only starts the inversion
    np.testing.assert_allclose(b["mu_meas"][pair] * fn[pair], a["mu_meas"][pair] * MG, rtol=1e-12)
    assert np.all(b["valid"][60:]) and np.all(b["status"][60:] == inv.STATUS_ESTIMATING)
    # the Python reference does the same
    py = MLPEstimator(DEFAULT_MODEL).run_signals(t, v, w, tw, fn)
    np.testing.assert_allclose(b["mu_meas"], py["mu_meas"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b["status"], py["status"])
    np.testing.assert_array_equal(b["valid"], py["valid"])
    assert np.abs(b["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0])
def test_unusable_normal_force_is_refused_naming_it(drivers, bad):
    t, v, w, tw = braking_signals(200)
    fn = np.full_like(t, MG)
    fn[150] = bad
    d = drivers(2)
    out = d.run(t, v, w, tw, fn)
    d.close()
    assert out["valid"][149] and not out["valid"][150]
    assert out["status"][150] == inv.STATUS_INPUT_NOT_USABLE and out["slip_opt_hat"][150] == FALLBACK
    assert np.all(np.isfinite(out["mu_meas"])) and np.all(np.isfinite(out["slip_opt_hat"]))
    warnings = [m for st, m in d.messages if st == 1]
    assert any("normal_force" in m and "not usable" in m for m in warnings), warnings
    assert out["status"][153] == inv.STATUS_ESTIMATING  # recovers: restart, then pairs again


def test_rls_estimator_takes_normal_force_and_reports_status(built_fmus, tmp_path):
    from test_slip_estimator_fmu import FmuDriver, unzip

    fmu = built_fmus[("rls_estimator", 2)]
    t, v, w, tw = braking_signals(200)
    fn = np.full_like(t, 0.6 * MG)
    res = {}
    for name, f in (("unset", None), ("fn", fn)):
        d = FmuDriver(fmu, unzip(fmu, tmp_path / name))
        res[name] = d.run(t, v, w, tw, f)
        d.close()
    np.testing.assert_allclose(res["fn"]["mu_meas"][1:] * 0.6, res["unset"]["mu_meas"][1:], rtol=1e-12)
    assert np.all(res["fn"]["status"] == inv.STATUS_ESTIMATING) and res["fn"]["valid"].all()


# ---------------------------------------------------------------------------------------- brake_torque_continuous


def ramp_torque_signals(n: int = 300, h: float = TS, mu0: float = 0.45):
    """A torque that is a straight line in time (an actuator's state, sampled) and the wheel speed that the wheel
    equation J domega/dt = r N mu0 - Tb gives for it: exact pairs have mu = mu0 at every sample."""
    t = np.arange(n) * h
    v = 50.0 - 5.0 * t
    t0, t1 = VEH.radius * MG * mu0 + 7.0, 200.0        # N m (about the torque that holds the slip), N m / s
    tb = t0 + t1 * t
    w = v[0] * 0.92 / VEH.radius + (VEH.radius * MG * mu0 * t - t0 * t - 0.5 * t1 * t * t) / VEH.inertia
    return t, v, w, tb, mu0, t1


def run_torque_after_read(d, t, v, w, tb):
    """The documented call order: set v and omega, read, set brake_torque, doStep."""
    out = {"mu_meas": np.empty(t.size), "slip_opt_hat": np.empty(t.size), "status": np.empty(t.size, int)}
    for k in range(t.size):
        d.set(v_meas=float(v[k]), omega_meas=float(w[k]))
        hat, _, mu, _, _ = d.outputs()
        out["mu_meas"][k], out["slip_opt_hat"][k], out["status"][k] = mu, hat, d.status()
        d.set(brake_torque=float(tb[k]))
        if k + 1 < t.size:
            d.step(float(t[k]), float(t[k + 1] - t[k]))
    return out


@pytest.mark.parametrize("version", [2, 3])
def test_continuous_brake_torque_is_a_line_between_points_and_gives_exact_pairs(drivers, version):
    from optislip.estimator.streaming import MLPEstimator
    from optislip.models import DEFAULT_MODEL

    t, v, w, tb, mu0, t1 = ramp_torque_signals()
    cont = drivers(version, {"brake_torque_continuous": True})
    a = run_torque_after_read(cont, t, v, w, tb)
    cont.close()
    held = drivers(version)
    b = run_torque_after_read(held, t, v, w, tb)
    held.close()
    late = np.arange(t.size) >= 3
    # the straight line is exact for a torque that changes linearly; a held torque is T1 h / 2 short in every pair
    np.testing.assert_allclose(a["mu_meas"][late], mu0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b["mu_meas"][late], mu0 - t1 * TS / 2 / (VEH.radius * MG), rtol=0, atol=1e-9)
    # a point's sample is taken in its doStep: its pair is read at the next point, whatever the call order
    both = drivers(version, {"brake_torque_continuous": True})
    c = both.run(t, v, w, tb)   # brake_torque set with v and omega, before reading
    both.close()
    for key in ("mu_meas", "slip_opt_hat", "status"):
        np.testing.assert_array_equal(a[key], c[key])
    # the Python reference does the same
    py = MLPEstimator(DEFAULT_MODEL, brake_torque_continuous=True).run_signals(t, v, w, tb)
    np.testing.assert_allclose(c["mu_meas"], py["mu_meas"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(c["status"], py["status"])
    assert np.abs(c["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5
    with pytest.raises(ValueError, match="brake_torque_continuous"):
        MLPEstimator(DEFAULT_MODEL, brake_torque_continuous="yes")


def test_continuous_brake_torque_drops_an_unusable_torque_and_recovers(drivers):
    t, v, w, tb, mu0, _ = ramp_torque_signals(200)
    tb = tb.copy()
    tb[120] = math.nan
    d = drivers(2, {"brake_torque_continuous": True})
    out = d.run(t, v, w, tb)
    d.close()
    assert np.all(np.isfinite(out["mu_meas"])) and np.all(np.isfinite(out["slip_opt_hat"]))
    assert out["status"][121] == inv.STATUS_INPUT_NOT_USABLE and out["slip_opt_hat"][121] == FALLBACK
    assert any("not usable" in m for st, m in d.messages if st == 1)
    # the line restarts at the next usable torque: exact pairs again two points later
    np.testing.assert_allclose(out["mu_meas"][124:], mu0, rtol=0, atol=1e-9)
    assert out["status"][-1] in (inv.STATUS_ESTIMATING, inv.STATUS_FILLING)


def test_rls_estimator_takes_a_continuous_brake_torque(built_fmus, tmp_path):
    from test_slip_estimator_fmu import FmuDriver, unzip

    fmu = built_fmus[("rls_estimator", 3)]
    t, v, w, tb, mu0, _ = ramp_torque_signals(200)
    d = FmuDriver(fmu, unzip(fmu, tmp_path / "rls"), {"brake_torque_continuous": True})
    out = d.run(t, v, w, tb)
    d.close()
    np.testing.assert_allclose(out["mu_meas"][3:], mu0, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------- wrong parameters


def aircraft_case(fp):
    """A 13.5 t main-gear wheel on a wet runway (lambda* ~ 0.12), load 0.55-0.85 of static, 30 ms actuator."""
    return fp.GearCase(name="a320ish", load_t=13.5, radius=0.5, inertia=30.0,
                       segments=((0.0, fp.surface_with_peak(0.12, 0.6)),), load_profile=(0.7, 0.15, 0.5),
                       actuator_tau=0.03, torque_rate=5e5, omega_noise=0.03, omega_quantum=0.01, v0=60.0, seed=5)


WRONG = {
    "mass 1600 kg (car default) on 13.5 t": ({"mass": 1600.0}, False, inv.STATUS_IMPLAUSIBLE_FRICTION),
    "all car defaults": ({"mass": 1600.0, "inertia": 0.45, "radius": 0.3}, False, None),
    "radius +10 %": ({"radius": 0.55}, True, inv.STATUS_SLIP_INCONSISTENT),
    "radius -10 %": ({"radius": 0.45}, True, inv.STATUS_SLIP_INCONSISTENT),
    "inertia x10": ({"inertia": 300.0}, True, inv.STATUS_IMPLAUSIBLE_FRICTION),
}


@pytest.fixture(scope="module")
def fmi2_estimators(shipped_fmus, built_fmus) -> dict[str, Path]:
    """The FMI 2 estimator FMUs: the shipped MLP and the RLS baseline (the same plausibility checks)."""
    return {"mlp": shipped_fmus[2], "rls": built_fmus[("rls_estimator", 2)]}


@pytest.mark.parametrize("estimator", ["mlp", "rls"])
@pytest.mark.parametrize("what", list(WRONG))
def test_wrong_parameter_is_reported_within_one_second_and_output_falls_back(fmi2_estimators, estimator, what):
    fp = _foreign_plant()
    params, connect, expected = WRONG[what]
    out = fp.run_case(aircraft_case(fp), fmi2_estimators[estimator], estimator_params=params,
                      connect_normal_force=connect, t_max=fp.FREE_ROLL + 1.0)
    assert out.first_fault_after_braking is not None and out.first_fault_after_braking <= 1.0
    statuses = set(out.status[out.t >= fp.FREE_ROLL + 0.5].tolist())
    if expected is not None:
        assert statuses == {expected}, statuses  # latched: one reason for the rest of the run
    else:
        assert statuses <= {inv.STATUS_IMPLAUSIBLE_FRICTION, inv.STATUS_SLIP_INCONSISTENT}, statuses
    late = out.t >= fp.FREE_ROLL + 0.5
    assert np.all(out.slip_opt_hat[late] == FALLBACK)
    assert any("persist" in m and "until reset" in m for m in out.messages), out.messages
    # rate limit: a handful of messages, never one per step
    assert len(out.messages) <= 10, out.messages


@pytest.mark.parametrize("estimator", ["mlp", "rls"])
@pytest.mark.parametrize("connect", [True, False])
def test_right_parameters_raise_no_fault_on_the_foreign_plant(fmi2_estimators, estimator, connect):
    fp = _foreign_plant()
    out = fp.run_case(aircraft_case(fp), fmi2_estimators[estimator], connect_normal_force=connect,
                      t_max=fp.FREE_ROLL + 2.0)
    assert out.first_fault_after_braking is None, out.status_counts
    assert out.valid_fraction > 0.95
    assert not any("persist" in m for m in out.messages)


def test_classify_pair_judges_the_medians_of_the_latest_ten_pairs():
    earlier = [(0.1, 0.5)] * 20
    assert inv.classify_pair(0.1, 1.5, 0.5) == inv.STATUS_IMPLAUSIBLE_FRICTION      # one pair alone
    assert inv.classify_pair(0.1, 9.0, 0.5, earlier) == inv.STATUS_ESTIMATING        # one glitch: median 0.5
    bad = [(0.1, 2.0)] * 5
    assert inv.classify_pair(0.1, 2.0, 0.5, earlier + bad) == inv.STATUS_IMPLAUSIBLE_FRICTION  # 6 of 10
    assert inv.classify_pair(0.1, 0.5, 0.5, earlier + bad) == inv.STATUS_ESTIMATING  # 5 of 10: median 1.25
    assert inv.classify_pair(0.99, 0.5, 0.5, earlier) == inv.STATUS_WHEEL_LOCKED     # the lock: on the pair
    # only the latest PLAUSIBILITY_PAIRS - 1 count: older pairs far out do not
    assert inv.classify_pair(0.1, 0.5, 0.5, [(0.1, 50.0)] * 9 + earlier) == inv.STATUS_ESTIMATING
    assert inv.classify_pair(-0.2, 0.5, 0.5, earlier) == inv.STATUS_ESTIMATING       # one slip glitch
    assert inv.classify_pair(-0.2, 0.5, 0.5, [(-0.2, 0.5)] * 9) == inv.STATUS_SLIP_INCONSISTENT
    assert inv.PLAUSIBILITY_PAIRS == 10


@pytest.mark.parametrize("version", [2, 3])
def test_a_noisy_encoder_does_not_make_single_pairs_implausible(drivers, version):
    """Wheel-speed noise enters a pair's mu as J times its difference over one sample: single pairs cross
    MU_MAX now and then. The FMU judges the means over 10 pairs (which telescope), as its Python reference."""
    from optislip.estimator.streaming import MLPEstimator
    from optislip.models import DEFAULT_MODEL

    t, v, w, tw = braking_signals(1500)
    w = w + np.random.default_rng(7).normal(0.0, 3.0, w.size)
    d = drivers(version)
    out = d.run(t, v, w, tw)
    d.close()
    py = MLPEstimator(DEFAULT_MODEL).run_signals(t, v, w, tw)
    np.testing.assert_array_equal(out["status"], py["status"])
    assert np.abs(out["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5
    assert np.count_nonzero(out["mu_meas"] > inv.MU_MAX) >= 5          # single pairs beyond any tyre
    assert inv.STATUS_IMPLAUSIBLE_FRICTION not in set(out["status"].tolist())
    assert out["valid"][100:].all()


# ---------------------------------------------------------------------------------------- wheel lock


@pytest.mark.parametrize("version", [2, 3])
def test_locked_wheel_holds_the_last_estimate(drivers, version):
    from optislip.estimator.streaming import MLPEstimator
    from optislip.models import DEFAULT_MODEL

    t, v, w, tw = braking_signals(400)
    w = w.copy()
    w[200:300] = 0.0   # locked: every pair would be (1, Tw / (r M g)) whatever the surface
    tw = tw.copy()
    d = drivers(version)
    out = d.run(t, v, w, tw)
    d.close()
    assert out["valid"][199] and out["status"][199] == inv.STATUS_ESTIMATING
    held = out["slip_opt_hat"][199]
    # 200: the drop of omega gives a huge negative J domega/dt (implausible), then lock from 201 on
    assert np.all(out["status"][201:300] == inv.STATUS_WHEEL_LOCKED)
    assert not out["valid"][201:300].any() and np.all(out["slip_opt_hat"][201:300] == held)
    assert np.all(out["window_fill"][201:300] == out["window_fill"][200])  # locked pairs are not entered
    py = MLPEstimator(DEFAULT_MODEL).run_signals(t, v, w, tw)
    np.testing.assert_array_equal(out["status"], py["status"])
    np.testing.assert_array_equal(out["valid"], py["valid"])
    assert np.abs(out["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5


@pytest.mark.parametrize("version", [2, 3])
def test_a_lock_and_its_release_latch_no_fault(drivers, version):
    """Into and out of a lock omega jumps: one pair with a huge J domega/dt each way. Judged on medians neither
    counts as implausible, so the estimate is valid again right after the release (no latched 'parameter fault')."""
    from optislip.estimator.streaming import MLPEstimator
    from optislip.models import DEFAULT_MODEL

    t, v, w, tw = braking_signals(600)
    w = w.copy()
    w[200:300] = 0.0
    d = drivers(version)
    out = d.run(t, v, w, tw)
    d.close()
    assert np.all(out["status"][201:300] == inv.STATUS_WHEEL_LOCKED)
    after = out["status"][301:]
    assert set(after.tolist()) <= {inv.STATUS_ESTIMATING, inv.STATUS_HELD_STATIC}, set(after.tolist())
    assert out["valid"][301:].all()
    assert not any("persist" in m for _, m in d.messages)
    py = MLPEstimator(DEFAULT_MODEL).run_signals(t, v, w, tw)
    np.testing.assert_array_equal(out["status"], py["status"])
    assert np.abs(out["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5


@pytest.mark.parametrize("version", [2, 3])
def test_a_window_without_new_information_holds_the_last_estimate(drivers, version):
    """Open loop at a constant torque the slip settles and the window stops moving: with hold_slip_spread the
    last estimate is held (valid, status 8) instead of whatever the window-slope features make of float
    round-off; it estimates again as soon as the slip moves. 0 (the parameter's start value) never holds."""
    from optislip.estimator.streaming import MLPEstimator
    from optislip.models import DEFAULT_MODEL

    t, v, w, tw = braking_signals(600)
    lam = np.where(t < 0.25, 0.08 + 0.03 * np.sin(2 * np.pi * 3.0 * t), 0.08 + 0.03 * np.sin(2 * np.pi * 0.75))
    lam = np.where(t >= 0.45, lam + 0.02 * (t - 0.45), lam)          # moves again
    w = v * (1.0 - lam) / VEH.radius
    spread = 1e-4
    outs = {}
    for hold in (0.0, spread):
        d = drivers(version, {"hold_slip_spread": hold})
        outs[hold] = d.run(t, v, w, tw)
        d.close()
        py = MLPEstimator(DEFAULT_MODEL, hold_slip_spread=hold).run_signals(t, v, w, tw)
        np.testing.assert_array_equal(outs[hold]["status"], py["status"])
        np.testing.assert_array_equal(outs[hold]["valid"], py["valid"])
        assert np.abs(outs[hold]["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5
    assert inv.STATUS_HELD_STATIC not in set(outs[0.0]["status"].tolist())
    held = outs[spread]
    k = np.flatnonzero(held["status"] == inv.STATUS_HELD_STATIC)
    assert k.size > 0 and held["valid"][k].all()
    # held from the first full window inside the spread until the slip moves on again
    assert t[k[0]] > 0.25 and t[k[-1]] < 0.55
    np.testing.assert_array_equal(held["slip_opt_hat"][k], held["slip_opt_hat"][k[0] - 1])
    assert held["status"][-1] == inv.STATUS_ESTIMATING


@pytest.mark.parametrize("version", [2, 3])
def test_output_low_pass_is_a_first_order_filter_of_the_network_estimates(drivers, version):
    """output_tau: each new estimate is last + h / (tau + h) (network - last), from the first estimate on; the
    same run without it gives the network's own values, so the filter is checked against its recursion. The
    Python reference does the same, and the default is the FMU's start value (5 ms)."""
    from optislip.estimator.streaming import MLPEstimator
    from optislip.fmu_sources import start_values
    from optislip.models import DEFAULT_MODEL

    t, v, w, tw = braking_signals(300)
    w = w + np.random.default_rng(4).normal(0.0, 0.02, w.size)   # a noisy wheel speed: a jittery estimate
    raw = drivers(version, {"output_tau": 0.0, "hold_slip_spread": 0.0})
    a = raw.run(t, v, w, tw)
    raw.close()
    tau = 0.004
    filt = drivers(version, {"output_tau": tau, "hold_slip_spread": 0.0})
    b = filt.run(t, v, w, tw)
    filt.close()
    est = np.flatnonzero(b["valid"])
    k0 = est[0]
    expect = [a["slip_opt_hat"][k0]]
    for k in est[1:]:
        expect.append(expect[-1] + TS / (tau + TS) * (a["slip_opt_hat"][k] - expect[-1]))
    np.testing.assert_allclose(b["slip_opt_hat"][est], expect, rtol=0, atol=1e-12)
    assert np.std(np.diff(b["slip_opt_hat"][est])) < 0.5 * np.std(np.diff(a["slip_opt_hat"][est]))
    py = MLPEstimator(DEFAULT_MODEL, output_tau=tau, hold_slip_spread=0.0).run_signals(t, v, w, tw)
    assert np.abs(py["slip_opt_hat"] - b["slip_opt_hat"]).max() <= 1e-5
    assert dict(start_values("slip_estimator"))["output_tau"] == 0.005
    assert MLPEstimator(DEFAULT_MODEL).output_tau == 0.005


# ---------------------------------------------------------------------------------------- the RLS baseline


@pytest.fixture(scope="module")
def rls_driver(built_fmus, tmp_path_factory):
    """Opens an FmuDriver on the rls_estimator FMU (FMI 2 or 3)."""
    from test_slip_estimator_fmu import FmuDriver, unzip

    dirs = {v: unzip(built_fmus[("rls_estimator", v)], tmp_path_factory.mktemp(f"rls{v}")) for v in (2, 3)}

    def open_(version: int, params: dict | None = None):
        return FmuDriver(built_fmus[("rls_estimator", version)], dirs[version], params)

    return open_


@pytest.mark.parametrize("version", [2, 3])
def test_rls_locked_wheel_holds_the_estimate_without_updates(rls_driver, version):
    from optislip.estimator.rls import RLSEstimator

    t, v, w, tw = braking_signals(600)
    w = w.copy()
    w[200:300] = 0.0   # locked: every pair would be (1, Tw / (r M g)) whatever the surface
    d = rls_driver(version)
    out = d.run(t, v, w, tw)
    d.close()
    assert out["valid"][199] and out["status"][199] == inv.STATUS_ESTIMATING
    assert np.all(out["status"][201:300] == inv.STATUS_WHEEL_LOCKED) and not out["valid"][201:300].any()
    assert np.all(out["window_fill"][201:300] == out["window_fill"][200])   # no RLS update on a locked pair
    assert np.all(out["slip_opt_hat"][201:300] == out["slip_opt_hat"][200])
    # into and out of the lock omega jumps: one huge J domega/dt each way, which the medians absorb
    assert out["valid"][301:].all() and not any("persist" in m for _, m in d.messages)
    assert out["window_fill"][-1] > out["window_fill"][300]                  # it estimates again
    py = RLSEstimator().run_signals(t, v, w, tw)
    for name in ("status", "valid", "window_fill"):
        np.testing.assert_array_equal(out[name], py[name], err_msg=name)
    assert np.abs(out["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-9


@pytest.mark.parametrize("version", [2, 3])
def test_rls_implausible_pairs_block_and_latch_as_the_python_reference(rls_driver, version):
    """A friction 10x too high from sample 150 on (a mass 10x too small): invalid at once (no RLS update from those
    pairs), latched after 5 bad pairs, the output at the fallback until reset; C and Python agree sample by
    sample. A single glitch earlier (one huge mu) neither blocks nor latches."""
    from optislip.estimator.rls import RLSEstimator

    t, v, w, tw = braking_signals(400)
    tw = tw.copy()
    tw[60] *= 40.0
    tw[150:] *= 10.0
    d = rls_driver(version)
    out = d.run(t, v, w, tw)
    d.close()
    assert out["valid"][55:150].all()
    bad = np.flatnonzero(out["status"] == inv.STATUS_IMPLAUSIBLE_FRICTION)
    assert bad.size and 150 <= bad[0] <= 160 and np.all(out["status"][bad[0]:] == inv.STATUS_IMPLAUSIBLE_FRICTION)
    assert not out["valid"][bad[0]:].any() and np.all(out["slip_opt_hat"][bad[0]:] == FALLBACK)
    updates = out["window_fill"]
    assert updates[-1] - updates[bad[0]] <= 1      # implausible pairs do not update the fit
    assert sum("persist" in m for _, m in d.messages) == 1
    py = RLSEstimator().run_signals(t, v, w, tw)
    for name in ("status", "valid", "window_fill"):
        np.testing.assert_array_equal(out[name], py[name], err_msg=name)
    assert np.abs(out["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-9


# ---------------------------------------------------------------------------------------- step length


@pytest.mark.parametrize("h, warned", [(TS, False), (2 * TS, True), (0.5 * TS, False)])
def test_step_longer_than_sample_period_warns_once(drivers, h, warned):
    t, v, w, tw = braking_signals(int(round(0.4 / h)), h)
    d = drivers(2)
    out = d.run(t, v, w, tw)
    d.close()
    msgs = [m for st, m in d.messages if "longer than sample_period" in m]
    assert len(msgs) == (1 if warned else 0), msgs
    ok = out["valid"]
    assert ok[-1]
    assert np.all(out["status"][ok] == (inv.STATUS_STEP_TOO_LONG if warned else inv.STATUS_ESTIMATING))


def test_fmpy_simulate_fmu_documented_call_steps_at_the_sample_period(shipped_fmus):
    """fmpy doubles its default output interval until <= 1000 points (64 ms for the 60 s default
    experiment): the documented call passes output_interval = sample_period."""
    from fmpy import simulate_fmu

    tt = np.linspace(0.0, 2.0, 201)
    lam = 0.08
    sig = np.zeros(tt.size, dtype=[("time", float), ("v_meas", float), ("omega_meas", float), ("brake_torque", float)])
    sig["time"] = tt
    sig["v_meas"] = 40.0 - 5.0 * tt
    sig["omega_meas"] = sig["v_meas"] * (1.0 - lam) / VEH.radius
    sig["brake_torque"] = 0.5 * VEH.radius * MG
    good = simulate_fmu(str(shipped_fmus[2]), stop_time=2.0, input=sig, output=["status", "valid"],
                        output_interval=1e-3)
    default = simulate_fmu(str(shipped_fmus[2]), stop_time=2.0, input=sig, output=["status", "valid"])
    assert good["valid"][-1] and inv.STATUS_STEP_TOO_LONG not in set(good["status"].tolist())
    assert default["valid"][-1] and default["status"][-1] == inv.STATUS_STEP_TOO_LONG


# ---------------------------------------------------------------------------------------- logging, docs


def test_changes_of_valid_are_logged_rate_limited(drivers):
    t, v, w, tw = braking_signals(2000)
    v = v.copy()
    v[100::40] = math.nan   # valid drops and comes back every 40 ms for 2 s (~100 changes)
    d = drivers(2)
    out = d.run(t, v, w, tw)
    d.close()
    changes = int(np.count_nonzero(np.diff(out["valid"].astype(int))))
    assert changes > 80
    logged = [m for st, m in d.messages if ": valid = " in m]
    assert 2 <= len(logged) <= 2.0 / inv.STATUS_LOG_INTERVAL + 1, logged
    assert any("not logged" in m for m in logged)


def test_status_enumeration_call_order_and_network_documented(shipped_fmus):
    from fmpy import read_model_description

    md = read_model_description(str(shipped_fmus[2]))
    var = {v.name: v for v in md.modelVariables}
    assert var["status"].causality == "output" and var["status"].type == "Integer"
    assert var["normal_force"].causality == "input" and float(var["normal_force"].start) == 0.0
    for code in range(8):
        assert f"{code} " in var["status"].description
    with zipfile.ZipFile(shipped_fmus[2]) as z:
        html = z.read("documentation/index.html").decode()
    for text in inv.STATUS_TEXT.values():
        assert text.split(":")[0] in html
    for phrase in ("normal_force", "output_interval", "doStep", "256", "128"):
        assert phrase in html, phrase
    assert "[250, 250]" not in html


def test_noise_realisations_redraw_only_the_wheel_speed_noise():
    fp = _foreign_plant()
    case = fp.random_case(np.random.default_rng(14), 0)
    assert fp.noise_realisation(case, 0) is case
    drawn = [fp.noise_realisation(case, r) for r in (1, 2)]
    assert drawn[0] == fp.noise_realisation(case, 1)  # reproducible
    assert len({case.seed, drawn[0].seed, drawn[1].seed}) == 3
    for d in drawn:
        assert dataclasses.replace(d, seed=case.seed) == case
    with pytest.raises(ValueError, match="r = -1"):
        fp.noise_realisation(case, -1)
    # another draw of the noise is another run of the same wheel: the distance moves, but only a little
    a, b = (fp.run_case(c, None, t_max=fp.FREE_ROLL + 1.0) for c in (case, drawn[0]))
    assert a.distance != b.distance and abs(a.distance / b.distance - 1) < 0.01


def test_bench_prints_the_mean_and_range_over_noise_realisations(shipped_fmus, capsys):
    fp = _foreign_plant()
    argv = ["--cases", "1", "--realisations", "2", "--no-libcosim", "--fmu", str(shipped_fmus[2])]
    assert fp.main(argv) == 0
    out = capsys.readouterr().out
    assert fp.main(argv + ["--jobs", "2"]) == 0
    assert capsys.readouterr().out == out  # the same table from worker processes
    row = next(line for line in out.splitlines() if line.startswith("case0"))
    assert len(re.findall(r"[+-]\d+\.\d\d%\([+-]\d+\.\d\d\.\.[+-]\d+\.\d\d\)", row)) == 4, row
    assert "first draw max" in out and "mean of 2 draws max" in out
    assert out.count("target (") == 2


def test_bench_sets_estimator_parameters_and_refuses_bad_ones(shipped_fmus, capsys):
    """``--set NAME=VALUE`` reaches the FMU of every run with the estimate (here: a lower output clamp shows in the
    fixed-point map); a name that is no parameter, one the bench sets from the wheel, or a bad value is refused
    before any run, naming the text and what was expected."""
    fp = _foreign_plant()
    fmu = shipped_fmus[2]
    settings, problems = fp.parse_settings(["tracking_tau=0.4", "peak_tracking=true"], fmu)
    assert settings == {"tracking_tau": 0.4, "peak_tracking": True} and problems == []
    _, problems = fp.parse_settings(["tau=0.4", "mass=1600", "tracking_tau=fast", "peak_tracking=1", "x"], fmu)
    assert len(problems) == 5
    assert "'tau' is not a parameter" in problems[0] and "tracking_tau" in problems[0]
    assert "'mass' is not a parameter the bench leaves to you" in problems[1]
    assert "expected a finite number for tracking_tau" in problems[2]
    assert "peak_tracking is a Boolean: expected true or false" in problems[3]
    assert "expected NAME=VALUE" in problems[4]
    with pytest.raises(SystemExit):
        fp.main(["--fmu", str(fmu), "--set", "tracking_tau=nan"])
    assert "--set 'tracking_tau=nan': expected a finite number" in capsys.readouterr().err
    argv = ["--fixed-point", "--cases", "1", "--fmu", str(fmu)]
    assert fp.main(argv) == 0
    plain = capsys.readouterr().out
    assert fp.main(argv + ["--set", "slip_opt_max=0.05"]) == 0
    clamped = capsys.readouterr().out
    assert "slip_opt_max 0.05" in clamped.splitlines()[0]
    row = next(line for line in clamped.splitlines() if line.startswith("case0"))
    lam_star = float(row.split()[1])
    assert all(float(m) <= 0.05 / lam_star + 0.01 for m in re.findall(r"->(\d+\.\d+)", row)), row
    assert row != next(line for line in plain.splitlines() if line.startswith("case0"))


def test_bench_stops_its_workers_when_a_run_raises(tmp_path, capsys):
    import multiprocessing

    fp = _foreign_plant()
    broken = tmp_path / "broken.fmu"
    broken.write_bytes(b"not a zip archive")
    with pytest.raises(zipfile.BadZipFile):
        fp.main(["--cases", "2", "--no-libcosim", "--fmu", str(broken), "--jobs", "2"])
    assert multiprocessing.active_children() == []  # the pool was terminated, not left running
    with pytest.raises(SystemExit):
        fp.main(["--fmu", str(tmp_path / "missing.fmu")])
    assert "missing.fmu: no such file" in capsys.readouterr().err
