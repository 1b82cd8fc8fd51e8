"""Tabulated friction curves: friction_table.h in the quarter_car FMU against its NumPy twin, the checks
of both, measured curves in scenarios (CSV and inline), and the acceptance figure of issue 17."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from optislip import cosim, fmu_sources
from optislip.common.curve_csv import CurveCsvError, read_curve_csv
from optislip.common.friction import SURFACES, TABLE_MAX_POINTS, MagicFormula, Tabulated, table_problems
from optislip.cosim import build
from optislip.cosim.fmus import ensure_fmus
from optislip.cosim.scenarios import MAX_TABLES, Scenario, ScenarioError, Segment, scenario_from_file
from optislip.cosim.system import braking_system, plant_table_values
from optislip.estimator.reference import simulate_batch, simulate_reference

from harness.slave import FMICallException, Slave

VERSIONS = (2, 3)
DRY = SURFACES["dry_asphalt"]


def sampled(curve, n: int = 40) -> Tabulated:
    """``curve`` sampled at n uniform slips on [0, 1] (the acceptance table of issue 17)."""
    s = np.linspace(0.0, 1.0, n)
    return Tabulated(tuple(s), tuple(curve.mu(s)), source=f"{n} points")


def random_table(rng: np.random.Generator) -> Tabulated:
    """A random valid table: 2..64 points, plateaus, a peak anywhere, a first slip at 0 or not."""
    n = int(rng.integers(2, TABLE_MAX_POINTS + 1))
    s = np.sort(rng.choice(np.arange(1, 2000), size=n, replace=False)) / 2000.0
    if rng.random() < 0.5:
        s[0] = 0.0
    k = int(rng.integers(0, n))
    steps = rng.random(n) * (rng.random(n) > 0.2)  # some zero steps: plateaus
    mu = np.empty(n)
    mu[k] = 0.5 + rng.random()
    for i in range(k - 1, -1, -1):
        mu[i] = max(mu[i + 1] - 0.3 * steps[i], 0.0)
    for i in range(k + 1, n):
        mu[i] = max(mu[i - 1] - 0.2 * steps[i], 0.0)
    return Tabulated(tuple(s), tuple(mu))


@pytest.fixture(scope="module")
def plants() -> dict[int, Path]:
    return {v: ensure_fmus(["quarter_car"], v)["quarter_car"] for v in VERSIONS}


@pytest.fixture(scope="module")
def wheels() -> dict[int, Path]:
    return {v: ensure_fmus(["wheel"], v)["wheel"] for v in VERSIONS}


def _table_params(table: Tabulated, **extra) -> dict:
    params = {"friction_model": 2, "table_index": 1.0}
    params.update(plant_table_values([table]))
    params.update(extra)
    return params


def _probe(plant: Path, table: Tabulated, slips: np.ndarray) -> np.ndarray:
    """(slip, mu, slip_opt_true, mu_opt_true) of the plant at initialisation, one instance per slip0."""
    out = []
    for lam in slips:
        p = Slave(plant, "plant")
        p.init(_table_params(table, v0=30.0, slip0=float(lam)))
        out.append(p.get("slip", "mu", "slip_opt_true", "mu_opt_true"))
        p.close()
    return np.array(out)


# ---------------------------------------------------------------------------------------------------------
# The NumPy twin on its own


def test_interpolant_is_monotone_on_each_side_and_peaks_at_the_peak_point():
    rng = np.random.default_rng(1)
    x = np.linspace(-0.1, 1.1, 20001)
    for _ in range(50):
        t = random_table(rng)
        mu = t.mu(x)
        lam_star, mu_star = t.peak()
        assert mu.max() <= mu_star + 1e-15
        left, right = x <= lam_star, x >= lam_star
        assert np.all(np.diff(mu[left]) >= -1e-15) and np.all(np.diff(mu[right]) <= 1e-15)
        # it passes through its points, and mu(0) = 0 when the table starts after 0
        assert np.allclose(t.mu(np.array(t.slip_points)), t.mu_points, rtol=0, atol=1e-15)
        assert t.mu(0.0) == (t.mu_points[0] if t.slip_points[0] == 0.0 else 0.0)
        assert t.mu(1.5) == t.mu_points[-1] and t.dmu(1.5) == 0.0


def test_slope_is_the_derivative_and_scalar_equals_vectorised():
    t = random_table(np.random.default_rng(2))
    lam = np.linspace(0.001, 0.999, 400)
    e = 1e-7
    numeric = (t.mu(lam + e) - t.mu(lam - e)) / (2 * e)
    assert np.max(np.abs(numeric - t.dmu(lam))) < 1e-5 * max(1.0, np.max(np.abs(t.dmu(lam))))
    for x in lam[::7]:
        assert t.mu_dmu(float(x)) == (t.mu(x), t.dmu(x))


def test_burckhardt_sampled_at_40_points_is_close_and_its_peak_is_a_sample():
    t = sampled(DRY)
    x = np.linspace(0.0, 1.0, 10001)
    err = np.abs(t.mu(x) - DRY.mu(x))
    assert err[x >= 0.1].max() < 2e-3 and err.max() < 0.04  # the steep rise near 0 is the worst interval
    lam, mu = t.peak()
    assert lam in t.slip_points and abs(lam - DRY.peak()[0]) <= 0.5 / 39 and abs(mu - DRY.peak()[1]) < 1e-3


@pytest.mark.parametrize("slip,mu,reason", [
    ([0.0, 0.2, 0.1, 0.3], [0.0, 0.5, 0.4, 0.3], "slip must be strictly increasing"),
    ([0.0, 0.1, 0.1, 0.3], [0.0, 0.5, 0.4, 0.3], "slip must be strictly increasing"),
    ([0.0, 0.1, 0.2, 0.3], [0.0, 0.5, -0.1, 0.3], "mu must be >= 0"),
    ([0.0, 0.1, 0.2, 0.3, 0.4], [0.0, 0.5, 0.3, 0.4, 0.2], "more than one peak: mu rises after"),
    ([0.0, 0.1, 0.2, 0.3, 0.4], [0.0, 0.4, 0.3, 0.5, 0.2], "more than one peak: mu falls before"),
    ([0.0, 0.1, float("nan"), 0.3], [0.0, 0.5, 0.4, 0.3], "finite"),
    ([0.0, 0.1, 0.2, 0.3], [0.0, float("inf"), 0.4, 0.3], "finite"),
    ([0.0, 0.1, 0.2, 1.3], [0.0, 0.5, 0.4, 0.3], "slip must lie in [0, 1]"),
    ([0.0, 0.1, 0.2, 0.3], [0.0, 3.5, 0.4, 0.3], "mu must be <= 3"),
    ([0.1], [0.5], "expected 2 to 64 points"),
    (list(np.linspace(0, 1, 65)), [0.1] * 65, "expected 2 to 64 points"),
])
def test_bad_tables_are_refused_with_the_reason(slip, mu, reason):
    problems = table_problems(slip, mu)
    assert problems and reason in problems[0], problems
    with pytest.raises(ValueError, match="tabulated friction curve"):
        Tabulated(tuple(slip), tuple(mu))


def test_plateaus_are_one_peak():
    """A flat top and flat flanks are allowed; the peak is the first point of the largest mu."""
    t = Tabulated((0.0, 0.1, 0.2, 0.3, 0.4, 0.5), (0.0, 0.6, 0.6, 0.6, 0.4, 0.4))
    assert t.peak() == (0.1, 0.6)
    x = np.linspace(0.1, 0.3, 101)
    assert np.max(np.abs(t.mu(x) - 0.6)) <= 2e-16  # flat up to rounding


# ---------------------------------------------------------------------------------------------------------
# C (through the quarter_car FMU) against NumPy


@pytest.mark.parametrize("v", VERSIONS)
def test_fmu_mu_and_peak_equal_the_numpy_twin(plants, v):
    rng = np.random.default_rng(3)
    tables = [sampled(DRY), sampled(MagicFormula(10.0, 1.9, 1.0, 0.97), 17)] + [random_table(rng) for _ in range(4)]
    worst = 0.0
    for t in tables:
        got = _probe(plants[v], t, np.concatenate([[0.0, 1.0], rng.random(30), np.array(t.slip_points[:5])]))
        worst = max(worst, float(np.max(np.abs(got[:, 1] - t.mu(got[:, 0])))))
        assert np.all(got[:, 2] == t.peak()[0]) and np.all(got[:, 3] == t.peak()[1])
    assert worst <= 1e-12, worst


@pytest.mark.parametrize("v", VERSIONS)
def test_fmu_closed_loop_equals_the_reference_plant(v):
    """PI with the oracle set-point on a 40-point dry table: FMU run vs estimator/reference.py (model 2)."""
    t = sampled(DRY)
    sc = Scenario(name="T", segments=(Segment(t),), v0=30.0)
    sim = cosim.simulate(sc, controller="pi", estimator="oracle", fmi_version=v, oracle=False)
    ref = simulate_reference(t, controller="pi", brake_request=sc.brake_torque_request("pi"), v0=30.0)
    d_fmu, d_ref = sim.metrics["stopping_distance_m"], float(ref["x"][-1])
    assert abs(d_fmu - d_ref) <= 1e-6 * d_ref, (d_fmu, d_ref)
    assert sim.run.steps == len(ref["t"]) - 1


def _refusal(plant: Path, params: dict) -> str:
    p = Slave(plant, "plant")
    try:
        with pytest.raises(FMICallException):
            p.init(params)
        return p.last_error()
    finally:
        p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_fmu_refuses_what_python_refuses_naming_table_and_point(plants, v):
    """Random tables, half of them broken: the FMU refuses exactly those table_problems refuses, at exit of
    initialization, with the message of the C twin (the same words) naming the table and the point."""
    rng = np.random.default_rng(4)
    checked = refused = 0
    for i in range(60):
        t = random_table(rng)
        slip, mu = list(t.slip_points), list(t.mu_points)
        if i % 2 and len(slip) > 2:
            j = int(rng.integers(0, len(slip)))
            kind = i % 8
            if kind == 1:
                mu[j] = -0.01
            elif kind == 3:
                slip[j] = slip[j - 1] if j else -0.1
            elif kind == 5:
                mu[j] = float("nan")
            else:
                mu[j] = mu[j] + 0.3 if 0 < j < len(mu) - 1 else mu[j]
        problems = table_problems(slip, mu)
        k = int(rng.integers(1, 5))
        params = {"friction_model": 2, "table_index": float(k), f"table{k}_points": len(slip)}
        params.update({f"table{k}_slip_{n}": s for n, s in enumerate(slip, 1)})
        params.update({f"table{k}_mu_{n}": m for n, m in enumerate(mu, 1)})
        p = Slave(plants[v], "plant")
        try:
            p.init(params)
            ok = True
        except FMICallException:
            ok = False
        message = p.last_error()
        p.close()
        assert ok == (not problems), (problems, message)
        checked += 1
        if problems:
            refused += 1
            point, reason = problems[0].split(": ", 1)
            assert f"table {k}, {point.split(' (')[0]}" in message and reason.split(" (mu = ")[0] in message, \
                (problems[0], message)
    assert checked == 60 and refused >= 10


@pytest.mark.parametrize("v", VERSIONS)
def test_fmu_refusals_of_counts_and_indices(plants, v):
    t = sampled(DRY, 8)
    assert "table1_points" in _refusal(plants[v], _table_params(t, table1_points=65))  # framework range
    assert "table 1 (parameter table1_points = 1): expected 2 to 64 points" in _refusal(
        plants[v], _table_params(t, table1_points=1))
    assert "no table is given" in _refusal(plants[v], {"friction_model": 2})
    assert "input table_index = 2" in _refusal(plants[v], _table_params(t, table_index=2.0))
    assert "input table_index = 1.5" in _refusal(plants[v], _table_params(t, table_index=1.5))
    # a broken table is refused even when the plant runs Burckhardt (it could be switched to later)
    assert "table 1, point 3" in _refusal(plants[v], _table_params(t, friction_model=0, table1_mu_4=-1.0))


@pytest.mark.parametrize("v", VERSIONS)
def test_wheel_fmu_takes_the_same_tables(wheels, v):
    """The wheel FMU has quarter_car's table parameters and table_index input: mu, fx and the peak are the
    NumPy twin's, and a broken table is refused with the same message."""
    rng = np.random.default_rng(5)
    t = random_table(rng)
    worst = 0.0
    for lam in rng.random(20):
        w = Slave(wheels[v], "wheel")
        w.init(_table_params(t, v_ground=40.0, normal_force=50000.0, omega0=40.0 * (1.0 - lam) / 0.5, radius=0.5))
        slip, mu, fx, peak = w.get("slip", "mu", "fx", "slip_opt_true")
        w.close()
        worst = max(worst, abs(mu - float(t.mu(slip))))
        assert fx == mu * 50000.0 and peak == t.peak()[0]
    assert worst <= 1e-12, worst
    bad = _table_params(t, table1_mu_2=-0.5)
    w = Slave(wheels[v], "wheel")
    with pytest.raises(FMICallException):
        w.init(bad)
    assert "wheel: table 1, point 1 (table1_slip_2" in w.last_error() and "mu must be >= 0" in w.last_error()
    w.close()


