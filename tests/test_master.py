"""The co-simulation master on the built FMUs: physics limit, NumPy reference, FMI 2 vs 3, couplings, errors."""

from __future__ import annotations

import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from optislip import cosim
from optislip.cosim.master import FMUCallError, Master, UnsafeArchiveError, load_fmu, safe_extract
from optislip.cosim.scenarios import paper_scenario, scenario_from_dict
from optislip.cosim.system import braking_system

CORE = ["quarter_car", "runway", "slip_controller"]


@pytest.fixture(scope="module")
def fmus2():
    from optislip.cosim.fmus import ensure_fmus

    return {k: Path(v) for k, v in ensure_fmus(CORE, 2).items()}


@pytest.fixture(scope="module")
def fmus3():
    from optislip.cosim.fmus import ensure_fmus

    return {k: Path(v) for k, v in ensure_fmus(CORE, 3).items()}


def short(name: str = "short", v0: float = 20.0, segments=None, **top) -> "cosim.scenarios.Scenario":
    segs = segments or [{"surface": "dry_asphalt", "until_time": 0.3}, {"surface": "snow", "until_distance": 12.0},
                        {"surface": "wet_asphalt"}]
    return scenario_from_dict({"name": name, "v0": v0, "segments": segs, **top})


@pytest.mark.parametrize("letter", ["D", "W", "S"])
def test_oracle_closed_loop_reaches_the_physics_limit(fmus2, letter):
    """Oracle SMC closed loop, full length (80 → 1 m/s), within 0.5 % of the limit distance."""
    sim = cosim.simulate(letter, controller="smc", estimator="oracle", fmi_version=2, fmus=fmus2)
    m = sim.metrics
    assert m["stopped"] is True
    assert m["rmse_slip_opt"] == 0.0  # the set-point is the plant's own λ*
    assert m["oracle_distance_m"] == m["stopping_distance_m"]
    assert abs(m["stopping_distance_m"] / m["limit_distance_m"] - 1) < 0.005, m
    # never better than the limit by more than the integration error
    assert m["stopping_distance_m"] > 0.999 * m["limit_distance_m"]


@pytest.mark.parametrize("controller", ["none", "pi", "smc"])
def test_master_matches_the_numpy_reference(fmus2, controller):
    """Same physics, independent implementations: FMU system under our master vs estimator.reference."""
    from optislip.estimator.reference import simulate_reference

    sc = short(segments=[{"surface": "wet_asphalt"}])
    tb = sc.brake_torque_request(controller)
    sim = cosim.simulate(sc, controller=controller, estimator="oracle", fmus=fmus2, oracle=False)
    ref = simulate_reference(sc.segments[0].friction, controller=controller, brake_request=tb, slip_ref=None,
                             v0=sc.v0, step=sc.step, stop_speed=sc.stop_speed, vehicle=sc.vehicle)
    n = min(len(ref["t"]), len(sim.t))
    assert abs(len(ref["t"]) - len(sim.t)) <= 1
    for ours, theirs, tol in (("plant.v", "v", 1e-6), ("plant.x", "x", 1e-5), ("plant.slip", "slip", 1e-5)):
        np.testing.assert_allclose(sim.signals[ours][: n - 1], ref[theirs][: n - 1], atol=tol, rtol=1e-6,
                                   err_msg=ours)
    assert sim.metrics["stopping_distance_m"] == pytest.approx(ref["x"][-1], rel=1e-4)


def test_fmi2_and_fmi3_systems_give_the_same_metrics(fmus2, fmus3):
    from optislip.cosim.fmus import ensure_fmus

    sc = short()
    cases = [("pi", "oracle"), ("smc", "oracle"), ("none", "oracle")]
    try:  # with an estimator FMU too (another part of the project builds it)
        fmus2 = {**fmus2, **ensure_fmus(["rls_estimator"], 2)}
        fmus3 = {**fmus3, **ensure_fmus(["rls_estimator"], 3)}
        cases += [("smc", "rls"), ("none", "rls")]
    except Exception:  # noqa: BLE001
        pass
    for controller, estimator in cases:
        m2 = cosim.simulate(sc, controller=controller, estimator=estimator, fmi_version=2, fmus=fmus2).metrics
        m3 = cosim.simulate(sc, controller=controller, estimator=estimator, fmi_version=3, fmus=fmus3).metrics
        assert (m2.pop("fmi_version"), m3.pop("fmi_version")) == (2, 3)
        assert m2 == m3, (controller, estimator)


