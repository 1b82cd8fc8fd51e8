"""C sources of the optislip FMUs (package data), and read access to their variable tables.

``framework/`` implements the FMI 2.0 and 3.0 co-simulation APIs once; every other folder with a
``model.toml`` is one model (see ``fmu_sources/README.md``). ``cosim.build`` turns them into FMUs.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

SOURCES_DIR = Path(__file__).resolve().parent
FRAMEWORK_DIR = SOURCES_DIR / "framework"

__all__ = ["SOURCES_DIR", "FRAMEWORK_DIR", "model_names", "model_dir", "variable_table", "start_values",
           "expand_variables", "MAX_ARRAY_SIZE"]

#: Largest ``size`` of an array variable of model.toml.
MAX_ARRAY_SIZE = 1024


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
    return sorted(expand_variables(data.get("variables", [])), key=lambda v: v.get("vr", 0))


def expand_variables(rows: list[dict]) -> list[dict]:
    """The ``[[variables]]`` rows with each array row (``size = N``) replaced by its N scalar variables.

    FMI 2 has no arrays: element i (1-based) of ``name`` is the scalar ``name_i`` with value reference
    ``vr + i - 1``; it keeps ``array = name`` and ``index = i - 1`` (the C field is ``name[N]``). A row whose
    ``size`` or ``vr`` is not a valid integer is returned unexpanded (``cosim.build.load_model`` reports it).
    """
    out: list[dict] = []
    for row in rows:
        size, vr, name = row.get("size"), row.get("vr"), row.get("name")
        if "size" not in row or not all(isinstance(x, int) and not isinstance(x, bool) for x in (size, vr)) \
                or not isinstance(name, str) or not 1 <= size <= MAX_ARRAY_SIZE:
            out.append(dict(row))
            continue
        base = {k: v for k, v in row.items() if k != "size"}
        for i in range(size):
            element = dict(base, name=f"{name}_{i + 1}", vr=vr + i, array=name, index=i)
            if isinstance(row.get("description"), str):
                element["description"] = f"{row['description']} (element {i + 1} of {size})"
            out.append(element)
    return out


def start_values(name: str) -> dict[str, float | int | bool]:
    """``{variable name: start value}`` of every variable of model ``name`` that has one."""
    return {v["name"]: v["start"] for v in variable_table(name) if "start" in v}