# ---------------------------------------------------------------------------------------------------------
# Acceptance: a Burckhardt curve sampled at 40 points reproduces the analytic stopping distance within 1 %


@pytest.mark.parametrize("controller", ["pi", "smc", "none"])
def test_acceptance_40_point_burckhardt_stopping_distance_within_1_percent(controller):
    """dry asphalt, 40 uniform slips on [0, 1], v0 = 80 m/s, the oracle set-point (open loop: the default
    torque of the curve's own peak). Measured: +0.019 % (PI), +0.045 % (SMC), +0.048 % (open loop)."""
    runs = [cosim.simulate(Scenario(name=n, segments=(Segment(c),)), controller=controller, estimator="oracle",
                           oracle=False).metrics["stopping_distance_m"] for n, c in (("A", DRY), ("T", sampled(DRY)))]
    assert abs(runs[1] - runs[0]) <= 0.01 * runs[0], runs
    assert runs[1] != runs[0]  # the table is a different curve, not the analytic one passed through


# ---------------------------------------------------------------------------------------------------------
# Scenarios: measured curves


def _write_curve(path: Path, curve, slips) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("slip,mu\n" + "".join(f"{s:.6f},{float(curve.mu(s)):.6f}\n" for s in slips))


SCENARIO = """
name = "measured"
v0 = 25.0
[[segments]]
curve = "curves/dry.csv"
until_time = 0.5
[[segments]]
table = {{ slip = {slip}, mu = {mu} }}
"""


