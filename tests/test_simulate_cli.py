"""``optislip simulate`` end to end (subprocess), drop-in estimator FMU, broken scenarios."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from optislip import cosim


SHORT = """
name = "short-DS"
v0 = 20.0
[[segments]]
surface = "dry_asphalt"
until_time = 0.4
[[segments]]
surface = "snow"
"""

KEYS = {"scenario", "controller", "estimator", "rmse_slip_opt", "stopping_distance_m", "braking_time_s",
        "oracle_distance_m", "limit_distance_m"}


def optislip(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "optislip.cosim.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def short_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("scen") / "short.toml"
    p.write_text(SHORT)
    return p


def test_simulate_json_and_out(tmp_path, short_file):
    out = tmp_path / "out"
    proc = optislip("simulate", str(short_file), "--controller", "pi", "--estimator", "oracle", "--json",
                    "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)  # nothing but the JSON object on stdout
    assert KEYS <= set(metrics)
    assert metrics["scenario"] == "short-DS" and metrics["controller"] == "pi" and metrics["estimator"] == "oracle"
    # the same numbers as the library call
    lib = cosim.simulate(short_file, controller="pi", estimator="oracle").metrics
    assert lib == metrics
    csv_file = out / "short-DS_pi_oracle.csv"
    png_file = out / "short-DS_pi_oracle.png"
    assert png_file.stat().st_size > 10_000 and png_file.read_bytes()[:4] == b"\x89PNG"
    with csv_file.open() as fh:
        rows = list(csv.DictReader(fh))
    assert float(rows[-1]["plant.x"]) == pytest.approx(metrics["stopping_distance_m"], rel=1e-9)
    assert float(rows[-1]["t"]) == pytest.approx(metrics["braking_time_s"], abs=1e-12)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left


BROKEN = """
v0 = -1.0
[[segments]]
surface = "marmalade"
until_time = 1.0
until_distance = 3.0
[[segments]]
surface = "snow"
"""


def test_broken_scenario_runs_nothing_and_leaves_no_folder(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(BROKEN)
    out = tmp_path / "never"
    proc = optislip("simulate", str(bad), "--out", str(out), "--json", cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stdout == ""
    for key in ("v0", "segments[0].surface", "marmalade", "segments[0].until_time"):
        assert key in proc.stderr, proc.stderr
    assert not out.exists()
    proc = optislip("campaign", "--scenarios", f"D,{bad}", "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 2 and "marmalade" in proc.stderr
    assert not out.exists()


def _estimator_fmu(name: str) -> Path:
    from optislip.cosim.fmus import ensure_fmus

    try:
        return Path(ensure_fmus([name], 2)[name])
    except Exception as exc:  # noqa: BLE001 - the estimator FMUs come from another part of the project
        pytest.skip(f"{name} FMU not buildable yet: {exc}")


def test_drop_in_estimator_by_path(tmp_path, short_file):
    """The RLS FMU given as a file is used exactly like --estimator rls."""
    rls = _estimator_fmu("rls_estimator")
    copy = tmp_path / "my_estimator.fmu"
    copy.write_bytes(rls.read_bytes())
    by_name = cosim.simulate(short_file, controller="smc", estimator="rls", oracle=False)
    by_path = cosim.simulate(short_file, controller="smc", estimator=str(copy), oracle=False)
    assert by_path.metrics["estimator"] == "my_estimator.fmu"
    assert by_path.system.component("estimator").fmu == copy
    for key in ("rmse_slip_opt", "stopping_distance_m", "braking_time_s"):
        assert by_path.metrics[key] == by_name.metrics[key]
    # and it matters: the estimate is not the oracle's
    assert by_path.metrics["rmse_slip_opt"] > 0


def test_drop_in_must_be_an_fmu(tmp_path, short_file):
    with pytest.raises(ValueError, match="estimator must be mlp, rls, oracle or the path"):
        cosim.simulate(short_file, estimator=str(tmp_path / "missing.fmu"))
    # an FMU without the estimator interface is refused by name
    from optislip.cosim.fmus import ensure_fmus

    runway = Path(ensure_fmus(["runway"], 2)["runway"])
    with pytest.raises(ValueError, match="no variable 'v_meas'"):
        cosim.simulate(short_file, estimator=str(runway), oracle=False)
