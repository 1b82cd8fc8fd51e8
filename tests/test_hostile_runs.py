"""Hostile runs (issue 12): runs too long or too big refused before they start, non-finite experiment values
in SSPs and systems, runs that never stop (an error unless fixed-duration), non-finite FMU outputs and FMU
calls returning Error or Fatal. Each case asserts the exact outcome; CLI cases run the real command."""

from __future__ import annotations

import json
import math
import pickle
import re
import shutil
import subprocess
import sys
import time
import tracemalloc
import zipfile
from dataclasses import replace
from pathlib import Path

import pytest

from optislip import cosim
from optislip.cosim.master import MAX_STEPS, FMUCallError, Master, RunLimitError, RunNotStoppedError
from optislip.cosim.scenarios import ScenarioError, scenario_from_dict
from optislip.cosim.system import System, braking_system

ROOT = Path(__file__).resolve().parents[1]
CORE = ["quarter_car", "runway", "slip_controller"]


@pytest.fixture(scope="module")
def fmus2() -> dict[str, Path]:
    from optislip.cosim.fmus import ensure_fmus

    return {k: Path(v) for k, v in ensure_fmus(CORE, 2).items()}


def scenario(**top):
    return scenario_from_dict({"name": "hostile", "v0": 20.0, "segments": [{"surface": "wet_asphalt"}], **top})


