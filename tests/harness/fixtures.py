"""FMU sets for the interoperability and hardening tests (shared by several test modules, built once)."""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

MODELS = ("quarter_car", "runway", "slip_controller", "rls_estimator", "slip_estimator", "wheel")


@functools.lru_cache(maxsize=None)
def _tiny_estimator_dir() -> Path:
    d = Path(tempfile.mkdtemp(prefix="optislip-tiny-est-"))
    atexit.register(shutil.rmtree, d, True)
    return d


@functools.lru_cache(maxsize=None)
def tiny_slip_estimator(fmi_version: int) -> Path:
    """A slip_estimator FMU exported (cosim.export) from a small random MLP (tests/harness/tiny_mlp.py)."""
    from optislip.cosim.export import export_estimator_fmu
    from harness.tiny_mlp import tiny_mlp_onnx

    d = _tiny_estimator_dir()
    onnx_path = d / "tiny.onnx"
    if not onnx_path.exists():
        tiny_mlp_onnx(onnx_path)
    return export_estimator_fmu(onnx_path, d / f"fmi{fmi_version}" / "slip_estimator.fmu", fmi_version, log=None)


def all_fmus(built_fmus: dict, fmi_version: int) -> dict[str, Path]:
    """Every model's FMU for one FMI version: the session's builds, with the slip_estimator exported from a
    small MLP when the shipped model (models/slip_mlp.onnx) is not there yet."""
    out = {n: Path(p) for (n, v), p in built_fmus.items() if v == fmi_version and n in MODELS}
    if "slip_estimator" not in out:
        out["slip_estimator"] = tiny_slip_estimator(fmi_version)
    return out
