"""cosim/build.py: validation of every FMU, FMU contents, the symbol/link hygiene, rebuild from the FMU's own
sources with fmpy, the content-hash cache, the generated-model path used by the estimator export."""

from __future__ import annotations

import fnmatch
import os
import shutil
import subprocess
import sys
import textwrap
import time
import tomllib
import zipfile
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy.validation import validate_fmu

from optislip import fmu_sources
from harness.slave import Slave
from optislip.cosim import build, fmus

ROOT = Path(__file__).resolve().parents[1]
PLAIN = ("quarter_car", "slip_controller", "runway", "wheel")


def test_every_fmu_validates_with_zero_problems(built_fmus):
    assert {(n, v) for n in PLAIN for v in (2, 3)} <= set(built_fmus)
    for (name, v), path in built_fmus.items():
        assert validate_fmu(str(path)) == [], (name, v)


@pytest.mark.parametrize("name", PLAIN)
@pytest.mark.parametrize("v", (2, 3))
def test_fmu_contents_and_model_description(built_fmus, name, v):
    path = built_fmus[(name, v)]
    names = set(zipfile.ZipFile(path).namelist())
    platform = "linux64" if v == 2 else "x86_64-linux"
    assert f"binaries/{platform}/{name}.so" in names
    for f in ("framework.c", "framework.h", "model.h", "model.c", "variables.h", f"fmi{v}Functions.c"):
        assert f"sources/{f}" in names
    assert ("sources/buildDescription.xml" in names) == (v == 3)
    assert "documentation/index.html" in names
    md = read_model_description(str(path))
    cs = md.coSimulation
    assert cs.modelIdentifier == name and md.generationTool == "optislip"
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate and cs.canHandleVariableCommunicationStepSize
    de = tomllib.loads((fmu_sources.model_dir(name) / "model.toml").read_text())["model"]["default_experiment"]
    assert md.defaultExperiment is not None and float(md.defaultExperiment.stepSize) == de["step"]
    assert float(md.defaultExperiment.stopTime) == de["stop"]
    # units: every Float variable carries the model.toml unit, and each unit is defined
    table = {r["name"]: r for r in fmu_sources.variable_table(name)}
    defined = {u.name for u in md.unitDefinitions}
    doc = zipfile.ZipFile(path).read("documentation/index.html").decode()
    for var in md.modelVariables:
        if var.name == "time":
            continue
        row = table[var.name]
        assert var.valueReference == row["vr"] and var.causality == row["causality"]
        if row["type"] == "Float64":
            assert (var.unit or "") == row["unit"], var.name  # "" only for declared unit-less values
            assert not var.unit or var.unit in defined
        assert f"<td>{var.name}</td>" in doc
    unitless = [r["name"] for r in table.values() if r.get("unit") == ""]
    assert all(n.startswith("seg") and n.endswith("_end") for n in unitless)
    # ModelStructure: every output listed, with its declared dependencies
    outputs = {u.variable.name: u for u in md.outputs}
    assert set(outputs) == {r["name"] for r in table.values() if r["causality"] == "output"}
    for out_name, unknown in outputs.items():
        if "depends" in table[out_name]:
            assert sorted(d.name for d in unknown.dependencies) == sorted(table[out_name]["depends"])


def _tool(name: str) -> str:
    tool = shutil.which(name)
    if tool is None:
        pytest.skip(f"{name} not installed")
    return tool


@pytest.mark.parametrize("name", PLAIN)
@pytest.mark.parametrize("v", (2, 3))
def test_only_fmi_symbols_exported_and_only_libm_linked(built_fmus, name, v, tmp_path):
    so = Path(extract(str(built_fmus[(name, v)]), str(tmp_path))) / "binaries" / (
        "linux64" if v == 2 else "x86_64-linux") / f"{name}.so"
    syms = subprocess.run([_tool("nm"), "-D", "--defined-only", str(so)], capture_output=True, text=True,
                          check=True).stdout.split("\n")
    exported = [line.split()[-1] for line in syms if line.strip() and line.split()[1] in "TtDdBbRr"]
    assert exported and all(s.startswith(f"fmi{v}") for s in exported), [s for s in exported
                                                                          if not s.startswith(f"fmi{v}")]
    dyn = subprocess.run([_tool("readelf"), "-d", str(so)], capture_output=True, text=True, check=True).stdout
    needed = {line.split("[")[1].rstrip("]") for line in dyn.splitlines() if "(NEEDED)" in line}
    assert needed <= {"libm.so.6", "libc.so.6"}, needed


