"""Aircraft rollouts end to end (cosim/rollout.py): JSBSim with the project's wheel, slip_controller and
estimator FMUs per braked gear, short runs of a few seconds; FMI 2 and FMI 3 give the same result."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("jsbsim")

from optislip import fmu_sources  # noqa: E402
from optislip.common.friction import get_surface  # noqa: E402
from optislip.cosim.scenarios import ScenarioError, load_scenario, scenario_from_dict  # noqa: E402

if "wheel" not in fmu_sources.model_names():
    pytest.skip("the wheel FMU (fmu_sources/wheel) is not in this tree", allow_module_level=True)

from optislip.cosim.rollout import run_rollout  # noqa: E402


@pytest.fixture(scope="module")
def fmus():
    from optislip.cosim.fmus import ensure_fmus

    return {v: ensure_fmus(["wheel", "slip_controller", "slip_estimator"], v) for v in (2, 3)}


def short(name: str, fmus, seconds: float = 2.0, **kw):
    v = kw.pop("fmi_version", 2)
    return run_rollout(load_scenario(name), fmi_version=v, fmus=fmus[v], max_time=seconds, **kw)


def test_oracle_rollout_tracks_the_optimal_slip_and_decelerates(fmus):
    run = short("737-D", fmus, 3.0, controller="pi", estimator="oracle")
    s = run.signals
    assert run.t[-1] == pytest.approx(3.0)
    assert np.all(np.diff(s["speed"]) < 0.0)  # braking from the first step
    late = run.t > 1.0
    for g in (0, 1):
        assert np.mean(np.abs(s[f"slip[{g}]"][late] - s[f"slip_opt_true[{g}]"][late])) < 0.03
        lam_star, _ = get_surface("dry_asphalt").peak()
        assert s[f"slip_opt_true[{g}]"][-1] == pytest.approx(lam_star, abs=1e-6)
    # deceleration well above the stock brakes' 0.8 coefficient would need more than the tyre can give
    decel = (s["speed"][0] - s["speed"][-1]) / run.t[-1]
    assert 3.0 < decel < 12.0


def test_tyre_force_is_mu_of_slip_times_the_load_from_jsbsim(fmus):
    """Independent check of the wheel's force: the NumPy Burckhardt curve at the recorded slip."""
    run = short("737-W", fmus, 2.0, controller="smc", estimator="oracle")
    s, n_w = run.signals, load_scenario("737-W").aircraft.braked_wheels
    curve = get_surface("wet_asphalt")
    for g in (0, 1):
        mu_np = np.asarray(curve.mu(np.clip(s[f"slip[{g}]"], 0.0, 1.0)))
        sel = run.t > 0.2
        assert np.allclose(s[f"mu[{g}]"][sel], mu_np[sel], atol=2e-3)
        fx_expected = n_w * s[f"mu[{g}]"][:-1] * s[f"normal_force[{g}]"][:-1]
        rel = np.abs(s[f"fx[{g}]"][1:] - fx_expected) / np.maximum(fx_expected, 1.0)
        assert np.median(rel[200:]) < 0.02


def test_fmi2_and_fmi3_give_the_same_rollout(fmus):
    a = short("737-D-W-D", fmus, 1.5, controller="pi", estimator="mlp", fmi_version=2)
    b = short("737-D-W-D", fmus, 1.5, controller="pi", estimator="mlp", fmi_version=3)
    assert a.signals.keys() == b.signals.keys()
    for k in a.signals:
        assert np.array_equal(a.signals[k], b.signals[k]), k


@pytest.mark.parametrize("estimator", ["mlp", "oracle", "fixed"])
def test_the_c_kernel_and_the_python_loop_give_the_same_rollout(fmus, estimator):
    """The FMU calls of a step in cosim.native's kernel, or from Python: bit for bit the same run."""
    a = short("737-D-W-D", fmus, 1.0, controller="smc", estimator=estimator, backend="python")
    b = short("737-D-W-D", fmus, 1.0, controller="smc", estimator=estimator, backend="native")
    assert a.metrics["backend"] == "python" and b.metrics["backend"] == "native"
    for k in a.signals:
        assert np.array_equal(a.signals[k], b.signals[k]), k


