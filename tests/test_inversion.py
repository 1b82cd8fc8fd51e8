"""Model inversion: recovery of (lambda, mu) from simulated signals, the sampling schedule, torque
averaging, the derivative filter, bad input."""

import logging
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from optislip.common.friction import SURFACES
from optislip.estimator.inversion import ModelInversion, invert_signals
from optislip.common.vehicle import Vehicle
from optislip.estimator.reference import simulate_reference

RMG = 0.3 * 1600.0 * 9.81


@pytest.mark.parametrize("surface,controller,torque", [("dry_asphalt", "smc", 11000.0), ("wet_asphalt", "smc", 11000.0),
                                                       ("wet_asphalt", "none", 3000.0), ("snow", "pi", 11000.0)])
def test_recovers_lambda_and_mu_from_noise_free_simulation(surface, controller, torque):
    s = SURFACES[surface]
    o = simulate_reference(s, controller=controller, brake_request=torque, v0=30.0,
                           t_max=0.8)
    p = invert_signals(o["t"], o["v"], o["omega"], o["brake_torque"])
    k = np.round(p["t"] / 1e-3).astype(int)
    assert len(k) == len(o["t"]) - 1           # every point but the first (which initialises) gives a pair
    np.testing.assert_allclose(p["lam"], o["slip"][k], rtol=0, atol=1e-12)
    late = p["t"] > 0.05                        # after the initial wheel transient
    # tolerance: mu of the plant at the sample vs the inverted mean over the last 1 ms
    assert np.max(np.abs(p["mu"][late] - o["mu"][k][late])) < 1e-3
    np.testing.assert_allclose(p["torque_mean"], o["brake_torque"][k - 1], rtol=1e-12)


def test_recovery_at_fine_step_holds_through_the_transient():
    o = simulate_reference(SURFACES["dry_asphalt"], controller="smc", v0=30.0, step=1e-4,
                           t_max=0.3)
    p = invert_signals(o["t"], o["v"], o["omega"], o["brake_torque"], sample_period=1e-4)
    k = np.round(p["t"] / 1e-4).astype(int)
    assert np.max(np.abs(p["mu"] - o["mu"][k])) < 1e-3


def test_schedule_anchored_first_point_at_or_after_each_instant():
    inv = ModelInversion(sample_period=1.5e-3, min_speed=0.0)
    taken = []
    for k in range(10):
        t = k * 1e-3
        if inv.communication_point(t, 10.0, 10.0 / 0.3) is not None:
            taken.append(k)
        inv.do_step(1e-3, 100.0)
    assert taken == [0, 2, 3, 5, 6, 8, 9]      # instants 0, 1.5, 3, 4.5, 6, 7.5, 9 ms
    inv = ModelInversion(sample_period=1e-3)
    taken = [k for k in range(6) if inv.communication_point(k * 2.5e-3, 10.0, 30.0) is not None]
    assert taken == list(range(6))             # slower master: one sample per point, no catch-up


def test_torque_is_averaged_over_the_sample_interval():
    # omega constant: mu = mean torque / (r M g); two 1 ms steps per 2 ms sample
    inv = ModelInversion(sample_period=2e-3, min_speed=0.0)
    torques = [1000.0, 3000.0, 500.0, 1500.0, 2000.0, 2000.0]
    out = []
    for k in range(7):
        s = inv.communication_point(k * 1e-3, 20.0, 60.0)
        if s is not None:
            out.append(s)
        if k < len(torques):
            inv.do_step(1e-3, torques[k])
    assert [s.kind for s in out] == ["first", "pair", "pair", "pair"]
    np.testing.assert_allclose([s.mu for s in out[1:]], np.array([2000.0, 1000.0, 2000.0]) / RMG, rtol=1e-12)
    assert all(math.isclose(s.lam, 0.1, rel_tol=1e-12) for s in out)


def test_derivative_filter_matches_iir():
    tau, ts = 0.01, 1e-3
    rng = np.random.default_rng(3)
    omega = 100.0 + np.cumsum(rng.normal(0, 0.05, 200))
    inv = ModelInversion(sample_period=ts, min_speed=0.0, derivative_tau=tau)
    d = [inv.push(k * ts, 40.0, float(w), 0.0).omega_dot for k, w in enumerate(omega)][1:]
    raw = np.diff(omega) / ts
    a = ts / (tau + ts)
    # independent: y[n] = a x[n] + (1 - a) y[n-1], started at y[0] = x[0]
    expected = np.concatenate([[raw[0]], lfilter([a], [1.0, -(1.0 - a)], raw[1:], zi=[(1 - a) * raw[0]])[0]])
    np.testing.assert_allclose(d, expected, rtol=1e-10, atol=1e-9)
    inv0 = ModelInversion(min_speed=0.0)
    d0 = [inv0.push(k * ts, 40.0, float(w), 0.0).omega_dot for k, w in enumerate(omega)][1:]
    np.testing.assert_allclose(d0, raw, rtol=1e-12)


def test_speed_floor_and_invalid_inputs(caplog):
    inv = ModelInversion(min_speed=3.0)
    assert inv.push(0.000, 10.0, 30.0, 100.0).kind == "first"
    assert inv.push(0.001, 10.0, 30.0, 100.0).kind == "pair"
    with caplog.at_level(logging.WARNING, logger="estimator.inversion"):
        for bad in ((float("nan"), 30.0, 100.0), (10.0, -1.0, 100.0), (-1.0, 30.0, 100.0), (10.0, 30.0, -5.0),
                    (10.0, 30.0, float("inf"))):
            assert inv.push(0.002, *bad).kind == "invalid"
    assert sum("not usable" in r.message for r in caplog.records) == 5
    assert inv.n_invalid == 5
    # after an invalid sample the inversion restarts: the next usable sample only initialises
    assert inv.push(0.003, 10.0, 30.0, 100.0).kind == "first"
    assert inv.push(0.004, 10.0, 30.0, 100.0).is_pair
    assert inv.push(0.005, 2.9, 9.0, 100.0).kind == "slow"
    with pytest.raises(ValueError, match="sample_period"):
        ModelInversion(sample_period=0.0)
    with pytest.raises(ValueError, match="min_speed"):
        ModelInversion(min_speed=float("nan"))


def test_other_vehicle_parameters_are_used():
    veh = Vehicle(mass=800.0, inertia=1.0, radius=0.5, g=9.8)
    inv = ModelInversion(veh, min_speed=0.0)
    inv.push(0.0, 10.0, 18.0, 1000.0)
    s = inv.push(0.001, 10.0, 17.99, 1000.0)
    assert math.isclose(s.mu, (1.0 * (-0.01 / 0.001) + 1000.0) / (0.5 * 800.0 * 9.8), rel_tol=1e-9)
    assert math.isclose(s.lam, (10.0 - 0.5 * 17.99) / 10.0, rel_tol=1e-12)
