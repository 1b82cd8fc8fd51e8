"""A small campaign: tables, plots, runs.csv consistent with ``simulate``, local workers equal serial."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from optislip import cosim
from optislip.cosim.campaign import resolve_scenarios
from optislip.cosim.metrics import json_safe

pytestmark = pytest.mark.slow  # > 10 s (pytest --durations)

SCENARIOS = {
    "DS": 'name = "D-S-short"\nv0 = 12.0\n[[segments]]\nsurface = "dry_asphalt"\nuntil_time = 0.4\n'
          '[[segments]]\nsurface = "snow"\n',
    "W": 'name = "W-short"\nv0 = 12.0\n[[segments]]\nsurface = "wet_asphalt"\n',
}
COMPARED = ("rmse_slip_opt", "stopping_distance_m", "braking_time_s", "oracle_distance_m", "limit_distance_m")


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("scenarios")
    for key, text in SCENARIOS.items():
        (d / f"{key}.toml").write_text(text)
    return d


@pytest.fixture(scope="module")
def estimators() -> tuple[str, ...]:
    """The paper's estimators; without the shipped MLP model (another part of the project) RLS and oracle."""
    from optislip.cosim.fmus import ensure_fmus

    found = []
    for name, fmu in (("mlp", "slip_estimator"), ("rls", "rls_estimator")):
        try:
            ensure_fmus([fmu], 2)
            found.append(name)
        except Exception:  # noqa: BLE001
            pass
    if not found:
        pytest.skip("no estimator FMU buildable yet")
    return (*found, "oracle")


@pytest.fixture(scope="module")
def serial(scenario_dir, estimators, tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    res = cosim.run_campaign(str(scenario_dir), workers=1, out_dir=out, progress=False, estimators=estimators)
    return out, res


def _clean(runs):
    """Runs without wall times, NaN → None (NaN == NaN is false)."""
    return [json_safe({k: v for k, v in r.items() if k != "wall_s"}) for r in runs]


def test_campaign_writes_tables_and_plots(serial, estimators):
    out, res = serial
    names = {p.name for p in out.iterdir()}
    assert {"runs.csv", "table2.md", "table3.md", "fig3_open_loop.png", "fig4_closed_loop_pi.png",
            "fig4_closed_loop_smc.png"} <= names
    assert not [n for n in names if n.startswith(".")]  # atomic writes leave no temp files
    for png in out.glob("*.png"):
        assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 20_000
    # 2 scenarios x (open loop MLP, RLS + PI and SMC x MLP, RLS, oracle)
    est = [e for e in estimators if e != "oracle"]
    expected = {("none", e) for e in est} | {(c, e) for c in ("pi", "smc") for e in estimators}
    assert len(res.runs) == 2 * len(expected)
    with (out / "runs.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(res.runs)
    assert {(r["controller"], r["estimator"]) for r in rows} == expected
    t3 = (out / "table3.md").read_text()
    r = next(r for r in res.runs if (r["scenario"], r["controller"], r["estimator"]) == ("W-short", "smc", est[0]))
    assert f"{r['stopping_distance_m']:.1f}" in t3 and f"{r['rmse_slip_opt']:.4f}" in t3
    t2 = (out / "table2.md").read_text()
    assert "| W-short |" in t2 and "| D-S-short |" in t2


def test_campaign_numbers_equal_simulate(serial, scenario_dir, estimators):
    out, res = serial
    with (out / "runs.csv").open() as fh:
        rows = {(r["scenario"], r["controller"], r["estimator"]): r for r in csv.DictReader(fh)}
    est = [e for e in estimators if e != "oracle"]
    # the open-loop run of the last estimator is scored as an observer beside the first: check both
    for path, controller, estimator in ((scenario_dir / "DS.toml", "smc", est[-1]),
                                        (scenario_dir / "DS.toml", "none", est[0]),
                                        (scenario_dir / "DS.toml", "none", est[-1]),
                                        (scenario_dir / "W.toml", "pi", "oracle")):
        m = cosim.simulate(path, controller=controller, estimator=estimator).metrics
        row = rows[(m["scenario"], controller, estimator)]
        for key in COMPARED:
            assert float(row[key]) == m[key], (path.name, controller, estimator, key)


def test_local_workers_equal_serial(serial, scenario_dir, tmp_path, estimators):
    _, res = serial
    par = cosim.run_campaign(str(scenario_dir), workers=2, out_dir=tmp_path, progress=False, estimators=estimators)
    assert _clean(par.runs) == _clean(res.runs)


def test_scenario_specs(scenario_dir):
    assert [s.name for s in resolve_scenarios("paper")][:3] == ["D", "W", "S"]
    assert [s.name for s in resolve_scenarios("D,S-W-D")] == ["D", "S-W-D"]
    assert [s.name for s in resolve_scenarios(str(scenario_dir))] == ["D-S-short", "W-short"]
    with pytest.raises(ValueError, match="unique"):
        resolve_scenarios("D,D")
    with pytest.raises(ValueError, match="controllers must be pi or smc"):
        cosim.run_campaign("D", controllers=("none",), out_dir="unused")


def test_a_jacobi_campaign_equals_jacobi_simulate_and_says_so(scenario_dir, estimators, tmp_path):
    """``coupling="jacobi"`` (``optislip campaign --coupling jacobi``): every run is our master's Jacobi run of
    ``simulate``, its rows say so, Table III names the coupling, and the numbers differ from Gauss-Seidel's."""
    est = [e for e in estimators if e != "oracle"]
    res = cosim.run_campaign(str(scenario_dir / "W.toml"), workers=1, out_dir=tmp_path, progress=False,
                             estimators=(est[0], "oracle"), controllers=("pi",), open_loop=False, coupling="jacobi")
    assert {r["coupling"] for r in res.runs} == {"jacobi"}
    for r in res.runs:
        m = cosim.simulate(scenario_dir / "W.toml", controller="pi", estimator=r["estimator"], coupling="jacobi").metrics
        assert r["stopping_distance_m"] == m["stopping_distance_m"]
        gs = cosim.simulate(scenario_dir / "W.toml", controller="pi", estimator=r["estimator"]).metrics
        assert r["stopping_distance_m"] != gs["stopping_distance_m"]
    assert "Our runs: jacobi coupling" in (tmp_path / "table3.md").read_text()
    with (tmp_path / "runs.csv").open() as fh:
        assert {row["coupling"] for row in csv.DictReader(fh)} == {"jacobi"}
    with pytest.raises(ValueError, match=r"coupling must be 'gauss-seidel' or 'jacobi', got 'seidel'"):
        cosim.run_campaign(str(scenario_dir / "W.toml"), out_dir=tmp_path / "x", coupling="seidel")