def test_split_runway_gives_each_gear_its_surface_and_holds_the_heading(fmus):
    run = short("A320-split", fmus, 3.0, controller="pi", estimator="oracle")
    s = run.signals
    dry, wet = get_surface("dry_asphalt").peak()[0], get_surface("wet_asphalt").peak()[0]
    assert s["slip_opt_true[0]"][-1] == pytest.approx(dry, abs=1e-6)
    assert s["slip_opt_true[1]"][-1] == pytest.approx(wet, abs=1e-6)
    assert s["fx[0]"][-1] > 1.1 * s["fx[1]"][-1]  # the dry side brakes harder


def test_surface_changes_by_distance(fmus):
    run = short("737-D-W-D", fmus, 3.0, controller="pi", estimator="oracle")
    s = run.signals
    before = s["distance"] < 150.0
    assert before.any() and (~before).any()
    dry, wet = get_surface("dry_asphalt").peak()[0], get_surface("wet_asphalt").peak()[0]
    assert np.allclose(s["slip_opt_true[0]"][before][5:], dry, atol=1e-6)
    assert np.allclose(s["slip_opt_true[0]"][~before][5:], wet, atol=1e-6)


def test_the_normal_force_connection_changes_the_estimate(fmus):
    on = short("737-D", fmus, 2.0, controller="pi", estimator="mlp", normal_force=True)
    off = short("737-D", fmus, 2.0, controller="pi", estimator="mlp", normal_force=False)
    assert not np.array_equal(on.signals["slip_ref[0]"], off.signals["slip_ref[0]"])
    assert on.metrics["normal_force_connected"] and not off.metrics["normal_force_connected"]


def test_fixed_target_and_stock_references(fmus):
    fixed = short("737-S", fmus, 2.0, controller="pi", estimator="fixed")
    assert np.all(fixed.signals["slip_ref[0]"] == 0.10)
    stock = run_rollout(load_scenario("737-D"), controller="stock", max_time=2.0)
    assert math.isnan(stock.metrics["rmse_slip_opt"][0]) and stock.metrics["controller"] == "stock"
    lo, hi = stock.metrics["normal_load_range_n"][0]
    assert 0 < lo < hi


def test_bad_choices_are_refused(fmus):
    sc = load_scenario("737-D")
    with pytest.raises(ValueError, match="controller"):
        run_rollout(sc, controller="none")
    with pytest.raises(ValueError, match="estimator"):
        run_rollout(sc, estimator="../x.so")
    with pytest.raises(ValueError, match="no \\[aircraft\\] table"):
        run_rollout(load_scenario("D"), controller="pi")


def test_the_aircraft_tables_controller_gains_reach_the_controller(fmus):
    from optislip.cosim.scenarios.aircraft import builtin_aircraft_dict

    data = builtin_aircraft_dict("737-D")
    data["aircraft"].update(kp=10.0, ki=200.0, smc_eps=0.05)   # the quarter car's gains
    car_gains = scenario_from_dict(data)
    assert (car_gains.aircraft.kp, car_gains.aircraft.ki, car_gains.aircraft.smc_eps) == (10.0, 200.0, 0.05)
    for controller, key in (("pi", "kp"), ("smc", "smc_eps")):
        table = run_rollout(car_gains, controller=controller, estimator="oracle", fmus=fmus[2], max_time=1.0)
        default = short("737-D", fmus, 1.0, controller=controller, estimator="oracle")
        override = short("737-D", fmus, 1.0, controller=controller, estimator="oracle",
                         controller_params={"kp": 10.0, "ki": 200.0, "smc_eps": 0.05})
        assert np.array_equal(table.signals["brake_torque[0]"], override.signals["brake_torque[0]"])
        assert not np.array_equal(table.signals["brake_torque[0]"], default.signals["brake_torque[0]"])
        if controller == "smc":  # the wider boundary layer damps the onset: it rings far less after 0.6 s
            late = default.t > 0.6
            ring = {n: np.std(r.signals["slip[0]"][late] - r.signals["slip_opt_true[0]"][late])
                    for n, r in (("default", default), ("car", table))}
            assert ring["default"] < 0.1 * ring["car"], ring


