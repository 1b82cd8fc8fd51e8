"""The JSBSim airframe (cosim/airframe.py) against JSBSim itself: the edited aircraft copy, a fixed-coefficient
rollout through the external forces vs JSBSim's stock brakes, and the normal forces vs weight - lift."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("jsbsim")

from optislip.cosim import airframe as af  # noqa: E402

MODELS = ("737", "A320")


@pytest.mark.parametrize("model", MODELS)
def test_the_copy_switches_off_the_braked_gears_and_drops_the_sockets(tmp_path, model):
    names = af.write_aircraft_copy(model, tmp_path, stock_brakes=False, landing_weight=None)
    spec = af.AIRCRAFT[model]
    root = ET.parse(tmp_path / "aircraft" / spec.folder / spec.file).getroot()
    assert root.findall("input") == [] and root.findall("output") == []
    contacts = {c.get("name"): c for c in root.find("ground_reactions").findall("contact")}
    for n in names:
        assert float(contacts[n].findtext("rolling_friction")) == 0.0
        assert contacts[n].findtext("brake_group").strip() == "NONE"
    assert not any(c.findtext("brake_group").strip() in ("LEFT", "RIGHT") for c in contacts.values())
    forces = root.find("external_reactions").findall("force")
    assert [f.get("name") for f in forces] == [f"optislip_brake{k}" for k in range(len(names))] and len(names) == 2


def test_the_aircraft_name_is_whitelisted_and_config_problems_are_all_listed():
    bad = af.AirframeConfig(model="../../etc/passwd", touchdown_speed=float("nan"), flaps=2.0, reverse_thrust=1)
    problems = af.config_problems(bad)
    assert len(problems) == 4, problems
    assert any("model" in p and "737" in p for p in problems)
    with pytest.raises(ValueError, match="touchdown_speed"):
        af.Airframe(bad)


def test_landing_weight_sets_the_weight():
    cfg = af.AirframeConfig(model="737", landing_weight=60000.0, touchdown_speed=5.0)
    with af.Airframe(cfg) as a:
        assert a.fdm["inertia/weight-lbs"] * af.KG_PER_LB == pytest.approx(60000.0, rel=1e-6)
    with pytest.raises(ValueError, match="landing_weight"):
        af.Airframe(af.AirframeConfig(model="737", landing_weight=2000.0))


def test_the_start_is_on_the_ground_and_ground_parallel():
    cfg = af.AirframeConfig(model="737", touchdown_speed=70.0)
    with af.Airframe(cfg) as a:
        assert abs(a.fdm["velocities/v-down-fps"]) < 1e-9
        assert a.speed == pytest.approx(70.0, rel=1e-9)
        assert all(s.normal_force > 0 for s in a.states)
        for _ in range(500):
            a.step([0.0, 0.0])
        assert abs(a.fdm["velocities/v-down-fps"]) * af.FT < 0.05  # no climb: the trim's body velocity is gone
        assert all(s.normal_force > 0 for s in a.states)


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")  # jsbsim returns numpy.matrix
@pytest.mark.parametrize("model", MODELS)
def test_the_contact_point_is_jsbsims_acting_location(model):
    with af.Airframe(af.AirframeConfig(model=model, touchdown_speed=60.0)) as a:
        for _ in range(200):
            states = a.step([1e4, 1e4])
        for s, i in zip(states, a.gear_index):
            acting = np.asarray(a._units[i].get_acting_location()).ravel() * 0.0254
            assert np.allclose(s.contact, acting, rtol=0, atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_fixed_coefficient_through_external_forces_matches_jsbsims_stock_brakes(model):
    cfg = af.AirframeConfig(model=model, touchdown_speed=70.0)
    mu = af.brake_coefficient(model)
    if model == "737":
        assert list(mu.values()) == [pytest.approx(0.8)] * 2
    stock = af.rollout(cfg, brakes="stock")
    fixed = af.rollout(cfg, brakes="external", mu=mu, sample_normals=True)
    assert stock.distance > 300
    assert fixed.distance == pytest.approx(stock.distance, rel=1e-3)
    assert fixed.time == pytest.approx(stock.time, rel=1e-3)
    # the naive choice (no rolling term) is off by more than the tolerance: the check can fail
    naive = af.rollout(cfg, brakes="external", mu={k: v - 0.02 for k, v in mu.items()})
    assert abs(naive.distance / stock.distance - 1) > 1e-3
    errs = af.moving_mean_errors(fixed.normal_sum, fixed.weight_minus_lift, int(round(0.5 / cfg.step)))
    assert len(errs) > 10 and max(errs) < 0.01


@pytest.mark.parametrize("model", MODELS)
def test_normal_forces_at_rest_are_the_weight(model):
    ns, w = af.at_rest_normal_check(model)
    assert ns == pytest.approx(w, rel=1e-3)


def test_a_constant_force_at_rest_does_not_push_the_aircraft_backwards():
    """The direction follows the contact point's velocity: after the stop the speed stays near zero (a
    fixed direction would accelerate the aircraft backwards at (2 F - thrust) / m, > 1 m/s after 20 s)."""
    cfg = af.AirframeConfig(model="737", touchdown_speed=1.5, spoilers=0.0)
    with af.Airframe(cfg) as a:
        speeds = []
        for _ in range(20000):
            a.step([5e4, 5e4])
            speeds.append(a.speed)
        assert max(speeds[5000:]) < 0.02


def test_reverse_thrust_decelerates():
    speeds = []
    for reverse in (False, True):
        with af.Airframe(af.AirframeConfig(model="A320", touchdown_speed=60.0, reverse_thrust=reverse)) as a:
            for _ in range(3000):
                a.step([0.0, 0.0])
            speeds.append(a.speed)
    assert speeds[1] < speeds[0] - 1.0  # a few m/s in 3 s: about half the engines' part-power thrust backwards
