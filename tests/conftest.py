"""Shared fixtures (only fixtures: the test machinery lives in tests/harness/).

``built_fmus`` -> ``{(name, fmi_version): Path}`` (``cosim.fmus.build_all(tmp, (2, 3), log=None)``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def built_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, int], Path]:
    """Every FMU of the project, FMI 2 and 3, built once per session: {(name, fmi_version): path}."""
    from optislip.cosim.fmus import build_all

    out = tmp_path_factory.mktemp("fmus")
    try:
        return build_all(out, (2, 3), log=None)
    except FileNotFoundError as exc:
        # the estimator FMUs need the trained model (models/slip_mlp.onnx); the rest must still be testable
        warnings.warn(f"built_fmus: estimator FMUs not built ({exc})")
        return build_all(out, (2, 3), log=None, estimators=False)