def _trajectory(path: Path) -> list[tuple]:
    p = Slave(path, "rebuild").init({"speed_noise_std": 0.1, "noise_seed": 4})
    rows = []
    for k in range(800):
        p.set(brake_torque=4000.0 if k < 400 else 6000.0)
        p.step(k * 1e-3, 1e-3)
        rows.append(tuple(p.get("v", "omega", "x", "slip", "v_meas")))
    p.close()
    return rows


@pytest.mark.parametrize("v", (2, 3))
def test_rebuild_from_fmu_sources_with_fmpy_gives_identical_results(built_fmus, v, tmp_path):
    """fmpy.build.build_platform_binary (CMake) rebuilds the binary from sources/: bit-identical run."""
    _tool("cmake")
    from fmpy.build import build_platform_binary

    original = built_fmus[("quarter_car", v)]
    unzip = tmp_path / "unzipped"
    extract(str(original), str(unzip))
    so = unzip / "binaries" / ("linux64" if v == 2 else "x86_64-linux") / "quarter_car.so"
    so.unlink()
    build_dir = tmp_path / "cmake"
    build_dir.mkdir()
    subprocess_out = tmp_path / "log.txt"
    with open(subprocess_out, "w") as log:
        stdout, stderr = os.dup(1), os.dup(2)
        try:  # keep CMake's chatter out of the test output
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            build_platform_binary(unzip, build_dir=build_dir)
        finally:
            os.dup2(stdout, 1)
            os.dup2(stderr, 2)
    assert so.is_file(), subprocess_out.read_text()[-2000:]
    rebuilt = tmp_path / "rebuilt.fmu"
    shutil.make_archive(str(rebuilt.with_suffix("")), "zip", unzip)
    shutil.move(str(rebuilt.with_suffix(".zip")), rebuilt)
    assert validate_fmu(str(rebuilt)) == []
    assert _trajectory(rebuilt) == _trajectory(original)


# ---- cache ----