@pytest.fixture()
def measured_file(tmp_path) -> Path:
    _write_curve(tmp_path / "curves" / "dry.csv", DRY, np.linspace(0.0, 1.0, 30))
    wet = sampled(SURFACES["wet_asphalt"], 12)
    path = tmp_path / "measured.toml"
    path.write_text(SCENARIO.format(slip=list(wet.slip_points), mu=list(wet.mu_points)))
    return path


def test_csv_and_inline_segments_become_tables(measured_file):
    sc = scenario_from_file(measured_file)
    dry = read_curve_csv(measured_file.parent / "curves" / "dry.csv")
    assert sc.friction_model == 2 and len(sc.tables) == 2
    assert sc.tables[0] == Tabulated(tuple(dry.slip), tuple(dry.mu))
    system = braking_system(sc, controller="smc", estimator="oracle")
    runway = system.component("runway").start_values
    assert (runway["seg1_model"], runway["seg1_table"], runway["seg2_table"]) == (2, 1, 2)
    assert system.component("plant").start_values["table2_points"] == 12


def test_optislip_simulate_runs_a_csv_scenario_end_to_end(measured_file, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "simulate", str(measured_file),
                           "--controller", "smc", "--estimator", "oracle", "--json", "--out", str(out)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout[proc.stdout.index("{"):])
    sc = scenario_from_file(measured_file)
    ref = simulate_reference(sc.surface_at, controller="smc", brake_request=sc.brake_torque_request("smc"), v0=25.0)
    # 1e-5, not 1e-12: at a switch the master's plant reads its friction input one step late, the reference
    # does not (the same for Burckhardt schedules: D-W-D gives 27.279143 vs 27.279130 m)
    assert abs(metrics["stopping_distance_m"] - ref["x"][-1]) <= 1e-5 * ref["x"][-1]
    # the runway switched the plant to table 2 at 0.5 s: the oracle set-point is the wet table's peak
    assert set(np.unique(ref["slip_opt_true"])) == {sc.tables[0].peak()[0], sc.tables[1].peak()[0]}
    assert any(out.glob("*.csv"))


