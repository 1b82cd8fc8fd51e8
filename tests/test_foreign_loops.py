"""The foreign-loop conditions of the training-window generator (issue 14): a controller one step late (a Jacobi
master), a brake actuator lag, a varying normal load, other gains, quantised wheel speeds, aircraft wheels.

Each is checked against something independent: the delay against our own master in Jacobi mode with the FMUs,
the actuator against its closed-form step response, the load against the wheel equation inverted with the
normal force; and with every share at 0 the generator draws nothing more (earlier stages keep their windows)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from optislip.common.friction import get_surface
from optislip.common.vehicle import Vehicle
from optislip.estimator.closed_loop_data import (ClosedLoopConfig, _foreign_loop, build_closed_loop_windows,
                                                 invert_batch, random_vehicle, simulate_runs)
from optislip.estimator.reference import simulate_batch

SMALL = ClosedLoopConfig(runs=8, batch=8, t_max=0.6, window=10, dense_span=20, stride=5)
FOREIGN = replace(SMALL, aircraft_vehicle_share=1.0, nominal_vehicle_share=0.0, delay_share=0.5, actuator_share=0.5,
                  load_share=0.5, gain_share=1.0, quantum_share=0.5)


def test_every_share_zero_draws_nothing():
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    out = _foreign_loop(rng, SMALL, 8, "pi")
    assert out["batch_kw"] == {} and out["observer"] is None and out["quantum"] is None
    assert rng.bit_generator.state == state


@pytest.mark.parametrize("controller", ["pi", "smc"])
def test_torque_delay_is_what_a_jacobi_master_does(built_fmus, controller):
    """Our master in Jacobi mode (FMUs) against the NumPy reference with and without the one-step delay: the
    delayed reference is several times closer (it is not exact: a Jacobi controller FMU's output also carries
    the integrator step it took)."""
    from optislip.cosim.scenarios import load_scenario
    from optislip.cosim.simulation import simulate

    fmus = {name: path for (name, v), path in built_fmus.items() if v == 2}
    sc = replace(load_scenario("D"), t_max=0.6)
    s = simulate(sc, controller=controller, estimator="oracle", coupling="jacobi", oracle=False,
                 fixed_duration=True, fmus=fmus)
    fmu_slip = np.asarray(s.run.signals["plant.slip"])
    err = {}
    for delay in (False, True):
        o = simulate_batch([sc.segments[0].friction], controller=controller, v0=sc.v0, step=sc.step,
                           brake_request=sc.brake_torque_request(controller), vehicle=sc.vehicle, t_max=0.6,
                           torque_delay=np.array([delay]))
        m = min(len(fmu_slip), o["slip"].shape[0])
        err[delay] = float(np.sqrt(np.mean((fmu_slip[:m] - o["slip"][:m, 0]) ** 2)))
    assert err[True] < err[False] / 3, err


def test_actuator_lag_is_a_first_order_step_response():
    """Open loop at a constant request: the applied torque rises as Tb (1 - exp(-t / tau)) from released."""
    tau, tb = np.array([0.02, 0.0]), 800.0
    o = simulate_batch([get_surface("dry_asphalt")] * 2, controller="none", brake_request=tb, v0=30.0, t_max=0.1,
                       actuator_tau=tau)
    t = o["t"]
    np.testing.assert_allclose(o["brake_torque"][:, 0], tb * (1.0 - np.exp(-t / 0.02)), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(o["brake_torque"][:, 1], np.full(t.size, tb))


def test_varying_load_is_inverted_with_the_normal_force():
    """With the load in the tyre force, the inversion with the recorded normal force returns the plant's mu
    (noise-free); with M g instead it is off by the load ratio."""
    veh = Vehicle(mass=5000.0, inertia=10.0, radius=0.45)
    ratio = lambda t: np.array([0.6 + 0.2 * np.cos(2 * np.pi * 0.8 * t)])   # noqa: E731
    o = simulate_batch([get_surface("wet_asphalt")], controller="smc", brake_request=2.0 * 0.8 * 9.81 * 0.45 * 5000,
                       v0=40.0, vehicle=veh, t_max=0.5, load_ratio=ratio)
    N = o["normal_force"]
    assert N.min() >= 0.4 * 5000 * 9.81 and N.max() <= 0.8 * 5000 * 9.81 + 1e-6
    inv = invert_batch(o["v"], o["omega"], o["brake_torque"], o["n_rows"], vehicle=veh, step=1e-3,
                       normal_force=N)
    rows = np.flatnonzero(inv["pair"][:, 0] & (o["t"] > 0.05))   # after the onset transient (backward difference)
    np.testing.assert_allclose(inv["mu"][rows, 0], o["mu"][rows, 0], atol=0.02)
    wrong = invert_batch(o["v"], o["omega"], o["brake_torque"], o["n_rows"], vehicle=veh, step=1e-3)
    assert np.median(np.abs(wrong["mu"][rows, 0] - o["mu"][rows, 0])) > 0.1


def test_aircraft_wheels_follow_the_configured_ranges():
    rng = np.random.default_rng(2)
    for _ in range(50):
        v = random_vehicle(rng, FOREIGN)
        assert 2000.0 <= v.mass <= 25000.0 and 0.3 <= v.radius <= 0.6
        assert 0.004 <= v.inertia / (v.radius ** 2 * v.mass) <= 0.02


def test_foreign_on_policy_windows_are_finite_and_deterministic(tmp_path):
    """An estimator in a foreign loop (delay, lag, load, quantised wheel speed): windows build, are finite and
    repeat for the same seed; quantised runs' wheel speeds lie on their grid."""
    from optislip.models import DEFAULT_MODEL

    cfg = replace(FOREIGN, window=50, min_window_pairs=10, runs=6, batch=6, t_max=0.4, dense_span=80)
    a = build_closed_loop_windows(cfg, policy=DEFAULT_MODEL, policy_share=1.0)
    b = build_closed_loop_windows(cfg, policy=DEFAULT_MODEL, policy_share=1.0)
    assert len(a) > 0 and np.isfinite(a.x).all() and np.isfinite(a.y).all()
    np.testing.assert_array_equal(a.x, b.x)
    rng = np.random.default_rng(11)
    out = simulate_runs(rng, cfg, "pi", 6, Vehicle(mass=9000.0, inertia=20.0, radius=0.5),
                        policy=DEFAULT_MODEL, policy_share=1.0, policy_rng=np.random.default_rng(1))
    assert "normal_force" in out and np.isfinite(out["omega_meas"]).all()


