"""examples/: each script runs as a user runs it (its own process, the FMU files as arguments, nothing of
optislip imported) and prints what it promises; the closed loop equals ``optislip simulate`` exactly."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from optislip import cosim
from optislip.cosim.fmus import ensure_fmus

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CLOSED_LOOP = ("quarter_car", "runway", "slip_estimator", "slip_controller")


@pytest.fixture(scope="module")
def fmi2_fmus() -> dict[str, Path]:
    return ensure_fmus(CLOSED_LOOP, 2)


def run_example(script: str, args: list[Path], tmp_path: Path) -> str:
    """Run one example in an empty folder with its own TMPDIR; both must be empty afterwards."""
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp), MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *map(str, args)], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert list(work.iterdir()) == [] and list(tmp.iterdir()) == []  # no files left behind
    return proc.stdout


@pytest.mark.parametrize("script", ["fmpy_closed_loop.py", "estimator_in_your_plant.py", "simulate_fmu.py"])
def test_examples_import_nothing_of_optislip(script):
    tree = ast.parse((EXAMPLES / script).read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert names and not [n for n in names if n.split(".")[0] == "optislip"]
    assert ast.get_docstring(tree) and "Usage: python " + script in ast.get_docstring(tree)


def test_fmpy_closed_loop_gives_the_stopping_distance_of_optislip_simulate(fmi2_fmus, tmp_path):
    assert len((EXAMPLES / "fmpy_closed_loop.py").read_text().splitlines()) < 80
    out = run_example("fmpy_closed_loop.py", [fmi2_fmus[n] for n in CLOSED_LOOP], tmp_path)
    m = re.fullmatch(r"stopping distance (\S+) m after (\S+) s\n", out)
    assert m, out
    ours = cosim.simulate("D", fmus=fmi2_fmus, oracle=False).metrics
    assert abs(float(m.group(1)) - ours["stopping_distance_m"]) <= 1e-9
    assert float(m.group(2)) == pytest.approx(ours["braking_time_s"], abs=1e-9)


def _estimate(out: str) -> tuple[float, bool, float]:
    m = re.search(r"estimated optimal slip (\S+) \(valid (True|False)\), true (\S+)\n$", out)
    assert m, out
    return float(m.group(1)), m.group(2) == "True", float(m.group(3))


def test_estimator_in_a_foreign_plant_estimates_that_plants_optimal_slip(fmi2_fmus, tmp_path):
    est, valid, true = _estimate(run_example("estimator_in_your_plant.py", [fmi2_fmus["slip_estimator"]], tmp_path))
    assert true == pytest.approx(0.11696, abs=1e-4)  # tan(pi / 3.3) / 12
    # a foreign plant and controller: the shipped model is off by ~0.03 here (issue 14's bench measures
    # this properly); the example must end with a valid estimate near the peak, not at the 0.1 fallback
    assert valid and abs(est - true) < 0.05


def test_simulate_fmu_steps_the_estimator_at_its_sample_period(fmi2_fmus, tmp_path):
    out = run_example("simulate_fmu.py", [fmi2_fmus["slip_estimator"]], tmp_path)
    est, valid, true = _estimate(out)
    points, t_end = re.match(r"(\d+) points, t = (\S+) s", out).groups()
    assert int(points) == round(float(t_end) / 1e-3) + 1  # one output row per 1 ms sample period
    assert true == pytest.approx(0.1308, abs=1e-4)  # wet asphalt's peak
    assert valid and abs(est - true) < 0.02