def optislip(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "optislip.cosim.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


# --------------------------------------------------------------------------------------------------------
# Runs too long or too big: refused before anything is instantiated


@pytest.mark.parametrize("top,steps", [({"step": 1e-9}, "3e+11"), ({"t_max": 3000.0, "step": 1e-5}, "3e+08")])
def test_runs_with_too_many_steps_are_refused_before_they_start(fmus2, top, steps):
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(RunLimitError) as exc:
            cosim.simulate(scenario(**top), controller="smc", estimator="oracle", fmus=fmus2)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t0 < 10
    assert peak < 16 * 1024 * 1024
    assert str(exc.value) == (
        f"system 'hostile': stop_time = {top.get('t_max', 300.0):g} s / step = {top['step']:g} s = {steps} communication"
        f" steps, more than"
        f" the limit of {MAX_STEPS} steps (OPTISLIP_MAX_STEPS)")


def test_a_record_too_big_for_memory_is_refused_before_it_starts(fmus2):
    """3e7 steps are under the step limit, but 3e7 rows of the bus do not fit the 2 GiB record limit."""
    system = braking_system(scenario(step=1e-5), controller="smc", estimator="oracle", fmus=fmus2)
    tracemalloc.start()
    try:
        with pytest.raises(RunLimitError, match=r"system 'hostile': recording (\d+) signals x 30000001 points x 8 bytes"
                                                r" = \d+ bytes \(\d+\.\d MiB\), more than the limit of 2147483648"
                                                r" bytes \(OPTISLIP_MAX_RECORD_BYTES\)"):
            Master(system).run()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 * 1024 * 1024


def test_run_limits_are_keywords_and_environment_variables(fmus2, monkeypatch):
    system = braking_system(scenario(t_max=5.0), controller="smc", estimator="oracle", fmus=fmus2)
    with pytest.raises(RunLimitError, match="= 5000 communication steps, more than the limit of 4999 steps"):
        Master(system, step_limit=4999).run()
    with pytest.raises(RunLimitError, match=r"more than the limit of 1000 bytes"):
        Master(system, record_limit=1000).run()
    assert Master(system, step_limit=5000).run().stopped  # at the limit: runs
    monkeypatch.setenv("OPTISLIP_MAX_STEPS", "100")
    with pytest.raises(RunLimitError, match="limit of 100 steps"):
        Master(system).run()
    assert Master(system).run(max_steps=100).steps == 100  # an explicit short run is within the limit
    monkeypatch.setenv("OPTISLIP_MAX_STEPS", "many")
    with pytest.raises(ValueError, match="OPTISLIP_MAX_STEPS = 'many': expected a positive integer"):
        Master(system)
    monkeypatch.delenv("OPTISLIP_MAX_STEPS")
    monkeypatch.setenv("OPTISLIP_MAX_RECORD_BYTES", "-1")
    with pytest.raises(ValueError, match=r"run limit -1 \(OPTISLIP_MAX_RECORD_BYTES\): expected a positive integer"):
        Master(system)


def test_a_huge_stop_time_runs_when_cut_short_on_purpose(fmus2):
    system = replace(braking_system(scenario(), controller="smc", estimator="oracle", fmus=fmus2), stop_time=1e300)
    with pytest.raises(RunLimitError, match="stop_time = 1e[+]300 s / step = 0.001 s = 1e[+]303 communication steps"):
        Master(system).run()
    run = Master(system).run(max_steps=50)
    assert (run.steps, run.stopped) == (50, False)


@pytest.mark.parametrize("key,value", [("step", math.inf), ("step", math.nan), ("step", 0.0), ("step", -1e-3),
                                       ("step", "0.001"), ("step", True), ("stop_time", math.inf),
                                       ("stop_time", math.nan), ("stop_time", -5.0)])
def test_systems_with_non_finite_or_non_positive_times_are_refused(fmus2, key, value):
    system = braking_system(scenario(), controller="smc", estimator="oracle", fmus=fmus2)
    expected = f"invalid system: {key} must be a finite number > 0 s, got {value!r}"
    with pytest.raises(ValueError, match=re.escape(expected)):
        replace(system, **{key: value})


def test_systems_with_non_finite_start_values_are_refused(fmus2):
    system = braking_system(scenario(), controller="smc", estimator="oracle", fmus=fmus2)
    comps = tuple(replace(c, start_values={**c.start_values, "mass": math.nan}) if c.name == "plant" else c
                  for c in system.components)
    with pytest.raises(ValueError, match=r"start value plant.mass = nan: expected a finite number"):
        replace(system, components=comps)


# --------------------------------------------------------------------------------------------------------
# SSP experiments


def _ssp_with(fmus2, tmp_path: Path, edit) -> Path:
    from optislip.cosim.ssp import write_ssp

    good = write_ssp(scenario(), estimator="oracle", out_path=tmp_path / "good.ssp", fmus=fmus2, log=None)
    bad = tmp_path / "bad.ssp"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(bad, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "SystemStructure.ssd":
                text = data.decode()
                new = edit(text)
                assert new != text
                data = new.encode()
            zout.writestr(info.filename, data)
    return bad


@pytest.mark.parametrize("attr,value,expected", [
    ("stopTime", "inf", "expected a finite number > 0"), ("stopTime", "1e400", "expected a finite number > 0"),
    ("stopTime", "nan", "expected a finite number > 0"), ("stopTime", "-1", "expected a finite number > 0"),
    ("stopTime", "0", "expected a finite number > 0"), ("stopTime", "soon", "expected a number"),
    ("baseStepSize", "inf", "expected a finite number > 0"), ("baseStepSize", "0", "expected a finite number > 0"),
    ("baseStepSize", "-1e-3", "expected a finite number > 0"), ("baseStepSize", "NaN", "expected a finite number > 0"),
    ("startTime", "nan", "expected a finite number >= 0"), ("startTime", "-inf", "expected a finite number >= 0"),
    ("startTime", "1.0", "expected 0"),
])
def test_ssp_experiment_values_are_checked(fmus2, tmp_path, attr, value, expected):
    from optislip.cosim.ssp import read_ssp

    bad = _ssp_with(fmus2, tmp_path, lambda s: re.sub(f'{attr}="[^"]*"', f'{attr}="{value}"', s, count=1))
    where = {"stopTime": "DefaultExperiment stopTime", "startTime": "DefaultExperiment startTime",
             "baseStepSize": "osp:FixedStepAlgorithm baseStepSize"}[attr]
    shown = value if expected == "expected 0" else repr(value)
    with pytest.raises(ValueError) as exc:
        read_ssp(bad)
    assert str(exc.value) == f"{bad}: {where} = {shown}: {expected}"
    proc = optislip("simulate", str(bad), cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == f"optislip simulate: error: {bad}: {where} = {shown}: {expected}"


def test_ssp_with_a_tiny_step_is_refused_before_it_runs(fmus2, tmp_path):
    bad = _ssp_with(fmus2, tmp_path, lambda s: s.replace('baseStepSize="0.001"', 'baseStepSize="1e-12"'))
    with pytest.raises(RunLimitError, match=r"stop_time = 300 s / step = 1e-12 s = 3e\+14 communication steps"):
        cosim.simulate(bad)
    proc = optislip("simulate", str(bad), cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "more than the limit of 50000000 steps" in proc.stderr


def test_ssp_parameter_values_must_be_finite(fmus2, tmp_path):
    from optislip.cosim.ssp import read_ssp, write_ssp

    good = write_ssp(scenario(), estimator="oracle", out_path=tmp_path / "good.ssp", fmus=fmus2, log=None)
    bad = tmp_path / "bad.ssp"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(bad, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "resources/plant.ssv":
                data = re.sub(rb'(name="mass">\s*<ssv:Real value=")[^"]*', rb"\1inf", data)
            zout.writestr(info.filename, data)
    with pytest.raises(ValueError, match=r"resources/plant.ssv: parameter 'mass' = 'inf': expected a finite number"):
        read_ssp(bad)


# --------------------------------------------------------------------------------------------------------
# Runs that never stop


def test_a_run_that_does_not_stop_is_an_error(fmus2, tmp_path):
    sc = scenario(t_max=0.5)
    out = tmp_path / "out"
    with pytest.raises(RunNotStoppedError) as exc:
        cosim.simulate(sc, controller="smc", estimator="oracle", fmus=fmus2, out_dir=out)
    assert str(exc.value).startswith(
        "system 'hostile' (controller smc, estimator oracle): the stop signal plant.stopped was not true by"
        " stop_time = 0.5 s (500 steps of 0.001 s)")
    assert "fixed_duration=True" in str(exc.value) and "--fixed-duration" in str(exc.value)
    assert exc.value.result.steps == 500 and not exc.value.result.stopped
    again = pickle.loads(pickle.dumps(exc.value))  # campaign workers send it back to the parent process
    assert type(again) is RunNotStoppedError and str(again) == str(exc.value) and again.result.steps == 500
    assert not out.exists()  # nothing written for a failed run
    sim = cosim.simulate(sc, controller="smc", estimator="oracle", fmus=fmus2, fixed_duration=True)
    assert sim.metrics["stopped"] is False and sim.metrics["steps"] == 500
    assert sim.metrics["stopping_distance_m"] is None  # NaN in the JSON-safe metrics


def test_open_loop_and_oracle_runs_are_checked_too(fmus2):
    """The open loop's oracle run (SMC) is a second run: both must stop; a wheel lock still stops the car."""
    sc = scenario(t_max=0.5)
    with pytest.raises(RunNotStoppedError, match="controller none"):
        cosim.simulate(sc, controller="none", estimator="oracle", fmus=fmus2, oracle=False)
    sim = cosim.simulate(scenario(), controller="none", estimator="oracle", fmus=fmus2)  # locks, but stops
    assert sim.metrics["stopped"] is True and sim.oracle_run.stopped


def test_a_huge_speed_is_refused_before_it_runs(fmus2):
    """v0 = 1e5 m/s (with step 1e-6 it ran for hours, memory growing): refused by the scenario's v0 limit."""
    with pytest.raises(ScenarioError, match=r"v0: must be at most 1000 m/s, got 100000.0"):
        cosim.simulate(scenario(v0=1e5, step=1e-6), controller="smc", estimator="oracle", fmus=fmus2, oracle=False)


def test_the_cli_exits_non_zero_for_a_run_that_does_not_stop(tmp_path):
    toml = tmp_path / "short.toml"
    toml.write_text('name = "never"\nv0 = 20.0\nt_max = 0.5\n[[segments]]\nsurface = "wet_asphalt"\n')
    proc = optislip("simulate", str(toml), "--estimator", "oracle", "--json", "--out", "out", cwd=tmp_path)
    assert proc.returncode == 2 and proc.stdout == "" and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("optislip simulate: error: system 'never' (controller smc, estimator oracle):"
                                  " the stop signal plant.stopped was not true by stop_time = 0.5 s")
    assert not (tmp_path / "out").exists()
    proc = optislip("simulate", str(toml), "--estimator", "oracle", "--json", "--fixed-duration", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)
    assert metrics["stopped"] is False and metrics["steps"] == 500


def test_a_campaign_never_reports_an_unstopped_run(fmus2, tmp_path):
    out = tmp_path / "camp"
    with pytest.raises(RunNotStoppedError, match="system 'hostile'"):
        cosim.run_campaign([scenario(t_max=0.5)], controllers=("smc",), estimators=("oracle",), open_loop=False,
                           fmus=fmus2, out_dir=out, progress=False)
    assert not (out / "runs.csv").exists()


# --------------------------------------------------------------------------------------------------------
# Non-finite outputs, Error and Fatal


def _patched_runway(tmp_path: Path, name: str, after: str, code: str, *, unchecked: bool = False) -> Path:
    """A copy of the runway FMU with ``code`` inserted after the line ``after`` of model.c.

    ``unchecked``: built with a framework copy that skips its own finite-output check, i.e. a foreign FMU
    that hands out NaN/inf with status OK (ours refuse them themselves), so the master's check is what is tested.
    """
    from optislip.cosim import build

    model = tmp_path / name
    shutil.copytree(ROOT / "fmu_sources" / "runway", model)
    c = (model / "model.c").read_text()
    assert after in c
    (model / "model.c").write_text(c.replace(after, after + "\n" + code, 1))
    if not unchecked:
        return build.build_fmu(model, tmp_path / f"{name}.fmu", 2)
    framework = tmp_path / f"{name}-framework"
    shutil.copytree(build.FRAMEWORK_DIR, framework)
    head = "static int check_outputs_finite(ModelInstance *inst, const char *function) {"
    f = (framework / "framework.c").read_text()
    assert head in f
    (framework / "framework.c").write_text(f.replace(head, head + "\n    (void)inst; (void)function; return 0;", 1))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(build, "FRAMEWORK_DIR", framework)
        return build.build_fmu(model, tmp_path / f"{name}.fmu", 2)


@pytest.fixture(scope="module")
def nan_runways(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("nan")
    out = "    v->segment = st->segment;"
    return {
        "unconnected": _patched_runway(d, "nan_mf", out, "    if (t >= 0.0995) v->mf_B = NAN;", unchecked=True),
        "connected": _patched_runway(d, "nan_c1", out, "    if (t >= 0.0995) v->c1 = INFINITY;", unchecked=True),
        "error": _patched_runway(d, "err_step", "    (void)h;", "    if (t >= 0.0495) return MODEL_ERROR;"),
        "fatal": _patched_runway(d, "fatal_step", "    (void)h;", "    if (t >= 0.0495) return (ModelStatus)4;"),
    }


@pytest.mark.parametrize("backend", ["python", "native"])
def test_a_non_finite_recorded_output_ends_the_run(fmus2, nan_runways, backend):
    system = braking_system(scenario(), controller="smc", estimator="oracle",
                            fmus=dict(fmus2, runway=nan_runways["unconnected"]))
    with pytest.raises(FMUCallError) as exc:
        Master(system, record=["runway.mf_B"], backend=backend).run()
    assert str(exc.value) == ("runway.mf_B (nan_mf.fmu) is nan at t = 0.1 s (step 100) in system 'hostile': an FMU"
                              " output must be finite")


@pytest.mark.parametrize("backend", ["python", "native"])
def test_a_non_finite_connected_output_names_its_source(fmus2, nan_runways, backend):
    system = braking_system(scenario(), controller="smc", estimator="oracle",
                            fmus=dict(fmus2, runway=nan_runways["connected"]))
    with pytest.raises(FMUCallError) as exc:
        Master(system, backend=backend).run()
    msg = str(exc.value)
    assert msg.startswith("plant (quarter_car") and "fmi2SetReal returned Error at t = 0.1 s (step 100)" in msg, msg
    assert "non-finite value inf from runway.c1" in msg, msg


@pytest.mark.parametrize("kind,label", [("error", "Error"), ("fatal", "Fatal")])
def test_error_and_fatal_end_the_run_without_further_calls(fmus2, nan_runways, kind, label):
    """After Error only freeInstance may be called, after Fatal nothing: the FMU logs no refused call."""
    system = braking_system(scenario(), controller="smc", estimator="oracle",
                            fmus=dict(fmus2, runway=nan_runways[kind]))
    lines: list[str] = []
    with pytest.raises(FMUCallError) as exc:
        Master(system, log=lines.append).run()
    assert str(exc.value).startswith(f"runway ({nan_runways[kind].name}): fmi2DoStep returned {label} at t = 0.05 s"
                                     " (step 50) in system 'hostile'")
    assert not [line for line in lines if "not allowed" in line], lines
    assert Master(braking_system(scenario(), controller="smc", estimator="oracle", fmus=fmus2)).run().stopped


def test_fmu_messages_are_attributed_to_their_instance(fmus2):
    """fmpy's native logger proxy is process-wide: a message must still reach the instance that logged it, and
    an instance that failed (or was never initialised) is not asked to terminate."""
    system = braking_system(scenario(), controller="smc", estimator="oracle", fmus=fmus2)
    comps = tuple(replace(c, start_values={**c.start_values, "seg1_p1": -1.0}) if c.name == "runway" else c
                  for c in system.components)
    lines: list[str] = []
    with pytest.raises(FMUCallError) as exc:
        Master(replace(system, components=comps), log=lines.append).run()
    assert str(exc.value).startswith("runway (runway")
    assert "initialisation failed" in str(exc.value)
    assert "FMU log [Error] runway: Burckhardt segment 1: c1, c2, c3 = -1" in str(exc.value)
    assert lines == ["[runway Error] runway: Burckhardt segment 1: c1, c2, c3 = -1, 33.822, 0.347 must be >= 0"]
