"""The quarter_car FMU, black-box through fmpy (FMI 2 and 3), against the NumPy reference and physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.slave import FMICallException, Slave, braking_loop
from optislip.common.friction import SURFACES, MagicFormula
from optislip.common.vehicle import Vehicle
from optislip.estimator.reference import simulate_reference

VERSIONS = (2, 3)
# The FMU and estimator/reference.py implement the same scheme (docs/contracts.md); independent code,
# same arithmetic: agreement to roundoff. 1e-9 relative leaves room for a different libm.
RTOL = 1e-9


def plant(built_fmus, v: int, **params) -> Slave:
    return Slave(built_fmus[("quarter_car", v)], "plant").init(params)


def burckhardt_inputs(surface) -> dict[str, float]:
    return dict(c1=surface.c1, c2=surface.c2, c3=surface.c3)


def assert_traj_close(fmu: dict, ref: dict, keys=("v", "omega", "x", "slip", "mu")) -> None:
    assert len(fmu["t"]) == len(ref["t"]), (len(fmu["t"]), len(ref["t"]))
    for k in keys:
        scale = max(1.0, float(np.max(np.abs(ref[k]))))
        err = float(np.max(np.abs(fmu[k] - ref[k])))
        assert err <= RTOL * scale, f"{k}: max |FMU - reference| = {err:g} > {RTOL * scale:g}"


@pytest.mark.parametrize("v", VERSIONS)
def test_open_loop_matches_reference(built_fmus, v):
    """Constant torque on wet asphalt: the FMU trajectory equals the NumPy reference's."""
    surf = SURFACES["wet_asphalt"]
    p = plant(built_fmus, v, **burckhardt_inputs(surf))
    fmu = braking_loop(p, None, brake_request=2500.0)
    p.close()
    ref = simulate_reference(surf, controller="none", brake_request=2500.0)
    assert fmu["v"][-1] < 1.0
    assert_traj_close(fmu, ref)


@pytest.mark.parametrize("v", VERSIONS)
def test_magic_formula_matches_reference(built_fmus, v):
    mf = MagicFormula(10.0, 1.9, 1.0, 0.97)
    p = plant(built_fmus, v, friction_model=1, mf_B=mf.B, mf_C=mf.C, mf_D=mf.D, mf_E=mf.E, v0=30.0)
    fmu = braking_loop(p, None, brake_request=3000.0)
    p.close()
    ref = simulate_reference(mf, controller="none", brake_request=3000.0, v0=30.0)
    assert_traj_close(fmu, ref)
    lam, mu = mf.peak()
    assert fmu["slip_opt_true"][0] == pytest.approx(lam, abs=1e-7)


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("name", sorted(SURFACES))
def test_peak_outputs_match_friction_module(built_fmus, v, name):
    """slip_opt_true / mu_opt_true (C, closed form clamped) equal common.friction's peak."""
    surf = SURFACES[name]
    p = plant(built_fmus, v, **burckhardt_inputs(surf))
    lam, mu = surf.peak()
    got_lam, got_mu = p.get("slip_opt_true", "mu_opt_true")
    p.close()
    assert got_lam == pytest.approx(lam, abs=1e-12)
    assert got_mu == pytest.approx(mu, abs=1e-12)


@pytest.mark.parametrize("v", VERSIONS)
def test_peak_follows_friction_inputs_during_the_run(built_fmus, v):
    """The peak outputs are direct feedthrough of the friction inputs (set -> get, no step needed)."""
    p = plant(built_fmus, v)
    for name in ("snow", "dry_asphalt", "ice"):
        p.set(**burckhardt_inputs(SURFACES[name]))
        assert p.get1("slip_opt_true") == pytest.approx(SURFACES[name].peak()[0], abs=1e-12)
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_locked_wheel_distance(built_fmus, v):
    """Huge torque locks the wheel: x = (v0^2 - vs^2) / (2 g mu(1)) within 0.5 %."""
    surf = SURFACES["dry_asphalt"]
    p = plant(built_fmus, v)
    out = braking_loop(p, None, brake_request=1e5)
    p.close()
    assert np.all(out["omega"][5:] == 0.0) and out["slip"][-1] == 1.0  # locked within a few ms
    mu1 = float(surf.mu(1.0))
    expected = (80.0**2 - 1.0**2) / (2 * 9.81 * mu1)
    assert out["x"][-1] == pytest.approx(expected, rel=5e-3)


@pytest.mark.parametrize("v", VERSIONS)
def test_free_rolling_keeps_speed(built_fmus, v):
    p = plant(built_fmus, v)
    out = braking_loop(p, None, brake_request=0.0, t_max=2.0)
    p.close()
    assert np.all(out["v"] == 80.0)
    assert np.all(out["slip"] == 0.0)
    assert out["x"][-1] == pytest.approx(80.0 * 2.0, rel=1e-12)