@pytest.mark.parametrize("text,expected", [
    ("../dry.csv", "no '..'"),
    ("/etc/passwd.csv", "relative"),
    ("curves\\\\dry.csv", "relative"),
    ("curves/missing.csv", "does not exist"),
    ("curves/dry.txt", "expected a .csv file"),
    ("link/dry.csv", "leads out of the scenario file's folder"),
    ("curves/bumpy.csv", "more than one peak"),
    ("curves/long.csv", "expected 2 to 64 points"),
    ("curves/negative.csv", "expected mu >= 0"),
])
def test_bad_curves_are_refused_naming_the_file(tmp_path, text, expected):
    outside = tmp_path / "outside"
    _write_curve(outside / "dry.csv", DRY, np.linspace(0, 1, 20))
    folder = tmp_path / "scen"
    _write_curve(folder / "curves" / "dry.csv", DRY, np.linspace(0, 1, 20))
    (folder / "curves" / "dry.txt").write_text("slip,mu\n")
    os.symlink(outside, folder / "link")
    x = np.linspace(0, 1, 20)
    bumpy = DRY.mu(x) + 0.05 * (np.arange(20) % 2) * (x > 0.5)
    (folder / "curves" / "bumpy.csv").write_text("".join(f"{a},{b}\n" for a, b in zip(x, bumpy)))
    _write_curve(folder / "curves" / "long.csv", DRY, np.linspace(0, 1, 100))
    (folder / "curves" / "negative.csv").write_text("".join(f"{a},{b}\n" for a, b in zip(x, DRY.mu(x) - 0.2)))
    path = folder / "s.toml"
    path.write_text(f'[[segments]]\ncurve = "{text}"\n')
    with pytest.raises(ScenarioError) as exc:
        scenario_from_file(path)
    message = str(exc.value)
    assert expected in message and "segments[0].curve" in message, message
    if expected not in ("no '..'", "relative", "leads out of the scenario file's folder", "expected a .csv file"):
        assert Path(text).name in message  # the reader's message names the file


