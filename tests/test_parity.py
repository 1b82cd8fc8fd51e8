"""Parity: every FMU as FMI 2.0 and FMI 3.0 gives the same run, and every FMU rebuilt from its own
``sources/`` by fmpy (``fmpy.build.build_platform_binary``, CMake) gives the same run as the shipped binary."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from optislip import cosim
from optislip.common.components import estimator_fmus
from optislip.cosim.scenarios import scenario_from_dict

pytestmark = pytest.mark.slow  # > 10 s (pytest --durations)

ESTIMATORS = estimator_fmus()
MODELS = ("quarter_car", "runway", "slip_controller", "rls_estimator", "slip_estimator")


def scenario():
    """Three surfaces (time and distance switches), sensor noise: every model path is exercised."""
    return scenario_from_dict({
        "name": "parity", "v0": 30.0, "sensors": {"speed_noise_std": 0.02, "wheel_speed_noise_std": 0.05, "seed": 3},
        "segments": [{"surface": "dry_asphalt", "until_time": 0.5}, {"surface": "snow", "until_distance": 30.0},
                     {"surface": "wet_asphalt"}],
    })


def fmus_for(built: dict, v: int) -> dict[str, Path]:
    return {n: p for (n, ver), p in built.items() if ver == v and n in MODELS}


def run(fmus: dict[str, Path], v: int, controller: str, estimator: str) -> "cosim.Simulation":
    return cosim.simulate(scenario(), controller=controller, estimator=estimator, fmi_version=v, fmus=fmus,
                          oracle=False)


CASES = [("smc", "rls"), ("pi", "rls"), ("none", "rls"), ("smc", "oracle"), ("smc", "mlp"), ("pi", "mlp")]


def _skip_missing(fmus: dict, estimator: str) -> None:
    if estimator in ESTIMATORS and ESTIMATORS[estimator] not in fmus:
        pytest.skip(f"{ESTIMATORS[estimator]} FMU not built (models/slip_mlp.onnx missing)")


@pytest.mark.parametrize("controller,estimator", CASES)
def test_fmi2_and_fmi3_give_identical_runs(built_fmus, controller, estimator):
    f2, f3 = fmus_for(built_fmus, 2), fmus_for(built_fmus, 3)
    _skip_missing(f2, estimator)
    a, b = run(f2, 2, controller, estimator), run(f3, 3, controller, estimator)
    ma, mb = dict(a.metrics), dict(b.metrics)
    assert (ma.pop("fmi_version"), mb.pop("fmi_version")) == (2, 3)
    assert ma == mb
    assert a.metrics["stopped"] and a.metrics["steps"] > 500
    assert sorted(a.signals) == sorted(b.signals)
    for name in a.signals:
        np.testing.assert_array_equal(a.signals[name], b.signals[name], err_msg=name)


def rebuild_from_sources(fmu: Path, out: Path, work: Path) -> Path:
    """``fmu`` with its binary deleted and rebuilt from ``sources/`` by fmpy (CMake), zipped as ``out``."""
    from fmpy.build import build_platform_binary

    unz = work / (fmu.stem + "-src")
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(unz)
    binaries = [p for p in (unz / "binaries").rglob("*.so")]
    assert len(binaries) == 1, binaries
    original = binaries[0].read_bytes()
    binaries[0].unlink()
    build = work / (fmu.stem + "-build")
    build.mkdir()
    build_platform_binary(unz.resolve(), build.resolve())
    assert binaries[0].is_file(), f"fmpy did not rebuild {binaries[0].relative_to(unz)}"
    assert binaries[0].read_bytes() != original  # really another binary (other compiler flags, CMake)
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(unz.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(unz).as_posix())
    shutil.rmtree(build)
    return out


@pytest.fixture(scope="module")
def rebuilt(built_fmus, tmp_path_factory):
    """Every built FMU (FMI 2 and 3) rebuilt from its own sources/: {(name, v): path}."""
    if shutil.which("cmake") is None:
        pytest.skip("cmake not on PATH (fmpy.build needs it)")
    work = tmp_path_factory.mktemp("rebuilt")
    out = {}
    for (name, v), path in sorted(built_fmus.items()):
        if name in MODELS:
            (work / f"fmi{v}").mkdir(exist_ok=True)
            scratch = work / f"scratch-{name}-{v}"
            scratch.mkdir()
            out[(name, v)] = rebuild_from_sources(Path(path), work / f"fmi{v}" / f"{name}.fmu", scratch)
    return out


def test_rebuilt_fmus_validate(rebuilt):
    from fmpy.validation import validate_fmu

    assert len(rebuilt) >= 8
    for key, path in rebuilt.items():
        assert validate_fmu(str(path)) == [], key


@pytest.mark.parametrize("v", [2, 3])
@pytest.mark.parametrize("controller,estimator", [("smc", "rls"), ("none", "rls"), ("pi", "mlp")])
def test_rebuilt_from_sources_gives_identical_runs(built_fmus, rebuilt, v, controller, estimator):
    shipped = fmus_for(built_fmus, v)
    _skip_missing(shipped, estimator)
    again = fmus_for(rebuilt, v)
    assert set(again) == set(shipped)
    assert all(again[n] != shipped[n] for n in shipped)
    a, b = run(shipped, v, controller, estimator), run(again, v, controller, estimator)
    assert a.metrics == b.metrics
    for name in a.signals:
        np.testing.assert_array_equal(a.signals[name], b.signals[name], err_msg=name)