def _copy_sources(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private copy of fmu_sources that build/ensure_fmus use instead of the real one."""
    src = tmp_path / "fmu_sources"
    shutil.copytree(fmu_sources.SOURCES_DIR, src, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(fmu_sources, "SOURCES_DIR", src)
    monkeypatch.setattr(build, "SOURCES_ROOT", src)
    monkeypatch.setattr(build, "FRAMEWORK_DIR", src / "framework")
    return src


def test_ensure_fmus_caches_and_rebuilds_on_change(tmp_path, monkeypatch):
    src = _copy_sources(tmp_path, monkeypatch)
    cache = tmp_path / "cache"
    first = fmus.ensure_fmus(["slip_controller"], 2, cache_dir=cache)["slip_controller"]
    mtime = first.stat().st_mtime_ns
    again = fmus.ensure_fmus(["slip_controller"], 2, cache_dir=cache)["slip_controller"]
    assert again == first and again.stat().st_mtime_ns == mtime  # no rebuild
    assert validate_fmu(str(first)) == []
    toml = src / "slip_controller" / "model.toml"
    toml.write_text(toml.read_text().replace("start = 10.0", "start = 12.0", 1))
    changed = fmus.ensure_fmus(["slip_controller"], 2, cache_dir=cache)["slip_controller"]
    assert changed != first and changed.is_file()
    assert Slave(changed).get1("kp") == 12.0
    (src / "framework" / "framework.c").write_text((src / "framework" / "framework.c").read_text() + "\n/* x */\n")
    assert fmus.ensure_fmus(["slip_controller"], 2, cache_dir=cache)["slip_controller"] not in (first, changed)
    with pytest.raises(ValueError, match="no_such_model"):
        fmus.ensure_fmus(["no_such_model"], 2, cache_dir=cache)
    with pytest.raises(ValueError, match="fmi_version"):
        fmus.ensure_fmus(["runway"], 4, cache_dir=cache)


def test_ensure_fmus_is_safe_with_two_processes(tmp_path):
    cache = tmp_path / "cache"
    code = textwrap.dedent(f"""
        from optislip.cosim.fmus import ensure_fmus
        print(ensure_fmus(["runway"], 3, cache_dir={str(cache)!r})["runway"])
    """)
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    while any(p.poll() is None for p in procs):  # a reader meanwhile sees no FMU or a complete one
        for fmu in cache.glob("fmi3/*.fmu"):
            with zipfile.ZipFile(fmu) as zf:  # a half-written archive has no central directory: BadZipFile
                assert zf.testzip() is None and "modelDescription.xml" in zf.namelist()
        time.sleep(0.01)
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    paths = {o[0].strip() for o in outs}
    assert len(paths) == 1
    assert validate_fmu(paths.pop()) == []
    assert not [p for p in cache.rglob("*") if p.name.endswith(".tmp")]


# ---- the generated-model path (what cosim/export.py uses) ----

GEN_TOML = """
[model]
identifier = "gen_demo"
description = "Test model whose equations include a generated header"
instantiation_token = "{11111111-2222-3333-4444-555555555555}"
default_experiment = { start = 0.0, stop = 1.0, step = 0.01 }
generated = true
state_header = "demo_state.h"

[[variables]]
name = "u"
vr = 1
type = "Float64"
causality = "input"
variability = "continuous"
start = 0.0
unit = "1"
accept_invalid = true
description = "Any value, NaN included"

[[variables]]
name = "y"
vr = 2
type = "Float64"
causality = "output"
variability = "continuous"
unit = "1"
depends = ["u"]
description = "GAIN * u, or -1 for a non-finite u"

[[variables]]
name = "n"
vr = 3
type = "Int32"
causality = "output"
variability = "discrete"
depends = []
description = "Steps taken"
"""

GEN_C = """
#include <math.h>
#include "model.h"
#include "network.h"
void model_reset(ModelInstance *inst) { model_state(inst)->steps = 0; }
ModelStatus model_initialize(ModelInstance *inst) { (void)inst; return MODEL_OK; }
ModelStatus model_calculate_outputs(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    v->n = model_state(inst)->steps;
    if (!isfinite(v->u)) { model_log_warning(inst, "gen_demo: u is not finite"); v->y = -1.0; return MODEL_WARNING; }
    v->y = GAIN * v->u;
    return MODEL_OK;
}
ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    (void)t; (void)h; model_state(inst)->steps++; return MODEL_OK;
}
const char *model_state_problem(const Variables *v, const ModelState *s) {
    (void)v; return s->steps < 0 ? "negative step count" : NULL;
}
"""


@pytest.mark.parametrize("v", (2, 3))
def test_build_fmu_with_generated_sources_resources_and_annotations(tmp_path, v):
    model = tmp_path / "gen_demo"
    model.mkdir()
    (model / "model.toml").write_text(GEN_TOML)
    (model / "model.c").write_text(GEN_C)
    (model / "demo_state.h").write_text("typedef struct { int32_t steps; } ModelState;\n")
    out = build.build_fmu(model, tmp_path / "gen.fmu", v, identifier="gen_renamed",
                          generated_sources={"network.h": "#define GAIN 2.5\n"},
                          resources={"weights.bin": b"\x00\x01", "sub/meta.json": "{}"},
                          documentation={"notes.txt": "hello"}, extra_files={"extra/ref.csv": "t,y\n"},
                          annotations={"optislip": "<Estimator kind='demo'/>"})
    assert validate_fmu(str(out)) == []
    names = set(zipfile.ZipFile(out).namelist())
    assert {"resources/weights.bin", "resources/sub/meta.json", "documentation/notes.txt",
            "documentation/index.html", "extra/ref.csv", "sources/network.h", "sources/demo_state.h"} <= names
    xml = zipfile.ZipFile(out).read("modelDescription.xml").decode()
    assert "<Estimator kind='demo'/>" in xml and 'modelIdentifier="gen_renamed"' in xml
    s = Slave(out, "demo", logging_on=True).init()
    s.set(u=2.0)
    assert s.get1("y") == 5.0
    s.set(u=float("nan"))  # accept_invalid: stored, the model answers with a warning
    assert s.get1("y") == -1.0 and "not finite" in s.messages[-1][1]
    s.step(0.0, 0.01)
    s.step(0.01, 0.01)
    assert s.get1("n") == 2
    s.close()
    assert "gen_demo" not in build.plain_model_names()


def test_invalid_model_toml_lists_every_problem(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model.toml").write_text(textwrap.dedent("""
        [model]
        identifier = "bad model"
        instantiation_token = "{x}"
        [[variables]]
        name = "a"
        vr = 1
        type = "Float64"
        causality = "parameter"
        variability = "continuous"
        start = 1.0
        [[variables]]
        name = "a"
        vr = 1
        type = "Int32"
        causality = "output"
        variability = "continuous"
        depends = ["zz"]
    """))
    with pytest.raises(ValueError) as info:
        build.load_model(bad)
    msg = str(info.value)
    for fragment in ("identifier", "must be fixed or tunable", "unit", "duplicate name", "duplicate vr",
                     "cannot be continuous", "'zz'"):
        assert fragment in msg, fragment
    with pytest.raises(FileNotFoundError):
        build.load_model(tmp_path)
    with pytest.raises(ValueError, match="fmi_version"):
        build.build_fmu(fmu_sources.model_dir("runway"), tmp_path / "x.fmu", 1)


def test_build_all_logs_and_lays_out(tmp_path):
    lines: list[str] = []
    out = fmus.build_all(tmp_path, (2,), log=lines.append, estimators=False)
    assert set(out) == {(n, 2) for n in build.plain_model_names()}
    for (name, _), path in out.items():
        assert path == tmp_path / "fmi2" / f"{name}.fmu"
        assert any(str(path) in line for line in lines)


# ---- the Python side of the sources package ----

def test_variable_table_and_start_values():
    table = fmu_sources.variable_table("quarter_car")
    assert [r["vr"] for r in table] == sorted(r["vr"] for r in table)
    starts = fmu_sources.start_values("quarter_car")
    assert starts["mass"] == 1600.0 and starts["friction_model"] == 0 and "v" not in starts
    assert fmu_sources.start_values("slip_controller")["gain_scheduling"] is True
    assert set(PLAIN) <= set(fmu_sources.model_names())
    with pytest.raises(ValueError, match="nope"):
        fmu_sources.variable_table("nope")


def test_package_data_ships_every_c_source():
    """A regular (non-editable) install must carry every file the build needs (pyproject package-data)."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        globs = tomllib.load(f)["tool"]["setuptools"]["package-data"]["optislip.fmu_sources"]
    for path in fmu_sources.SOURCES_DIR.rglob("*"):
        if path.is_file() and path.suffix not in (".py", ".pyc") and "__pycache__" not in path.parts:
            rel = path.relative_to(fmu_sources.SOURCES_DIR).as_posix()
            assert any(fnmatch.fnmatch(rel, g) for g in globs), rel