def test_families_and_table_count_are_checked(tmp_path):
    tables = [sampled(DRY, n) for n in (5, 6, 7, 8, 9)]
    with pytest.raises(ScenarioError, match="at most 4"):
        Scenario(name="five", segments=tuple(Segment(t, until_time=i + 1.0) for i, t in enumerate(tables[:4]))
                 + (Segment(tables[4]),))
    path = tmp_path / "mixed.toml"
    path.write_text('[[segments]]\nsurface = "snow"\nuntil_time = 1.0\n[[segments]]\n'
                    'table = { slip = [0.0, 0.1, 1.0], mu = [0.0, 0.5, 0.4] }\n')
    with pytest.raises(ScenarioError, match="one friction family"):
        scenario_from_file(path)
    with pytest.raises(ValueError, match="simulate_reference"):
        simulate_batch([tables[0]])


def test_curve_reader_refuses_a_final_symlink_and_a_fifo_without_blocking(tmp_path):
    real = tmp_path / "real.csv"
    _write_curve(real, DRY, np.linspace(0, 1, 20))
    (tmp_path / "alias.csv").symlink_to(real)
    with pytest.raises(CurveCsvError, match="symbolic link"):
        read_curve_csv(tmp_path / "alias.csv")
    os.mkfifo(tmp_path / "pipe.csv")
    with pytest.raises(CurveCsvError, match="not a regular file"):
        read_curve_csv(tmp_path / "pipe.csv")
    assert read_curve_csv(real).slip.size == 20


