"""RLS baseline: the recursion equals weighted least squares, convergence to lambda* under persistent
excitation (pairs and closed loop), covariance cap, rate limit, skip rule, dither."""

import math

import numpy as np
import pytest

from optislip.common.friction import REFERENCE_ROADS, SURFACES
from optislip.estimator.inversion import invert_signals
from optislip.estimator.reference import simulate_reference
from optislip.estimator.rls import GRID, THETA0, RLSEstimator, regressor



def test_theta0_is_the_wet_asphalt_fit():
    # algorithms.md §3.2 table (computed there independently): 0.672, 0.190, -0.355
    np.testing.assert_allclose(THETA0, [0.672, 0.190, -0.355], atol=1.5e-3)
    lam = np.linspace(0, 1, 101)
    fit = regressor(lam) @ THETA0
    assert np.sqrt(np.mean((fit - SURFACES["wet_asphalt"].mu(lam)) ** 2)) / 0.8 < 0.006  # ~0.5 % nRMS
    assert GRID[0] == 0.02 and abs(GRID[-1] - 0.30) < 1e-12 and GRID.size == 281


def test_recursion_equals_exponentially_weighted_least_squares():
    rng = np.random.default_rng(0)
    lam = rng.uniform(0.01, 0.3, 300)
    mu = SURFACES["dry_asphalt"].mu(lam) + 0.005 * rng.standard_normal(300)
    est = RLSEstimator()
    for a, b in zip(lam, mu):
        est.push_pair(float(a), float(b))
    assert np.trace(est.P) < 1e3  # the cap never acted, so the closed form below applies
    lf, k = 0.995, lam.size
    phi = regressor(lam)
    wts = lf ** (k - 1 - np.arange(k))
    A = lf ** k * np.eye(3) / 10.0 + (phi * wts[:, None]).T @ phi
    b = lf ** k * THETA0 / 10.0 + (phi * wts[:, None]).T @ mu
    np.testing.assert_allclose(est.theta, np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(est.P, np.linalg.inv(A), rtol=1e-7, atol=1e-10)
    assert est.updates == 300 and est.window_fill == 300 and est.window_full


@pytest.mark.parametrize("name", REFERENCE_ROADS)
def test_converges_on_swept_pairs(name):
    s = SURFACES[name]
    rng = np.random.default_rng(1)
    est = RLSEstimator()
    for k in range(3000):
        lam = 0.16 + 0.14 * math.sin(2 * math.pi * 2.0 * k * 1e-3)
        est.push_pair(lam, float(s.mu(lam)) + 0.005 * rng.standard_normal(), t=k * 1e-3)
    assert abs(est.slip_opt_hat - s.peak()[0]) < 0.015


@pytest.mark.parametrize("name", REFERENCE_ROADS)
def test_converges_in_closed_loop_with_excited_reference(name):
    s = SURFACES[name]
    o = simulate_reference(s, controller="pi", t_max=4.0,
                           slip_ref=lambda t, v, lam: 0.13 + 0.08 * math.sin(2 * math.pi * 2.0 * t))
    est = RLSEstimator()
    out = est.run_signals(o["t"], o["v"], o["omega"], o["brake_torque"])
    assert abs(out["slip_opt_hat"][-1] - s.peak()[0]) < 0.015
    assert abs(np.mean(out["slip_opt_hat"][-500:]) - s.peak()[0]) < 0.015


def test_covariance_cap_without_excitation():
    est = RLSEstimator()
    for _ in range(2000):
        est.push_pair(0.1, 0.7)
    assert np.trace(est.P) <= 1e3 * (1 + 1e-12)
    assert np.trace(est.P) > 0.99e3


def test_rate_limit_skip_rule_and_initial_value():
    est = RLSEstimator()
    assert est.slip_opt_hat == 0.10 and est.lam_hat == 0.10
    theta = est.theta.copy()
    est.push_pair(0.004, 0.3)                      # below lambda_min: no update
    assert np.array_equal(est.theta, theta) and est.updates == 0 and est.lam_hat == 0.10
    s = SURFACES["snow"]
    prev, at_limit = est.lam_hat, 0
    for k in range(200):
        lam = 0.02 + 0.2 * (k % 20) / 20
        est.push_pair(lam, float(s.mu(lam)))
        step = abs(est.lam_hat - prev)
        assert step <= 1e-3 + 1e-15                # 1 /s at 1 ms
        at_limit += step > 1e-3 - 1e-12
        prev = est.lam_hat
    assert at_limit >= 10 and est.lam_hat < 0.09   # it moved toward the snow peak at the limited rate


def test_dither_added_to_output():
    est = RLSEstimator(dither=True)
    for k in range(1, 60):
        t = k * 1e-3
        est.push_pair(0.12, float(SURFACES["wet_asphalt"].mu(0.12)), t=t)
        assert math.isclose(est.slip_opt_hat - est.lam_hat, 0.01 * math.sin(2 * math.pi * 5.0 * t), abs_tol=1e-12)
    plain = RLSEstimator()
    plain.push_pair(0.12, 0.7, t=0.05)
    assert plain.slip_opt_hat == plain.lam_hat


def test_bad_parameters():
    with pytest.raises(ValueError, match="forgetting"):
        RLSEstimator(forgetting=1.5)
    with pytest.raises(ValueError, match="a1"):
        RLSEstimator(a1=-1.0)
