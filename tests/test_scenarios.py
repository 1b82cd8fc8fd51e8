"""Scenario files and built-in scenarios (no FMUs needed)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from optislip.cosim.scenarios import (
    PAPER_SCENARIOS,
    ScenarioError,
    default_brake_request,
    load_scenario,
    paper_scenario,
    scenario_from_file,
)
from optislip.common.friction import SURFACES, MagicFormula
from optislip.estimator.paper import SCENARIOS as PAPER_TABLE_ORDER

GOOD = """
name = "D-W-S custom"
v0 = 80.0
brake_request = 11000.0
step = 0.001
[vehicle]
mass = 1700.0
[sensors]
speed_noise_std = 0.01
seed = 7
[[segments]]
surface = "dry_asphalt"
until_time = 2.0
[[segments]]
burckhardt = [0.857, 33.822, 0.347]
until_distance = 300.0
[[segments]]
surface = "snow"
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_builtin_names_match_the_papers_tables():
    assert PAPER_SCENARIOS == PAPER_TABLE_ORDER
    letters = {"D": "dry_asphalt", "W": "wet_asphalt", "S": "snow"}
    for name in PAPER_SCENARIOS:
        sc = load_scenario(name)
        parts = name.split("-")
        assert [s.surface for s in sc.segments] == [letters[p] for p in parts]
        assert [s.friction for s in sc.segments] == [SURFACES[letters[p]] for p in parts]
        # switching at t = 2 s and 4 s after brake onset, the last segment open
        assert [s.until_time for s in sc.segments] == ([2.0, 4.0, None] if len(parts) == 3 else [None])
        assert sc.v0 == 80.0 and sc.step == 1e-3


def test_good_file_parses(tmp_path):
    sc = scenario_from_file(write(tmp_path, GOOD))
    assert sc.name == "D-W-S custom"
    assert sc.vehicle.mass == 1700.0 and sc.vehicle.radius == 0.3
    assert sc.sensors.speed_noise_std == 0.01 and sc.sensors.seed == 7
    assert [s.end_kind for s in sc.segments] == [1, 2, 0]
    assert sc.segments[1].friction.c2 == 33.822
    assert sc.brake_torque_request("smc") == 11000.0
    # surface schedule as the runway FMU: time end first, then distance end
    assert sc.surface_at(1.0, 10.0) == SURFACES["dry_asphalt"]
    assert sc.surface_at(2.5, 100.0).c1 == 0.857
    assert sc.surface_at(2.5, 300.0) == SURFACES["snow"]


def test_magic_formula_segments(tmp_path):
    text = """
[[segments]]
magic_formula = { B = 10.0, C = 1.9, D = 1.0, E = 0.97 }
until_distance = 50.0
[[segments]]
magic_formula = { B = 5.0, C = 2.0, D = 0.3, E = 1.0 }
"""
    sc = scenario_from_file(write(tmp_path, text, "mf.toml"))
    assert sc.name == "mf" and sc.friction_model == 1
    assert isinstance(sc.segments[0].friction, MagicFormula)


def test_steady_torque_holds_the_peak_slip():
    """Default Tb solves the slip equation λ̇ = (1/v)[r Tw/J − μ g (r² M/J + 1 − λ)] = 0 at λ* (algorithms.md §1)."""
    for name in ("D", "W", "S"):
        sc = paper_scenario(name)
        veh = sc.vehicle
        lam, mu = sc.segments[0].friction.peak()
        tw = sc.brake_torque_request("none")
        rhs = veh.radius * tw / veh.inertia - mu * veh.g * (veh.radius**2 * veh.mass / veh.inertia + 1 - lam)
        assert abs(rhs) < 1e-9 * veh.radius * tw / veh.inertia
    # closed loop: twice the dry-asphalt steady torque whatever the first surface (~11 kN m, algorithms.md)
    assert paper_scenario("S").brake_torque_request("pi") == paper_scenario("D").brake_torque_request("smc")
    assert paper_scenario("S").brake_torque_request("smc") == pytest.approx(2 * paper_scenario("D").brake_torque_request("none"))
    assert 10_800 < paper_scenario("D").brake_torque_request("smc") < 11_300


def test_heavier_vehicle_gets_more_torque(tmp_path):
    light = scenario_from_file(write(tmp_path, '[[segments]]\nsurface = "wet_asphalt"\n', "a.toml"))
    heavy = scenario_from_file(write(tmp_path, '[vehicle]\nmass = 3200.0\n[[segments]]\nsurface = "wet_asphalt"\n', "b.toml"))
    for c in ("none", "smc"):
        assert heavy.brake_torque_request(c) > 1.9 * light.brake_torque_request(c)
    with pytest.raises(ValueError, match="controller"):
        default_brake_request(light, "bang-bang")