@pytest.mark.parametrize("v", VERSIONS)
def test_more_torque_more_slip(built_fmus, v):
    slips = []
    for tb in (1000.0, 2500.0, 4000.0, 5000.0):
        p = plant(built_fmus, v)
        out = braking_loop(p, None, brake_request=tb, t_max=0.5)
        p.close()
        slips.append(out["slip"][-1])
    assert all(a < b for a, b in zip(slips, slips[1:])), slips


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("h", [1e-4, 1e-2])
def test_stable_at_extreme_steps(built_fmus, v, h):
    """Open loop near the peak torque at h = 1e-4 and 1e-2 s: finite, omega in [0, v/r], slip in [0, 1]."""
    p = plant(built_fmus, v, v0=20.0)
    out = braking_loop(p, None, brake_request=5000.0, step=h, t_max=30.0)
    p.close()
    r = Vehicle().radius
    for k in ("v", "omega", "x", "slip", "mu"):
        assert np.all(np.isfinite(out[k]))
    assert np.all(out["omega"] >= 0.0)
    assert np.all(out["omega"] <= out["v"] / r * (1 + 1e-12) + 1e-12)
    assert np.all((out["slip"] >= -1e-3) & (out["slip"] <= 1.0))
    assert out["v"][-1] < 1.0
    ref = simulate_reference(SURFACES["dry_asphalt"], controller="none", brake_request=5000.0, step=h, v0=20.0,
                             t_max=30.0)
    assert_traj_close(out, ref)


@pytest.mark.parametrize("v", VERSIONS)
def test_low_speed_is_stable(built_fmus, v):
    """Below 5 m/s the wheel pole is ~1e5 1/s: a 10 ms step must still give a bounded, monotone stop."""
    p = plant(built_fmus, v, v0=3.0, stop_speed=0.05)
    out = braking_loop(p, None, brake_request=2000.0, step=1e-2, t_max=10.0)
    p.close()
    assert np.all(np.isfinite(out["omega"])) and np.all(out["omega"] >= 0)
    assert np.all(np.diff(out["v"]) <= 0.0)
    assert out["v"][-1] < 0.05


@pytest.mark.parametrize("v", VERSIONS)
def test_stopped_freezes_state(built_fmus, v):
    p = plant(built_fmus, v, v0=5.0)
    out = braking_loop(p, None, brake_request=4000.0)
    assert p.get1("stopped") is True or p.get1("stopped") == 1
    frozen = p.get("v", "omega", "x", "slip")
    t = out["t"][-1]
    for k in range(5):
        p.step(t + k * 1e-3, 1e-3)
    assert p.get("v", "omega", "x", "slip") == frozen
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_initial_slip(built_fmus, v):
    p = plant(built_fmus, v, slip0=0.2, v0=50.0)
    assert p.get1("slip") == pytest.approx(0.2, abs=1e-14)
    assert p.get1("omega") == pytest.approx(50.0 * 0.8 / 0.3, rel=1e-14)
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_sensor_noise_seeded_and_scaled(built_fmus, v):
    """Seeded noise: same seed -> same samples, other seed -> other samples, std as requested."""

    def samples(seed: int, std: float = 0.5) -> np.ndarray:
        p = plant(built_fmus, v, speed_noise_std=std, wheel_speed_noise_std=2 * std, noise_seed=seed)
        rows = []
        for k in range(2000):
            vv, vm, w, wm = p.get("v", "v_meas", "omega", "omega_meas")
            rows.append((vm - vv, wm - w))
            p.step(k * 1e-3, 1e-3)
        p.close()
        return np.array(rows)

    a, b, c = samples(7), samples(7), samples(8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.std(a[:, 0]) == pytest.approx(0.5, rel=0.1)
    assert np.std(a[:, 1]) == pytest.approx(1.0, rel=0.1)
    assert abs(np.mean(a[:, 0])) < 0.05
    assert abs(np.corrcoef(a[:, 0], a[:, 1])[0, 1]) < 0.1
    assert np.all(samples(3, std=0.0) == 0.0)


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("bad", [float("nan"), -1.0, float("inf")])
def test_bad_brake_torque_is_an_error_not_a_nan_state(built_fmus, v, bad):
    p = plant(built_fmus, v)
    p.set(brake_torque=1000.0)
    p.step(0.0, 1e-3)
    with pytest.raises(FMICallException):
        p.set(brake_torque=bad)
    assert "brake_torque" in p.last_error()
    # nothing was stored, the state is intact (getters stay available in the error state)
    assert p.get1("brake_torque") == 1000.0
    assert all(math.isfinite(x) for x in p.get("v", "omega", "x"))
    with pytest.raises(FMICallException):
        p.step(1e-3, 1e-3)  # after an error only reset / free / getters
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("name,value", [("mass", 0.0), ("radius", -0.3), ("inertia", 0.0),
                                        ("friction_model", 2), ("slip0", 1.5), ("stop_speed", 0.0)])
def test_invalid_parameters_rejected_with_their_name(built_fmus, v, name, value):
    p = Slave(built_fmus[("quarter_car", v)], "plant")
    if p.fmi_version == 2:
        p.fmu.setupExperiment(startTime=0.0)
        p.fmu.enterInitializationMode()
    else:
        p.fmu.enterInitializationMode(startTime=0.0)
    with pytest.raises(FMICallException):
        p.set(**{name: value})
        p.fmu.exitInitializationMode()
    assert name in p.last_error(), p.messages
    p.close()
