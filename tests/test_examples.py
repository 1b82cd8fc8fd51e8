"""examples/: each script runs as a user runs it (its own process, the FMU files as arguments, nothing of
optislip imported) and prints what it promises; the closed loop equals ``optislip simulate`` exactly."""

from __future__ import annotations

import ast
import math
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


def run_example(script: str, args: list[Path], tmp_path: Path, tmp_ok: tuple[str, ...] = ()) -> str:
    """Run one example in an empty folder with its own TMPDIR; both must be empty afterwards (but for TMPDIR
    names starting with one of ``tmp_ok``)."""
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp), MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *map(str, args)], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    left = [p for p in tmp.iterdir() if not p.name.startswith(tmp_ok or ("\0",))]
    assert list(work.iterdir()) == [] and left == []  # no files left behind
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


DOMAIN_EXAMPLE_RECIPE = """
description = "the example's pipeline in seconds: a tiny model from scratch on the domain"
[defaults.paper]
config = "{paper}"
[defaults.closed_loop]
window = 10
runs = 4
batch = 4
t_max = 0.4
stride = 20
[defaults.model]
hidden = [8]
[defaults.training]
epochs = 2
batch_size = 32
validation_runs = 2
[[stages]]
name = "tiny"
[stages.domain]
runs = 4
validation_runs = 2
"""


def test_the_domain_example_goes_from_the_domain_file_to_an_fmu_and_a_closed_loop_run(tmp_path):
    """The worked example (examples/domain/finetune_example.py) end to end with a tiny recipe (the shipped
    finetune recipe takes minutes): model, FMU with the domain's SHA-256, a closed-loop run with that FMU."""
    import hashlib
    import json
    import zipfile

    pytest.importorskip("torch")
    script = EXAMPLES / "domain" / "finetune_example.py"
    tree = ast.parse(script.read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [n for n in names if n.split(".")[0] == "optislip"]
    assert "Usage: python finetune_example.py" in ast.get_docstring(tree)
    (tmp_path / "paper.toml").write_text("[dataset]\nseed = 3\npoints = 200\nwindow = 10\nstride = 20\n"
                                         "n_diag = 12\nn_hyp = 12\n")
    recipe = tmp_path / "tiny_example.toml"
    recipe.write_text(DOMAIN_EXAMPLE_RECIPE.format(paper=tmp_path / "paper.toml"))
    domain = tmp_path / "domain.toml"
    domain.write_text('name = "tiny"\ncontrollers = ["pi"]\nspeed = [8.0, 10.0]\n[[surfaces]]\nname = "soft"\n'
                      'magic_formula = { B = 5.0, C = 1.7, D = 0.8, E = 0.0 }\n[sampling]\nsamples_per_surface = 2\n'
                      'relative_spread = 0.05\n[vehicle]\nmass = [300.0, 400.0]\ninertia = [0.8, 1.0]\n'
                      'radius = [0.3, 0.32]\n[sensor]\nspeed_noise = 0.01\nomega_noise = 0.02\n')
    out = tmp_path / "out"
    # torch leaves its compile caches in TMPDIR (torchinductor_<user>, .ses*); nothing else may stay
    text = run_example("domain/finetune_example.py", [domain, out, "--recipe", recipe, "--no-report"], tmp_path,
                       tmp_ok=("torchinductor_", ".ses"))
    m = re.search(r"closed loop with finetuned.fmu: stopping distance (\S+) m, oracle (\S+) m \(gap (\S+) %\)\n$",
                  text)
    assert m, text
    assert float(m.group(1)) > 0 and float(m.group(2)) > 0 and math.isfinite(float(m.group(3)))
    with zipfile.ZipFile(out / "finetuned.fmu") as z:
        assert hashlib.sha256(domain.read_bytes()).hexdigest() in z.read("modelDescription.xml").decode()
    meta = json.loads((out / "finetuned.json").read_text())
    assert meta["domain"]["summary"].startswith("domain tiny: 1 surfaces: soft (magic_formula")
