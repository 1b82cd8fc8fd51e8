"""The slip_controller FMU: its law against an independent Python transcription of docs/contracts.md,
closed loops against estimator/reference.py, and the physics limits of issue 2 (FMI 2 and 3)."""

from __future__ import annotations

import numpy as np
import pytest

from optislip import fmu_sources
from harness.slave import FMICallException, Slave, braking_loop, rel_err
from optislip.common.friction import SURFACES
from optislip.common.physics_limit import limit_distance
from optislip.estimator.reference import simulate_reference

pytestmark = pytest.mark.slow  # > 10 s (pytest --durations)

VERSIONS = (2, 3)
MODES = {"none": 0, "pi": 1, "smc": 2}
DEFAULTS = fmu_sources.start_values("slip_controller")


def controller(built_fmus, v: int, **params) -> Slave:
    return Slave(built_fmus[("slip_controller", v)], "controller").init(params)


def plant(built_fmus, v: int, surface) -> Slave:
    return Slave(built_fmus[("quarter_car", v)], "plant").init(dict(c1=surface.c1, c2=surface.c2, c3=surface.c3))


class PythonLaw:
    """docs/contracts.md "Slip controller equations", transcribed independently of the C and the reference."""

    def __init__(self, mode: int, p: dict) -> None:
        self.mode, self.p = mode, p
        self.I = 0.0
        self.sigma = 0.0

    def rho(self, v: float) -> float:
        if not self.p["gain_scheduling"]:
            return 1.0
        return min(max(v / self.p["schedule_speed"], self.p["schedule_min_ratio"]), 1.0)

    def output(self, slip, ref, tb, v):
        e, rho = ref - slip, self.rho(v)
        if self.mode == 0:
            raw = 1.0
        elif self.mode == 1:
            raw = self.p["kp"] * rho * e + self.p["ki"] * rho * self.I
        else:
            eps = self.p["smc_eps"] / rho
            raw = 0.5 + self.p["smc_beta"] * np.clip((e + self.p["smc_k0"] * self.sigma) / eps, -1, 1)
        u = float(np.clip(raw, 0.0, 1.0))
        return tb * u, u, raw

    def step(self, slip, ref, tb, v, h):
        e, rho = ref - slip, self.rho(v)
        _, _, raw = self.output(slip, ref, tb, v)
        if self.mode == 1 and ((0 < raw < 1) or (raw >= 1 and e < 0) or (raw <= 0 and e > 0)):
            self.I += e * h
        elif self.mode == 2:
            eps = self.p["smc_eps"] / rho
            s = e + self.p["smc_k0"] * self.sigma
            self.sigma += h * (-self.p["smc_k0"] * self.sigma + eps * np.clip(s / eps, -1, 1))


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("mode", [0, 1, 2])
@pytest.mark.parametrize("scheduling", [True, False])
def test_law_matches_independent_transcription(built_fmus, v, mode, scheduling):
    """Random input sequences (saturating both ways): brake_torque and u equal the Python law."""
    rng = np.random.default_rng(100 * mode + int(scheduling))
    c = controller(built_fmus, v, mode=mode, gain_scheduling=scheduling)
    law = PythonLaw(mode, {**DEFAULTS, "gain_scheduling": scheduling})
    h = 1e-3
    for k in range(600):
        slip = float(rng.uniform(-0.05, 0.6)) if k % 50 < 25 else 0.1 + 0.01 * np.sin(k / 7)
        ref, tb, speed = float(rng.uniform(0.02, 0.3)), float(rng.uniform(0, 12000)), float(rng.uniform(0, 90))
        c.set(slip=slip, slip_ref=ref, brake_request=tb, v=speed)
        tw, u = c.get("brake_torque", "u")
        ptw, pu, _ = law.output(slip, ref, tb, speed)
        assert u == pytest.approx(pu, abs=1e-12) and tw == pytest.approx(ptw, abs=1e-8), k
        c.step(k * h, h)
        law.step(slip, ref, tb, speed, h)
    c.close()


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("mode", [1, 2])
def test_controller_pushes_the_right_way(built_fmus, v, mode):
    """Slip below the set-point -> more torque; above -> less (more torque means more slip)."""
    c = controller(built_fmus, v, mode=mode)
    c.set(slip=0.05, slip_ref=0.1, brake_request=10000.0, v=40.0)
    low = c.get1("brake_torque")
    c.set(slip=0.15)
    high = c.get1("brake_torque")
    c.close()
    assert low > high


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("ctrl", ["pi", "smc"])
def test_higher_set_point_gives_more_slip_and_torque(built_fmus, v, ctrl):
    surf = SURFACES["dry_asphalt"]
    results = []
    for ref in (0.05, 0.10):
        p, c = plant(built_fmus, v, surf), controller(built_fmus, v, mode=MODES[ctrl])
        out = braking_loop(p, c, slip_ref=ref, t_max=1.0)
        p.close()
        c.close()
        results.append((np.mean(out["slip"][-200:]), np.mean(out["brake_torque"][-200:])))
    assert results[0][0] < results[1][0] and results[0][1] < results[1][1]
    assert results[1][0] == pytest.approx(0.10, abs=0.01)


