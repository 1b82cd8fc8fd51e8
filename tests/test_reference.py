"""NumPy reference simulator: the physics limit, the scalar vs batch implementations, limiting cases."""

import math

import numpy as np
import pytest

from optislip.common.friction import SURFACES, Burckhardt, MagicFormula
from optislip.common.physics_limit import limit_distance
from optislip.common.vehicle import Vehicle
from optislip.estimator.reference import simulate_batch, simulate_reference, substeps

pytestmark = pytest.mark.slow  # > 10 s (pytest --durations)


# The physics limit of issue 2 / algorithms.md §1 (v0 = 80 m/s, stop at 1 m/s, braking at mu*).
PHYSICS_LIMIT_M = {"dry_asphalt": 278.8, "wet_asphalt": 407.0, "snow": 1716.2}


@pytest.mark.parametrize("name", list(PHYSICS_LIMIT_M))
def test_limit_distance_matches_table(name):
    d, t = limit_distance(SURFACES[name])
    assert abs(d - PHYSICS_LIMIT_M[name]) < 0.05
    assert abs(t - (80.0 - 1.0) / (9.81 * SURFACES[name].peak()[1])) < 1e-9


@pytest.mark.parametrize("controller", ["smc", "pi"])
@pytest.mark.parametrize("name", list(PHYSICS_LIMIT_M))
def test_oracle_reaches_physics_limit(name, controller):
    out = simulate_reference(SURFACES[name], controller=controller)
    assert out["stopped"][-1] and out["v"][-1] < 1.0
    assert abs(out["x"][-1] / PHYSICS_LIMIT_M[name] - 1.0) < 0.005


def test_limit_distance_schedule_matches_piecewise_closed_form():
    dry, snow = SURFACES["dry_asphalt"], SURFACES["snow"]
    d_const, t_const = limit_distance(lambda t, x: dry)
    assert abs(d_const - limit_distance(dry)[0]) < 1e-6 and abs(t_const - limit_distance(dry)[1]) < 1e-9
    # dry for the first 100 m, then snow: v at the switch from the closed form (switch within one step)
    d, _ = limit_distance(lambda t, x: dry if x < 100.0 else snow, step=1e-4)
    g = 9.81
    v_sw = math.sqrt(80.0 ** 2 - 2 * g * dry.peak()[1] * 100.0)
    expected = 100.0 + (v_sw ** 2 - 1.0) / (2 * g * snow.peak()[1])
    assert abs(d - expected) < 0.05


def test_batch_equals_scalar_mixed_families_and_stop():
    curves = [SURFACES["dry_asphalt"], SURFACES["snow"], MagicFormula(10.0, 1.9, 1.0, 0.97), SURFACES["wet_asphalt"]]
    v0 = np.array([20.0, 30.0, 25.0, 2.5])       # the last one stops inside the window
    tb = np.array([11000.0, 2000.0, 8000.0, 4000.0])
    ref = np.array([0.12, 0.05, 0.1, 0.2])
    for controller, t_max in (("smc", 0.8), ("pi", 0.4)):
        b = simulate_batch(curves, controller=controller, t_max=t_max, v0=v0,
                           slip_ref=ref, brake_request=tb)
        for i, c in enumerate(curves):
            o = simulate_reference(c, controller=controller, t_max=t_max, v0=v0[i],
                                   slip_ref=float(ref[i]), brake_request=tb[i])
            n = b["n_rows"][i]
            assert n == len(o["t"])
            for key in ("v", "omega", "x", "slip", "mu", "brake_torque", "u", "slip_opt_true", "slip_ref"):
                np.testing.assert_allclose(b[key][:n, i], o[key], rtol=1e-9, atol=1e-9, err_msg=key)
            assert b["stopped"][n - 1, i] == o["stopped"][-1]
            np.testing.assert_array_equal(b["x"][n - 1:, i], o["x"][-1])  # frozen after the stop
        assert b["stopped"][-1, 3] == (controller == "smc") and not b["stopped"][-1, 0]


def test_batch_surface_schedule_and_oracle():
    dry, snow = SURFACES["dry_asphalt"], SURFACES["snow"]

    def sched(t, x):
        snowy = x > 3.0
        params = np.where(snowy[:, None], np.array(snow.params), np.array(dry.params))
        return np.zeros(x.shape[0], dtype=int), params

    b = simulate_batch(sched, batch=2, controller="smc", t_max=0.3, v0=np.array([20.0, 10.0]))
    o = simulate_reference(lambda t, x: snow if x > 3.0 else dry, controller="smc",
                           t_max=0.3, v0=20.0)
    np.testing.assert_allclose(b["x"][:, 0], o["x"], rtol=1e-9, atol=1e-9)
    assert set(np.round(o["slip_opt_true"], 4)) == {round(dry.peak()[0], 4), round(snow.peak()[0], 4)}