# ---------------------------------------------------------------------------------------------------------
# model.toml array variables (how the tables reach FMI 2, which has no arrays)


def test_array_rows_expand_to_consecutive_scalars(tmp_path):
    plant = fmu_sources.variable_table("quarter_car")
    wheel = fmu_sources.variable_table("wheel")

    def interface(rows: list[dict]) -> list[dict]:
        tables = [r for r in rows if r["name"].startswith("table")]
        return [{k: x for k, x in r.items() if k != "vr" or "array" in r} for r in tables]

    assert interface(plant) == interface(wheel)  # one table interface (and array value references), two models
    rows = {v["name"]: v for v in plant}
    for k in range(1, 5):
        for name, base in ((f"table{k}_slip", 1000 * k + 1), (f"table{k}_mu", 1000 * k + 101)):
            assert [rows[f"{name}_{i}"]["vr"] for i in range(1, 65)] == list(range(base, base + 64))
            assert f"{name}_65" not in rows and rows[f"{name}_1"]["unit"] == "1"
    header = build.generate_variables_h(build.load_model(fmu_sources.model_dir("quarter_car")))
    assert "double table3_mu[64];" in header and "offsetof(Variables, table3_mu) + 63u * sizeof(double)" in header
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / "model.toml").write_text(
        '[model]\nidentifier = "m"\ninstantiation_token = "{x}"\n[[variables]]\nname = "a"\nvr = 1\n'
        'size = 0\ntype = "Float64"\ncausality = "parameter"\nvariability = "fixed"\nstart = 0.0\nunit = "1"\n')
    with pytest.raises(ValueError, match=r"size = 0: expected an integer in \[1, 1024\]"):
        build.load_model(folder)
    text = (folder / "model.toml").read_text().replace("size = 0", "size = 3")
    (folder / "model.toml").write_text(text + '[[variables]]\nname = "a_2"\nvr = 9\ntype = "Int32"\n'
                                              'causality = "parameter"\nvariability = "fixed"\nstart = 0\n')
    with pytest.raises(ValueError, match="duplicate name 'a_2'"):
        build.load_model(folder)


def test_the_table_limits_are_one_number_in_c_and_python():
    header = (Path(fmu_sources.SOURCES_DIR) / "friction_common" / "friction_table.h").read_text()
    assert f"#define FRICTION_TABLE_MAX_POINTS {TABLE_MAX_POINTS}\n" in header
    rows = {v["name"]: v for v in fmu_sources.variable_table("quarter_car")}
    assert rows["table1_points"]["max"] == TABLE_MAX_POINTS and f"table1_slip_{TABLE_MAX_POINTS}" in rows
    curves = (Path(fmu_sources.SOURCES_DIR) / "friction_common" / "friction_curves.h").read_text()
    assert f"#define FRICTION_TABLES {MAX_TABLES} " in curves
    assert MAX_TABLES == sum(f"table{k}_points" in rows for k in range(1, 9))


def test_a_tabulated_scenario_survives_an_ssp_package(tmp_path):
    """write_ssp carries the tables (plant start values, annotation): the package runs the same distance."""
    from optislip.cosim.ssp import write_ssp

    sc = Scenario(name="TT", segments=(Segment(sampled(DRY, 20), until_time=0.5),
                                       Segment(sampled(SURFACES["snow"], 20))), v0=20.0)
    path = write_ssp(sc, controller="smc", estimator="oracle", out_path=tmp_path / "tt.ssp", log=None)
    packaged = cosim.simulate(path, oracle=False)
    direct = cosim.simulate(sc, controller="smc", estimator="oracle", oracle=False)
    assert packaged.metrics["stopping_distance_m"] == direct.metrics["stopping_distance_m"]
    assert packaged.scenario.tables == sc.tables