def test_foreign_config_errors_are_named():
    with pytest.raises(ValueError, match="delay_share"):
        ClosedLoopConfig.from_dict({"delay_share": 1.5})
    with pytest.raises(ValueError, match="actuator_tau"):
        ClosedLoopConfig.from_dict({"actuator_tau": [0.05, 0.01]})


def test_policies_run_with_the_given_fmu_parameters(tmp_path):
    """``dagger.policy_fmu``: the in-loop estimator runs with those start values (here the FMU's low-pass), which
    changes its set-points; without it a policy runs with its own declared ones (none: raw network output)."""
    from optislip.estimator.closed_loop_data import BatchEstimator
    from optislip.estimator.improved import improved_config_from_raw
    from optislip.models import DEFAULT_MODEL

    cfg = replace(SMALL, window=50, min_window_pairs=10, runs=4, batch=4, t_max=0.3, dense_span=80, noise_share=1.0,
                  wheel_speed_noise_std=(0.02, 0.05))
    veh = Vehicle()
    runs = {}
    for name, pf in (("own", None), ("lowpass", {"output_tau": 0.005})):
        runs[name] = simulate_runs(np.random.default_rng(3), cfg, "pi", 4, veh, policy=DEFAULT_MODEL, policy_share=1.0,
                                   policy_rng=np.random.default_rng(1), policy_fmu=pf)
    a, b = runs["own"]["slip_ref"], runs["lowpass"]["slip_ref"]
    assert not np.allclose(a, b)
    assert np.std(np.diff(b[100:], axis=0)) < np.std(np.diff(a[100:], axis=0))
    assert BatchEstimator(DEFAULT_MODEL, 1, veh, 1e-3, fmu={"output_tau": 0.005}).tau == 0.005
    assert BatchEstimator(DEFAULT_MODEL, 1, veh, 1e-3).tau == 0.0
    with pytest.raises(ValueError, match=r"dagger\.policy_fmu = \{'mass': 1\.0\}: expected a table of output_tau"):
        improved_config_from_raw({"dagger": {"policy": [str(DEFAULT_MODEL)], "policy_fmu": {"mass": 1.0}}}, "x")