def test_the_estimator_reads_the_wheels_torque_as_a_continuous_signal(fmus):
    # the wheel's brake_torque output is the actuator's state: read as held over the step its error moves with
    # the slip and, on snow's flat post-peak curve, the estimate climbs to several times lambda* (docs/aircraft.md)
    runs = {held: short("737-S", fmus, 3.0, controller="pi", estimator="mlp",
                        estimator_params={"brake_torque_continuous": False} if held else None)
            for held in (False, True)}
    late = runs[False].t > 1.0
    lam_star = runs[False].signals["slip_opt_true[0]"][-1]
    for g in (0, 1):
        assert abs(np.mean(runs[False].signals[f"slip_ref[{g}]"][late]) - lam_star) < 0.01
        assert np.mean(runs[True].signals[f"slip_ref[{g}]"][late]) > 2.0 * lam_star


def test_aircraft_table_problems_are_listed_together():
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict({"aircraft": {"model": "../737", "wheel_radius": -1, "reverse_thrust": "yes",
                                         "seed": 1.5, "kp": -3.0, "smc_eps": 0.0}, "segments": [{"surface": "snow"}],
                            "right_segments": [{"burckhardt": [1, 2]}]})
    text = str(err.value)
    for key in ("aircraft.model", "aircraft.wheel_radius", "aircraft.reverse_thrust", "aircraft.seed",
                "aircraft.kp", "aircraft.smc_eps", "right_segments[0]"):
        assert key in text
    with pytest.raises(ScenarioError, match="right_segments: only for an aircraft"):
        scenario_from_dict({"segments": [{"surface": "snow"}], "right_segments": [{"surface": "snow"}]})


@pytest.mark.slow  # two full rollouts (the run and its oracle): ~6 s of CPU, 25 s on the loaded CI machine
def test_simulate_command_runs_an_aircraft_scenario(fmus, tmp_path, capsys):
    import json

    from optislip.cosim.cli import main

    assert main(["simulate", "A320-D", "--controller", "smc", "--estimator", "rls", "--json",
                 "--out", str(tmp_path)]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["stopped"] and m["aircraft"] == "A320" and m["estimator"] == "rls"
    assert m["oracle_distance_m"] > 0 and m["gap_to_oracle"] == pytest.approx(
        m["stopping_distance_m"] / m["oracle_distance_m"] - 1)
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".json", ".png"]
    assert main(["simulate", "A320-D", "--controller", "none"]) != 0  # no open loop for an aircraft


@pytest.mark.slow  # five full rollouts
def test_aircraft_campaign_writes_the_table_json_and_plots(fmus, tmp_path):
    import json

    from optislip.cosim.aircraft_campaign import VARIANTS, run_aircraft_campaign

    rows = run_aircraft_campaign(["737-D"], out_dir=tmp_path, controllers=("pi",), log=None)
    assert [r["variant"] for r in rows] == ["stock"] + [v[0] for v in VARIANTS]
    oracle = next(r for r in rows if r["variant"] == "oracle")
    assert oracle["gap_to_oracle"] == 0.0
    for r in rows:
        assert r["gap_to_oracle"] == pytest.approx(r["stopping_distance_m"] / oracle["stopping_distance_m"] - 1)
    table = (tmp_path / "aircraft_table.md").read_text()
    assert table.count("| 737-D |") == len(rows)
    assert len(json.loads((tmp_path / "aircraft_metrics.json").read_text())) == len(rows)
    assert sorted(p.name for p in (tmp_path / "aircraft").glob("*.png")) == ["737-D_pi_mlp.png", "737-D_pi_oracle.png"]


def test_a_rollout_that_does_not_stop_by_t_max_is_an_error(fmus):
    from optislip.cosim.master import RunNotStoppedError

    data = {"name": "short", "t_max": 1.0, "aircraft": {"model": "737"}, "segments": [{"surface": "snow"}]}
    with pytest.raises(RunNotStoppedError, match="t_max"):
        run_rollout(scenario_from_dict(data), controller="pi", estimator="oracle", fmus=fmus[2])
    with pytest.raises(ScenarioError, match="step: an aircraft rollout"):
        scenario_from_dict(dict(data, step=0.05))
