"""What an importer and a packager expect: provenance in every model description (one version number for
the package and the FMUs), reproducible builds with SOURCE_DATE_EPOCH, LICENSE and CHANGELOG, and a wheel
that runs the main job when installed on its own."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tarfile
import tomllib
import venv
import zipfile
from datetime import datetime, timezone
from importlib.metadata import version as installed_version
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from optislip import fmu_sources
from optislip.common import metadata
from optislip.cosim import build

ROOT = Path(__file__).resolve().parents[1]


def test_one_version_number_for_the_package_and_the_fmus():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    attr = project["tool"]["setuptools"]["dynamic"]["version"]["attr"]
    assert attr == "optislip.common.metadata.__version__"
    assert re.fullmatch(r"\d+\.\d+\.\d+", metadata.__version__)
    assert installed_version("optislip") == metadata.__version__
    from optislip.cosim.export import optislip_version

    assert optislip_version() == metadata.__version__
    assert f"## {metadata.__version__}" in (ROOT / "CHANGELOG.md").read_text()


def test_license_file_is_bsd_3_clause_of_the_developers():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("BSD 3-Clause License") and "Copyright (c) 2026, the optislip developers" in text
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "BSD-3-Clause" and project["license-files"] == ["LICENSE"]


def test_every_model_description_carries_provenance_and_display_units(built_fmus):
    assert len(built_fmus) >= 8
    for (name, v), path in built_fmus.items():
        md = read_model_description(str(path))
        assert (md.version, md.author, md.license, md.copyright) == (
            metadata.__version__, "the optislip developers", "BSD-3-Clause",
            "Copyright (c) 2026 the optislip developers"), (name, v)
        when = datetime.strptime(md.generationDateAndTime, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc)
        assert datetime(2026, 1, 1, tzinfo=timezone.utc) <= when <= datetime.now(timezone.utc), (name, v)
        assert validate_fmu(str(path)) == [], (name, v)
        units = {u.name: {d.name: d.factor for d in u.displayUnits} for u in md.unitDefinitions}
        for var in md.modelVariables:
            if var.unit == "m/s":
                assert (var.quantity, var.displayUnit) == ("Velocity", "km/h"), (name, v, var.name)
            if var.unit == "rad/s":
                assert (var.quantity, var.displayUnit) == ("AngularVelocity", "rpm"), (name, v, var.name)
            if var.unit == "1":
                assert var.quantity is None and var.displayUnit is None
        if "m/s" in units:
            assert units["m/s"]["km/h"] == pytest.approx(3.6) and units["m/s"]["kt"] == pytest.approx(1.943844, 1e-6)
    md = read_model_description(str(built_fmus[("quarter_car", 3)]))
    assert {v.name: v.quantity for v in md.modelVariables}["v0"] == "Velocity"


def test_source_date_epoch_gives_byte_identical_fmus(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    first = build.build_fmu(fmu_sources.model_dir("runway"), tmp_path / "a.fmu", 3)
    second = build.build_fmu(fmu_sources.model_dir("runway"), tmp_path / "b.fmu", 3)
    assert first.read_bytes() == second.read_bytes()
    assert read_model_description(str(first)).generationDateAndTime == "2023-11-14T22:13:20Z"
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    md = read_model_description(str(build.build_fmu(fmu_sources.model_dir("runway"), tmp_path / "c.fmu", 2)))
    now = datetime.now(timezone.utc)
    when = datetime.strptime(md.generationDateAndTime, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc)
    assert abs((now - when).total_seconds()) < 600  # the real build time


@pytest.mark.parametrize("value", ["yesterday", "-5", "1e9", "99999999999999"])
def test_a_bad_source_date_epoch_is_refused_by_name(tmp_path, monkeypatch, value):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", value)
    with pytest.raises(ValueError, match=re.escape(f"SOURCE_DATE_EPOCH = {value!r}: expected a non-negative")):
        build.build_fmu(fmu_sources.model_dir("runway"), tmp_path / "a.fmu", 2)
    assert list(tmp_path.iterdir()) == []


def _tracked_tree(dest: Path) -> Path:
    """The committed-or-staged files of the working tree (what an sdist holds), copied to ``dest``."""
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            (dest / rel).write_bytes(src.read_bytes())
    return dest


@pytest.mark.slow
def test_the_wheel_alone_runs_the_main_job(tmp_path):
    tree = _tracked_tree(tmp_path / "src")
    wheels = tmp_path / "wheels"
    # python -m build: the sdist, then the wheel built FROM the sdist (so the sdist is complete); the isolated
    # build environment comes from the package index only (pyproject's build-system)
    proc = subprocess.run([sys.executable, "-m", "build", "--outdir", str(wheels)], cwd=tree, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "deprecated" not in proc.stdout + proc.stderr
    (sdist,) = wheels.glob("optislip-*.tar.gz")
    with tarfile.open(sdist) as tf:
        in_sdist = {n.split("/", 1)[1] for n in tf.getnames() if "/" in n}
    for f in ("LICENSE", "CHANGELOG.md", "README.md", "pyproject.toml", "examples/fmpy_closed_loop.py",
              "docs/architecture.md", "fmu_sources/framework/framework.c", "models/slip_mlp.onnx"):
        assert f in in_sdist, f
    (wheel,) = wheels.glob("optislip-*.whl")
    assert wheel.name == f"optislip-{metadata.__version__}-py3-none-any.whl"
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"optislip", f"optislip-{metadata.__version__}.dist-info"}
    assert f"optislip-{metadata.__version__}.dist-info/licenses/LICENSE" in names or \
        f"optislip-{metadata.__version__}.dist-info/LICENSE" in names
    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    for pkg, folder in mapping.items():  # every C source, model table, scenario, config and model
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".c", ".h", ".toml", ".onnx", ".json", ".py") and "__pycache__" not in path.parts:
                rel = path.relative_to(ROOT / folder).as_posix()
                if path.suffix in (".onnx", ".json") and "/" in rel:
                    continue  # a sub-folder of models/ (training intermediates) would not be shipped
                inside = pkg.replace(".", "/") + "/" + rel
                if path.suffix == ".py" and "/" in rel:
                    continue  # sub-packages are their own mapping entries
                assert inside in names, inside

    # a fresh venv; the dependencies come from this environment's site-packages as plain path entries
    # (never processed as .pth files: this environment's editable optislip stays out)
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    deps = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    Path(site, "deps-of-the-test.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q",
                    str(wheel)], check=True, capture_output=True, timeout=300)
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    env = dict(os.environ, OPTISLIP_CACHE=str(tmp_path / "cache"))
    env.pop("PYTHONPATH", None)
    where = subprocess.run([str(py), "-c", "import optislip.cosim, optislip.fmu_sources as f; "
                            "print(optislip.cosim.__file__); print(f.SOURCES_DIR)"],
                           cwd=run_dir, env=env, capture_output=True, text=True, check=True).stdout.split()
    assert all(p.startswith(str(env_dir)) for p in where), where
    proc = subprocess.run([str(env_dir / "bin" / "optislip"), "simulate", "D", "--json"], cwd=run_dir, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["scenario"] == "D" and 100 < result["stopping_distance_m"] < 1000
    assert list(run_dir.iterdir()) == []  # nothing written beside the user's files
    assert list((tmp_path / "cache").rglob("*.fmu"))


def test_a_new_version_gives_new_cached_fmus(monkeypatch):
    from optislip.cosim import export

    before = (build.source_hash("runway", 2), export._generator_hash(2))
    monkeypatch.setattr(metadata, "__version__", "99.0.0")
    assert build.source_hash("runway", 2) != before[0]
    assert export._generator_hash(2) != before[1]
