"""C sources of the optislip FMUs (package data), and read access to their variable tables.

``framework/`` implements the FMI 2.0 and 3.0 co-simulation APIs once; every other folder with a
``model.toml`` is one model (see ``fmu_sources/README.md``). ``cosim.build`` turns them into FMUs.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

SOURCES_DIR = Path(__file__).resolve().parent
FRAMEWORK_DIR = SOURCES_DIR / "framework"

__all__ = ["SOURCES_DIR", "FRAMEWORK_DIR", "model_names", "model_dir", "variable_table", "start_values"]


def model_names() -> list[str]:
    """Names of the model folders (every sub-folder holding a ``model.toml``), sorted."""
    return sorted(p.parent.name for p in SOURCES_DIR.glob("*/model.toml"))


def model_dir(name: str) -> Path:
    """The folder of model ``name``; ValueError naming the known models if there is none."""
    path = SOURCES_DIR / name
    if not isinstance(name, str) or "/" in name or not (path / "model.toml").is_file():
        raise ValueError(f"unknown FMU model {name!r}: expected one of {model_names()}")
    return path


def variable_table(name: str) -> list[dict]:
    """The ``[[variables]]`` rows of ``fmu_sources/<name>/model.toml`` (copies, value-reference order)."""
    with open(model_dir(name) / "model.toml", "rb") as f:
        data = tomllib.load(f)
    return sorted((dict(v) for v in data.get("variables", [])), key=lambda v: v.get("vr", 0))


def start_values(name: str) -> dict[str, float | int | bool]:
    """``{variable name: start value}`` of every variable of model ``name`` that has one."""
    return {v["name"]: v["start"] for v in variable_table(name) if "start" in v}