def test_time_grid_record_growth_and_determinism(fmus2):
    sc = short()
    system = braking_system(sc, controller="smc", estimator="oracle", fmus=fmus2)
    a = Master(system, record=["plant.v", "plant.mu"]).run()
    b = Master(system, record=["plant.v", "plant.mu"], capacity=7).run()  # grows the record many times
    assert a.stopped and b.stopped
    np.testing.assert_array_equal(a.t, np.arange(a.steps + 1) * sc.step)  # t = k * step, never accumulated
    for key in a.signals:
        np.testing.assert_array_equal(a.signals[key], b.signals[key])
    # the last row is the first point with v below the stop speed
    v = a.signals["plant.v"]
    assert v[-1] < sc.stop_speed <= v[-2]


def test_surface_switches_reach_the_plant(fmus2):
    """The runway's segment in force (time end, then distance end) drives the plant's λ*."""
    sc = short()
    sim = cosim.simulate(sc, controller="smc", estimator="oracle", fmus=fmus2, oracle=False,
                         record=["runway.segment"])
    t, x, seg = sim.t, sim.signals["plant.x"], sim.signals["runway.segment"]
    lam = {k: sc.segments[k].friction.peak()[0] for k in range(3)}
    true = sim.signals["plant.slip_opt_true"]
    first_snow = int(np.argmax(seg >= 2))
    first_wet = int(np.argmax(seg >= 3))
    assert t[first_snow] == pytest.approx(0.3, abs=1.5 * sc.step)
    assert x[first_wet] >= 12.0 > x[first_wet - 1]
    assert true[5] == pytest.approx(lam[0]) and true[first_wet + 5] == pytest.approx(lam[2])
    assert true[(first_snow + first_wet) // 2] == pytest.approx(lam[1])


def test_jacobi_close_to_gauss_seidel(fmus2):
    sc = short()
    gs = cosim.simulate(sc, controller="smc", estimator="oracle", fmus=fmus2, oracle=False)
    ja = cosim.simulate(sc, controller="smc", estimator="oracle", fmus=fmus2, oracle=False, coupling="jacobi")
    d_gs, d_ja = gs.metrics["stopping_distance_m"], ja.metrics["stopping_distance_m"]
    assert ja.metrics["stopped"]
    assert d_ja == pytest.approx(d_gs, rel=0.02)
    # Jacobi feeds every input from the previous point: the trajectories are close but not the same
    n = min(len(gs.t), len(ja.t))
    assert not np.array_equal(gs.signals["plant.slip"][:n], ja.signals["plant.slip"][:n])


def test_fmu_error_names_fmu_call_and_time(fmus2):
    """A mid-run Error status (the plant refuses a negative torque) → FMUCallError naming FMU, call and time."""
    from optislip.cosim.system import Component, Connection, System, runway_start_values

    sc = short(segments=[{"magic_formula": {"B": 10.0, "C": 1.9, "D": 1.0, "E": 0.5}, "until_time": 0.05},
                         {"magic_formula": {"B": 10.0, "C": 1.9, "D": 1.0, "E": -2.0}}])
    # a deliberately wrong wiring: the runway's mf_E drives the plant's torque, negative from t = 0.05 s
    system = System("miswired", (Component("plant", fmus2["quarter_car"], {"v0": 20.0}),
                                 Component("runway", fmus2["runway"], runway_start_values(sc))),
                    (Connection(("plant", "x"), ("runway", "x")), Connection(("runway", "mf_E"), ("plant", "brake_torque"))),
                    order=("plant", "runway"))
    with pytest.raises(FMUCallError) as info:
        Master(system).run()
    msg = str(info.value)
    assert "plant (quarter_car" in msg and "fmi2SetReal returned Error" in msg and "t = 0.05 s" in msg, msg
    # the process and the master are fine afterwards
    assert Master(braking_system(short(), controller="smc", estimator="oracle", fmus=fmus2)).run().stopped


def test_bad_parameter_is_refused_at_initialisation(fmus2):
    sc = short()
    system = braking_system(sc, controller="smc", estimator="oracle", fmus=fmus2)
    comps = tuple(replace(c, start_values={**c.start_values, "mass": 0.0}) if c.name == "plant" else c
                  for c in system.components)
    with pytest.raises(FMUCallError, match=r"plant \(quarter_car.*setting mass = 0.0 failed"):
        Master(replace(system, components=comps)).run()


def test_unknown_variable_in_record(fmus2):
    system = braking_system(short(), controller="smc", estimator="oracle", fmus=fmus2)
    with pytest.raises(ValueError, match="no variable 'warp_speed'"):
        Master(system, record=["plant.warp_speed"]).run()


@pytest.mark.parametrize("entry", ["../evil.txt", "/abs/evil.txt", "binaries/../../evil.txt"])
def test_unsafe_archive_entries_are_refused(tmp_path, entry):
    archive = tmp_path / "bad.fmu"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("modelDescription.xml", "<x/>")
        zf.writestr(entry, "pwned")
    dest = tmp_path / "a" / "b" / "out"
    with pytest.raises(UnsafeArchiveError, match="refused entry"):
        safe_extract(archive, dest)
    assert not (tmp_path / "evil.txt").exists() and not (tmp_path / "a" / "evil.txt").exists()
    assert not dest.exists()  # nothing extracted at all
    with pytest.raises(UnsafeArchiveError):
        load_fmu(archive)


def test_symlink_entry_is_refused(tmp_path):
    archive = tmp_path / "link.fmu"
    with zipfile.ZipFile(archive, "w") as zf:
        info = zipfile.ZipInfo("resources/link")
        info.external_attr = (0o120777 << 16)
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(UnsafeArchiveError, match="symbolic link"):
        safe_extract(archive, tmp_path / "out")


def test_paper_scenario_default_system_shape(fmus2):
    system = braking_system(paper_scenario("D-S-D"), controller="pi", estimator="oracle", fmus=fmus2)
    assert system.order == ("plant", "runway", "controller")
    runway = system.component("runway").start_values
    assert runway["n_segments"] == 3 and runway["seg1_end_kind"] == 1 and runway["seg2_end"] == 4.0
    assert system.component("controller").start_values["mode"] == 1


def test_sensors_and_vehicle_reach_the_fmus(fmus2):
    """[sensors] sets the plant's seeded noise; [vehicle] sets the plant and the estimator's inversion alike."""
    noisy = short(sensors={"speed_noise_std": 0.05, "wheel_speed_noise_std": 0.2, "seed": 3},
                  segments=[{"surface": "wet_asphalt"}])
    a = cosim.simulate(noisy, controller="smc", estimator="oracle", fmus=fmus2, oracle=False)
    b = cosim.simulate(noisy, controller="smc", estimator="oracle", fmus=fmus2, oracle=False)
    dv = a.signals["plant.v_meas"] - a.signals["plant.v"]
    dw = a.signals["plant.omega_meas"] - a.signals["plant.omega"]
    assert 0.04 < dv.std() < 0.06 and 0.15 < dw.std() < 0.25
    np.testing.assert_array_equal(a.signals["plant.v_meas"], b.signals["plant.v_meas"])  # seeded
    heavy = short(vehicle={"mass": 2000.0, "radius": 0.35}, segments=[{"surface": "wet_asphalt"}])
    system = braking_system(heavy, controller="smc", estimator="rls", fmus=fmus2)
    for name in ("plant", "estimator"):
        sv = system.component(name).start_values
        assert (sv["mass"], sv["radius"], sv["inertia"]) == (2000.0, 0.35, 0.45)