BROKEN = {
    "unknown top key": ('colour = "red"\n[[segments]]\nsurface = "snow"\n', ["colour"]),
    "unknown surface": ('[[segments]]\nsurface = "lava"\n', ["segments[0].surface", "lava"]),
    "both ends": ('[[segments]]\nsurface = "snow"\nuntil_time = 1.0\nuntil_distance = 5.0\n[[segments]]\nsurface = "snow"\n',
                  ["segments[0].until_time"]),
    "neither end": ('[[segments]]\nsurface = "snow"\n[[segments]]\nsurface = "dry_asphalt"\n', ["segments[0].until_time", "neither"]),
    "non-positive v0": ('v0 = -3.0\n[[segments]]\nsurface = "snow"\n', ["v0", "-3.0"]),
    "non-positive mass": ('[vehicle]\nmass = 0\n[[segments]]\nsurface = "snow"\n', ["vehicle.mass"]),
    "decreasing end": ('[[segments]]\nsurface = "snow"\nuntil_time = 3.0\n[[segments]]\nsurface = "wet_asphalt"\nuntil_time = 2.0\n'
                       '[[segments]]\nsurface = "snow"\n', ["segments[1].until_time", "increase"]),
    "mixed families": ('[[segments]]\nsurface = "snow"\nuntil_time = 1.0\n[[segments]]\nmagic_formula = { B = 10.0, C = 1.9, D = 1.0, E = 0.97 }\n',
                       ["one friction family"]),
    "unknown vehicle key": ('[vehicle]\nwingspan = 30.0\n[[segments]]\nsurface = "snow"\n', ["vehicle.wingspan"]),
    "no segments": ('v0 = 50.0\n', ["segments"]),
    "last segment with an end": ('[[segments]]\nsurface = "snow"\nuntil_time = 1.0\n', ["segments[0].until_time", "last"]),
    "bad burckhardt": ('[[segments]]\nburckhardt = [1.0, 2.0]\n', ["segments[0].burckhardt"]),
    "negative noise": ('[sensors]\nspeed_noise_std = -1.0\n[[segments]]\nsurface = "snow"\n', ["sensors.speed_noise_std"]),
    "too many segments": ("".join('[[segments]]\nsurface = "snow"\nuntil_time = %d.0\n' % (i + 1) for i in range(8))
                          + '[[segments]]\nsurface = "snow"\n', ["at most 8"]),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_file_names_the_key(tmp_path, case):
    text, needles = BROKEN[case]
    with pytest.raises(ScenarioError) as info:
        scenario_from_file(write(tmp_path, text))
    msg = str(info.value)
    for needle in needles:
        assert needle in msg, (case, msg)


def test_every_problem_is_listed_at_once(tmp_path):
    text = ('v0 = 0\ncolour = 1\n[vehicle]\nradius = -1\n[[segments]]\nsurface = "lava"\n'
            '[[segments]]\nsurface = "snow"\nuntil_time = 2.0\n')
    with pytest.raises(ScenarioError) as info:
        scenario_from_file(write(tmp_path, text))
    err = info.value
    keys = ["v0", "colour", "vehicle.radius", "segments[0].surface", "segments[1].until_time"]
    assert len(err.problems) >= len(keys)
    for key in keys:
        assert any(p.startswith(key) for p in err.problems), (key, err.problems)


def test_unknown_name_or_missing_file():
    with pytest.raises(ValueError, match="neither a built-in name"):
        load_scenario("D-X-D")
    with pytest.raises(ValueError, match="no_such.toml"):
        load_scenario("no_such.toml")


def test_invalid_toml(tmp_path):
    with pytest.raises(ScenarioError, match="not valid TOML"):
        scenario_from_file(write(tmp_path, "v0 = = 3\n"))


def test_limit_schedule_agrees_with_one_surface():
    """The multi-segment schedule callable gives the single-surface limit when all segments are equal."""
    from optislip.cosim.metrics import limit

    one = paper_scenario("W")
    three = one.with_(name="W-W-W", segments=paper_scenario("W-D-W").segments[:1] * 0 + tuple(
        s.__class__(SURFACES["wet_asphalt"], until_time=s.until_time, surface="wet_asphalt")
        for s in paper_scenario("W-D-W").segments))
    d1, t1 = limit(one)
    d3, t3 = limit(three)
    assert math.isclose(d1, d3, rel_tol=1e-9) and math.isclose(t1, t3, rel_tol=1e-9)
    # and the closed form for one surface: (v0² − vs²)/(2 g μ*) within the integration error
    mu = SURFACES["wet_asphalt"].peak()[1]
    assert d1 == pytest.approx((80.0**2 - 1.0**2) / (2 * 9.81 * mu), rel=2e-3)


def test_example_files_are_valid():
    files = sorted((Path(__file__).resolve().parents[1] / "cosim" / "scenarios").glob("*.toml"))
    assert files
    for f in files:
        sc = scenario_from_file(f)
        assert sc.name and sc.segments