def test_shared_source_folders_are_part_of_the_cache_key(tmp_path, monkeypatch):
    """An edit of a header in an ``include`` folder (friction_common, wheel_common) must rebuild its users."""
    copy = tmp_path / "fmu_sources"
    shutil.copytree(fmu_sources.SOURCES_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(build, "SOURCES_ROOT", copy)
    monkeypatch.setattr(build, "FRAMEWORK_DIR", copy / "framework")
    checked = set()
    for name in fmu_sources.model_names():
        model = build.load_model(copy / name)
        for folder in model.include:
            before = build.source_hash(name, 2)
            header = sorted(folder.glob("*.h"))[0]
            original = header.read_bytes()
            header.write_bytes(original + b"/* edited */\n")
            assert build.source_hash(name, 2) != before, (name, header.name)
            header.write_bytes(original)
            assert build.source_hash(name, 2) == before, (name, header.name)
            checked.add((name, folder.name))
    assert {("quarter_car", "friction_common"), ("quarter_car", "wheel_common")} <= checked


@pytest.mark.parametrize("name", PLAIN)
@pytest.mark.parametrize("v", (2, 3))
def test_generic_importer_runs_the_default_experiment(built_fmus, name, v):
    """fmpy.simulate_fmu (a generic importer: its own call sequence and output sampling) runs every FMU."""
    from fmpy import simulate_fmu

    result = simulate_fmu(str(built_fmus[(name, v)]), stop_time=0.2, output_interval=1e-3)
    assert len(result) >= 200 and result["time"][-1] == pytest.approx(0.2)