@pytest.mark.parametrize("v", VERSIONS)
def test_pass_through(built_fmus, v):
    c = controller(built_fmus, v, mode=0)
    c.set(slip=0.9, slip_ref=0.1, brake_request=1234.5, v=10.0)
    assert c.get("brake_torque", "u") == [1234.5, 1.0]
    c.close()


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("ctrl", ["pi", "smc"])
def test_closed_loop_matches_reference(built_fmus, v, ctrl):
    """Oracle closed loop on dry asphalt: FMU plant + FMU controller equal estimator/reference.py."""
    surf = SURFACES["dry_asphalt"]
    p, c = plant(built_fmus, v, surf), controller(built_fmus, v, mode=MODES[ctrl])
    fmu = braking_loop(p, c)
    p.close()
    c.close()
    ref = simulate_reference(surf, controller=ctrl)
    assert len(fmu["t"]) == len(ref["t"])
    for k in ("v", "omega", "x", "slip", "u", "brake_torque"):
        scale = max(1.0, float(np.max(np.abs(ref[k]))))
        assert float(np.max(np.abs(fmu[k] - ref[k]))) <= 1e-9 * scale, k


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("ctrl", ["pi", "smc"])
@pytest.mark.parametrize("surface,limit", [("dry_asphalt", 278.8), ("wet_asphalt", 407.0), ("snow", 1716.2)])
def test_physics_limit(built_fmus, v, ctrl, surface, limit):
    """Issue 2: true optimal slip as set-point, v0 = 80 m/s, Tb = 11 kN m, 1 ms: within 0.5 % of the limit."""
    surf = SURFACES[surface]
    p, c = plant(built_fmus, v, surf), controller(built_fmus, v, mode=MODES[ctrl])
    out = braking_loop(p, c, record=False)
    p.close()
    c.close()
    assert limit_distance(surf)[0] == pytest.approx(limit, abs=0.05)
    assert rel_err(out["x"][-1], limit) < 5e-3, (out["x"][-1], limit)


@pytest.mark.parametrize("v", VERSIONS)
def test_anti_windup(built_fmus, v):
    """PI saturated at u = 1 for 1 s: when the error turns negative the command leaves saturation at once."""
    c = controller(built_fmus, v, mode=1, gain_scheduling=False)
    c.set(slip=0.0, slip_ref=0.2, brake_request=1.0, v=50.0)
    for k in range(1000):
        assert c.get1("u") == 1.0
        c.step(k * 1e-3, 1e-3)
    c.set(slip=0.3)  # e = -0.1: kp e = -1; a wound-up integral would keep u at 1
    assert c.get1("u") < 1.0
    c.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_gains_are_tunable_mode_is_fixed(built_fmus, v):
    c = controller(built_fmus, v, mode=1)
    c.set(slip=0.05, slip_ref=0.1, brake_request=1.0, v=80.0)
    u1 = c.get1("u")
    c.set(kp=5.0)
    assert c.get1("u") == pytest.approx(u1 / 2)
    with pytest.raises(FMICallException):
        c.set(mode=2)
    assert "mode" in c.last_error()
    c.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_invalid_mode_rejected(built_fmus, v):
    c = Slave(built_fmus[("slip_controller", v)], "controller")
    with pytest.raises(FMICallException):
        c.init({"mode": 3})
    assert "mode" in c.last_error()
    c.close()


def test_default_gains_come_from_model_toml():
    """The Python side reads the controller defaults from model.toml; they are the contract's defaults."""
    from optislip.estimator.reference import controller_defaults

    d = controller_defaults()
    for key, value in d.items():
        assert DEFAULTS[key] == value
    assert (DEFAULTS["kp"], DEFAULTS["ki"], DEFAULTS["smc_beta"], DEFAULTS["smc_eps"], DEFAULTS["smc_k0"]) == (
        10.0, 200.0, 0.5, 0.05, 20.0)
