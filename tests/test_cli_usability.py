"""What a new user of the command line meets: options an SSP package fixes are refused, quiet output by
default (-v for detail), one "wrote" line and mode 0644 for .ssp files, help texts with defaults and the
scenario names, the run header's FMI version, results that name the model without an absolute path, and a
README command table that lists every option."""

from __future__ import annotations

import argparse
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from optislip import cosim
from optislip.cosim import cli
from optislip.cosim.scenarios import builtin_names

ROOT = Path(__file__).resolve().parents[1]


def optislip(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "optislip.cosim.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def ssp_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    work = tmp_path_factory.mktemp("ssp")
    proc = optislip("ssp", "D", "--out", "d.ssp", cwd=work)
    return work / "d.ssp", proc


def test_ssp_writes_a_world_readable_package_and_says_so_once(ssp_run):
    path, proc = ssp_run
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("wrote ") == 1 and proc.stdout.startswith(f"wrote d.ssp (4 components")
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert [p.name for p in path.parent.iterdir()] == ["d.ssp"]  # no temporary file left


@pytest.mark.parametrize("given", [["--controller", "smc"], ["--estimator", "mlp"], ["--fmi", "2"],
                                   ["--controller", "pi", "--estimator", "rls"]])
def test_simulate_refuses_options_that_an_ssp_package_fixes(ssp_run, tmp_path, given):
    path, _ = ssp_run
    proc = optislip("simulate", str(path), *given, "--out", "out", cwd=tmp_path)
    shown = " ".join(given)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == (f"optislip simulate: error: {shown}: the SSP package {str(path)!r} fixes its own "
                           "controller, estimator and FMI version; run it without these options (or write "
                           "another package with optislip ssp)\n")
    assert list(tmp_path.iterdir()) == []


def test_options_that_an_ssp_package_does_not_fix_are_still_defaults_elsewhere():
    args = cli.build_parser().parse_args(["simulate", "D"])
    assert (args.controller, args.estimator, args.fmi) == (None, None, None)  # "not given"
    assert cli.SIMULATE_DEFAULTS == {"controller": "smc", "estimator": "mlp", "fmi": 2}


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory) -> Path:
    from harness.tiny_mlp import tiny_mlp_onnx

    return tiny_mlp_onnx(tmp_path_factory.mktemp("onnx") / "tiny.onnx")


@pytest.mark.parametrize("verbose", [False, True])
def test_export_detail_only_with_verbose(tiny_onnx, tmp_path, verbose):
    proc = optislip("export", str(tiny_onnx), "--out", "e.fmu", *(["-v"] if verbose else []), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    detail = [line for line in proc.stdout.splitlines() if line.startswith("export: ")]
    assert bool(detail) == verbose
    assert "built e.fmu" in proc.stdout
    if not verbose:
        assert max(len(line) for line in proc.stdout.splitlines()) < 200


def _help(*command: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", *command, "--help"], capture_output=True,
                          text=True, timeout=60, env=dict(os.environ, COLUMNS="200"))
    assert proc.returncode == 0
    return proc.stdout


def test_help_shows_defaults_fmi_and_the_builtin_scenarios():
    sim = _help("simulate")
    assert "(default smc)" in sim and "(default mlp)" in sim and "(default 2)" in sim
    assert "FMI 2.0 co-simulation" in sim and "{2,3}" in sim
    assert ", ".join(builtin_names()) in sim
    ssp = _help("ssp")
    assert "the scenario the package runs" in ssp and ", ".join(builtin_names()) in ssp
    assert "--fmi {2,3}" in ssp
    for command in ((), ("build",), ("train",), ("evaluate",), ("export",), ("simulate",), ("campaign",), ("ssp",)):
        text = _help(*command)
        assert "``" not in text and ":func:" not in text, command  # no raw reStructuredText
        assert "--verbose" in text and "--debug" in text


def test_run_header_names_the_fmi_version_of_each_fmu(built_fmus):
    from harness.fixtures import all_fmus, tiny_slip_estimator

    fmus = all_fmus(built_fmus, 2)
    lines: list[str] = []
    cosim.simulate("D", estimator=tiny_slip_estimator(3), fmus=fmus, oracle=False, log=lines.append,
                   fixed_duration=True)
    assert lines[0].startswith("simulating D: controller smc, estimator slip_estimator.fmu, "
                               "FMI 2 (estimator FMI 3), Tb = ")
    lines.clear()
    cosim.simulate("D", estimator="rls", fmus=fmus, oracle=False, log=lines.append)
    assert ", FMI 2, Tb = " in lines[0]


def test_results_name_the_model_without_an_absolute_path(tmp_path, monkeypatch):
    from optislip.estimator.evaluate import model_label
    from optislip.models import DEFAULT_MODEL

    assert model_label(Path(DEFAULT_MODEL)) == f"models/{Path(DEFAULT_MODEL).name}"
    mine = tmp_path / "sub" / "mine.onnx"
    monkeypatch.chdir(tmp_path)
    assert model_label(mine) == "sub/mine.onnx"
    monkeypatch.chdir(ROOT)
    assert model_label(mine) == "mine.onnx"


def _readme_commands() -> dict[str, str]:
    text = (ROOT / "README.md").read_text()
    rows = re.findall(r"^\| `optislip (\w+)([^`]*)` \|", text, flags=re.M)
    return {name: rest for name, rest in rows}


def test_readme_command_table_lists_every_option():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    rows = _readme_commands()
    assert set(rows) == set(sub.choices)
    readme = (ROOT / "README.md").read_text()
    assert "Every command also takes `-v` / `--verbose`" in readme and "`--debug`" in readme
    for name, p in sub.choices.items():
        for action in p._actions:
            if isinstance(action, argparse._HelpAction) or action.dest in ("debug", "verbose"):
                continue  # the common options: one sentence under the table
            if action.option_strings:
                assert action.option_strings[0] in rows[name], (name, action.option_strings)
            else:
                assert action.dest.upper() in rows[name], (name, action.dest)


@pytest.mark.parametrize("extra", [["--coupling", "jacobi"], ["--coupling", "gauss-seidel"], ["--scheduler", "local"]])
def test_aircraft_campaign_refuses_options_it_cannot_honour(tmp_path, extra):
    """A rollout is one fixed-step loop: a coupling scheme or a Dask scheduler given for it is refused, not ignored."""
    r = optislip("campaign", "--scenarios", "737-D", "--out", str(tmp_path / "o"), *extra, cwd=tmp_path)
    assert r.returncode == 2
    assert f"{extra[0]}: not for aircraft rollouts" in r.stderr
    assert not (tmp_path / "o").exists()


def test_a_folder_named_like_a_scenario_keyword_is_pointed_out(tmp_path):
    """``--scenarios aircraft`` is the built-in set; a folder of that name in the working directory is named in a
    note, with how to run it instead."""
    (tmp_path / "aircraft").mkdir()
    (tmp_path / "aircraft" / "mine.toml").write_text('name = "mine"\n[[segments]]\nsurface = "snow"\n')
    r = optislip("campaign", "--scenarios", "aircraft", "--coupling", "jacobi", "--out", str(tmp_path / "o"),
                 cwd=tmp_path)
    assert r.returncode == 2  # refused for its --coupling, after the note
    assert "not the folder ./aircraft here; pass --scenarios ./aircraft for the folder" in r.stderr
