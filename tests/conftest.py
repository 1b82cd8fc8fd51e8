"""Shared fixtures (only fixtures and the two scheduling hooks: the test machinery lives in tests/harness/).

``built_fmus`` -> ``{(name, fmi_version): Path}`` (``cosim.fmus.build_all(tmp, (2, 3), log=None)``), built
once per run: under pytest-xdist the first worker builds, the others wait for it and read the same files.
"""

from __future__ import annotations

import fcntl
import json
import os
import warnings
from pathlib import Path

import pytest

from harness import scheduling


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    scheduling.order_items(items)  # the longest files first (harness/scheduling.py)


@pytest.hookimpl(optionalhook=True)  # an xdist hook: pytest without xdist never calls it
def pytest_xdist_make_scheduler(config: pytest.Config, log):
    return scheduling.make_scheduler(config, log)


def _build_all(out: Path) -> tuple[dict[tuple[str, int], Path], str | None]:
    """The FMUs and the warning to give (None when every FMU was built)."""
    from optislip.cosim.fmus import build_all

    try:
        return build_all(out, (2, 3), log=None), None
    except FileNotFoundError as exc:
        # the estimator FMUs need the trained model (models/slip_mlp.onnx); the rest must still be testable
        return build_all(out, (2, 3), log=None, estimators=False), f"built_fmus: estimator FMUs not built ({exc})"


@pytest.fixture(scope="session")
def built_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, int], Path]:
    """Every FMU of the project, FMI 2 and 3, built once per run: {(name, fmi_version): path}."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        fmus, warning = _build_all(tmp_path_factory.mktemp("fmus"))
    else:
        # xdist: the workers' base folders share the run's folder; the lock lets one worker build
        shared = tmp_path_factory.getbasetemp().parent / "built_fmus"
        shared.mkdir(exist_ok=True)
        index = shared / "index.json"
        with open(shared / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not index.is_file():
                fmus, warning = _build_all(shared / "fmus")
                rows = [[name, v, str(path)] for (name, v), path in fmus.items()]
                index.write_text(json.dumps({"fmus": rows, "warning": warning}))
        data = json.loads(index.read_text())
        fmus = {(name, v): Path(path) for name, v, path in data["fmus"]}
        warning = data["warning"]
    if warning:
        warnings.warn(warning)
    return fmus