def test_locked_wheel_distance():
    # open loop, torque far above what friction can hold: the wheel locks, mu = mu(1)
    v0, vs, g = 30.0, 1.0, 9.81
    s = SURFACES["wet_asphalt"]
    out = simulate_reference(s, controller="none", brake_request=1e5, v0=v0, stop_speed=vs)
    expected = (v0 ** 2 - vs ** 2) / (2 * g * float(s.mu(1.0)))
    assert abs(out["x"][-1] / expected - 1.0) < 0.005
    assert out["omega"][-1] == 0.0 and out["slip"][-1] == 1.0


def test_free_rolling_keeps_speed():
    out = simulate_reference(SURFACES["dry_asphalt"], controller="none", brake_request=0.0, t_max=0.5)
    assert np.all(out["v"] == 80.0) and np.max(np.abs(out["slip"])) < 1e-12
    assert np.allclose(out["x"], 80.0 * out["t"])


@pytest.mark.parametrize("controller", ["pi", "smc"])
def test_higher_reference_gives_more_torque_and_slip(controller):
    runs = [simulate_reference(SURFACES["wet_asphalt"], controller=controller,
                               slip_ref=r, t_max=0.6) for r in (0.05, 0.10)]
    late = slice(-200, None)
    lo, hi = (np.mean(o["slip"][late]) for o in runs)
    assert hi > lo + 0.03
    assert np.mean(runs[1]["brake_torque"][late]) > np.mean(runs[0]["brake_torque"][late])
    assert abs(lo - 0.05) < 0.01 and abs(hi - 0.10) < 0.01
    # with the slip below the reference the torque rises (the sign check of algorithms.md §4.1)
    assert runs[1]["u"][0] > 0.5 or controller == "pi"
    assert runs[1]["brake_torque"][1] > 0


def test_substeps_rule():
    assert substeps(1e-3) == 10 and substeps(1e-4) == 1 and substeps(5e-5) == 1 and substeps(1e-2) == 100
    assert substeps(1.5e-4) == 2


def test_communication_step_splits_into_equal_substeps():
    # open loop, constant torque: a 10 ms step is 100 substeps of 0.1 ms, so it must retrace the 0.1 ms run
    kw = dict(controller="none", brake_request=3000.0, v0=20.0, t_max=0.5)
    fine = simulate_reference(SURFACES["wet_asphalt"], step=1e-4, **kw)
    coarse = simulate_reference(SURFACES["wet_asphalt"], step=1e-2, **kw)
    np.testing.assert_allclose(coarse["v"], fine["v"][::100], rtol=1e-12)
    np.testing.assert_allclose(coarse["omega"], fine["omega"][::100], rtol=1e-12)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="controller"):
        simulate_reference(SURFACES["snow"], controller="pid")
    with pytest.raises(ValueError, match="kd"):
        simulate_reference(SURFACES["snow"], controller="pi", controller_params={"kd": 1.0})
    with pytest.raises(TypeError, match="Burckhardt, MagicFormula or Tabulated"):
        simulate_reference("snow")
    with pytest.raises(ValueError, match="step"):
        simulate_reference(SURFACES["snow"], step=0.0)
    with pytest.raises(ValueError, match="mass"):
        Vehicle(mass=0.0)
    with pytest.raises(ValueError, match="stop_speed"):
        limit_distance(SURFACES["snow"], v0=1.0, stop_speed=2.0)
    with pytest.raises(ValueError, match="cannot stop"):
        limit_distance(Burckhardt(0.1, 2.0, 0.5))


def test_default_gains_come_from_the_controller_model_toml():
    from optislip.fmu_sources import start_values

    from optislip.estimator.reference import CONTROLLER_KEYS, controller_defaults

    sv = start_values("slip_controller")
    assert controller_defaults() == {k: sv[k] for k in CONTROLLER_KEYS}
    # an override takes effect (a tenfold smaller PI gain tracks the reference worse)
    kw = dict(controller="pi", slip_ref=0.1, t_max=0.3, v0=30.0)
    base = simulate_reference(SURFACES["wet_asphalt"], **kw)
    soft = simulate_reference(SURFACES["wet_asphalt"], controller_params={"kp": sv["kp"] / 10, "ki": sv["ki"] / 10}, **kw)
    assert np.mean(np.abs(soft["slip"][100:] - 0.1)) > np.mean(np.abs(base["slip"][100:] - 0.1))
