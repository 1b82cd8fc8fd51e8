"""Build the project's FMUs from ``fmu_sources/`` (FMI 2.0 and 3.0 co-simulation), offline, with ``cc``.

One model folder holds ``model.toml`` (the variable table: the single source of the model
description, the generated C header ``variables.h`` and the HTML documentation) and its C
sources (``model.c``); the FMI API comes from ``fmu_sources/framework``. Each FMU carries its
sources (``sources/``, plus ``buildDescription.xml`` for FMI 3) so that ``fmpy compile`` can rebuild
it on another platform.

Public API (docs/contracts.md, "Building"): :func:`build_fmu`, :func:`build_all`, :func:`ensure_fmus`;
helpers :func:`load_model`, :func:`generate_variables_h`, :func:`generate_model_description`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import html
import keyword
import math
import os
import re
import shutil
import subprocess
import tempfile
import tomllib
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

from optislip import fmu_sources
from optislip.common import metadata
from optislip.common.atomic import atomic_path
from optislip.cosim import platforms as plat

Log = Callable[[str], None] | None
FileData = str | bytes | os.PathLike

GENERATION_TOOL = "optislip"
FRAMEWORK_DIR = fmu_sources.FRAMEWORK_DIR
SOURCES_ROOT = fmu_sources.SOURCES_DIR
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-fvisibility=hidden", "-O2", "-fPIC", "-shared"]
LDFLAGS = ["-Wl,-z,defs", "-lm"]
PLATFORM_DIR = {2: "linux64", 3: "x86_64-linux"}  # the native (x86_64 Linux) folders; others: cosim.platforms

# Units known to the generator, as SI base-unit exponents (FMI UnitDefinitions).
UNITS: dict[str, dict[str, int]] = {
    "1": {},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "m": {"m": 1},
    "kg": {"kg": 1},
    "rad": {"rad": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "kg.m2": {"kg": 1, "m": 2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/s": {"kg": 1, "m": 2, "s": -3},
    "s/m": {"s": 1, "m": -1},
}

TYPES = {"Float64": ("double", "VT_FLOAT64"), "Int32": ("int32_t", "VT_INT32"), "Boolean": ("bool", "VT_BOOLEAN")}
STATE_TYPES = {"Float64": "double", "Int32": "int32_t", "Boolean": "bool", "UInt64": "uint64_t", "UInt32": "uint32_t"}
CAUSALITIES = {"parameter": "CA_PARAMETER", "input": "CA_INPUT", "output": "CA_OUTPUT", "local": "CA_LOCAL"}
VARIABILITIES = {"fixed": "VA_FIXED", "tunable": "VA_TUNABLE", "discrete": "VA_DISCRETE", "continuous": "VA_CONTINUOUS"}
VARIABLE_KEYS = {"name", "vr", "type", "causality", "variability", "start", "unit", "min", "max", "description",
                 "depends", "accept_invalid", "array", "index"}  # array, index: set by fmu_sources.expand_variables
C_KEYWORDS = {
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else", "enum", "extern",
    "float", "for", "goto", "if", "inline", "int", "long", "register", "restrict", "return", "short", "signed",
    "sizeof", "static", "struct", "switch", "typedef", "union", "unsigned", "void", "volatile", "while", "bool",
    "true", "false",
}
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _log(log: Log, message: str) -> None:
    if log is not None:
        log(message)


# ---------------------------------------------------------------------------------------------
# model.toml
# ---------------------------------------------------------------------------------------------

@dataclass
class Model:
    """A parsed, validated ``model.toml``."""

    directory: Path
    identifier: str
    description: str
    token: str
    default_experiment: dict[str, float]
    variables: list[dict]
    state: list[dict]
    state_header: str | None = None
    generated: bool = False
    include: tuple[Path, ...] = ()  # sibling folders of fmu_sources whose .c/.h files the model uses
    raw: dict = field(default_factory=dict, repr=False)

    def by_name(self, name: str) -> dict:
        """The variable called ``name`` (KeyError if there is none)."""
        for var in self.variables:
            if var["name"] == name:
                return var
        raise KeyError(name)


def load_model(model_dir: str | os.PathLike) -> Model:
    """Read and validate ``model_dir/model.toml``; raise ValueError listing every problem found."""
    model_dir = Path(model_dir)
    path = model_dir / "model.toml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no model.toml in the model folder {model_dir}")
    with open(path, "rb") as f:
        try:
            raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: invalid TOML: {exc}") from exc
    problems: list[str] = []
    m = raw.get("model", {})
    identifier = m.get("identifier", "")
    if not isinstance(identifier, str) or not _IDENT.match(identifier):
        problems.append(f"[model] identifier = {identifier!r}: expected a C identifier")
    token = m.get("instantiation_token", "")
    if not isinstance(token, str) or not token or '"' in token or "\\" in token:
        problems.append(f"[model] instantiation_token = {token!r}: expected a non-empty string without quotes")
    de = m.get("default_experiment", {"start": 0.0, "stop": 1.0, "step": 0.001})
    if not (isinstance(de, dict) and set(de) <= {"start", "stop", "step"}
            and all(isinstance(de.get(k, 0.0), (int, float)) for k in ("start", "stop", "step"))):
        problems.append(f"[model] default_experiment = {de!r}: expected {{ start, stop, step }} numbers")
        de = {"start": 0.0, "stop": 1.0, "step": 0.001}
    de = {"start": float(de.get("start", 0.0)), "stop": float(de.get("stop", 1.0)), "step": float(de.get("step", 1e-3))}
    if not (de["stop"] > de["start"] and de["step"] > 0):
        problems.append(f"[model] default_experiment = {de}: expected stop > start and step > 0")

    raw_variables = raw.get("variables", [])
    if not raw_variables:
        problems.append("no [[variables]]")
    for i, var in enumerate(raw_variables):
        if not isinstance(var, dict):
            continue
        if {"array", "index"} & set(var):
            reserved = sorted({"array", "index"} & set(var))
            problems.append(f"variables[{i}] ({var.get('name', '?')}): unknown keys {reserved}")
        if "size" in var:
            size = var["size"]
            if not isinstance(size, int) or isinstance(size, bool) or not 1 <= size <= fmu_sources.MAX_ARRAY_SIZE:
                problems.append(f"variables[{i}] ({var.get('name', '?')}): size = {size!r}: expected an integer in "
                                f"[1, {fmu_sources.MAX_ARRAY_SIZE}]")
            elif var.get("type") not in TYPES or var.get("causality") == "output":
                problems.append(f"variables[{i}] ({var.get('name', '?')}): an array (size) must be a parameter, input "
                                "or local of a known type")
    variables = fmu_sources.expand_variables([v for v in raw_variables if isinstance(v, dict)])
    arrays = {v["array"] for v in variables if "array" in v}
    names: set[str] = set()
    vrs: set[int] = set()
    for i, var in enumerate(variables):
        where = f"variables[{i}] ({var.get('name', '?')})"
        unknown = set(var) - VARIABLE_KEYS - {"size"}  # an invalid size is reported above
        if unknown:
            problems.append(f"{where}: unknown keys {sorted(unknown)}")
        name = var.get("name")
        if not isinstance(name, str) or not _IDENT.match(name) or name in C_KEYWORDS or keyword.iskeyword(name):
            problems.append(f"{where}: name {name!r} must be a C identifier (and not a C keyword)")
        elif name in names or name in arrays:
            problems.append(f"{where}: duplicate name {name!r} (or the C field name of an array)")
        names.add(name)
        vr = var.get("vr")
        if not isinstance(vr, int) or isinstance(vr, bool) or not 0 < vr < 2**31:
            problems.append(f"{where}: vr = {vr!r}: expected an integer in [1, 2^31)")
        elif vr in vrs:
            problems.append(f"{where}: duplicate vr {vr}")
        vrs.add(vr)
        typ = var.get("type")
        if typ not in TYPES:
            problems.append(f"{where}: type = {typ!r}: expected one of {sorted(TYPES)}")
        caus = var.get("causality")
        if caus not in CAUSALITIES:
            problems.append(f"{where}: causality = {caus!r}: expected one of {sorted(CAUSALITIES)}")
        vab = var.get("variability")
        if vab not in VARIABILITIES:
            problems.append(f"{where}: variability = {vab!r}: expected one of {sorted(VARIABILITIES)}")
        if caus == "parameter" and vab not in ("fixed", "tunable"):
            problems.append(f"{where}: a parameter must be fixed or tunable, not {vab!r}")
        if caus in ("input", "output", "local") and vab in ("fixed", "tunable"):
            problems.append(f"{where}: an {caus} must be discrete or continuous, not {vab!r}")
        if typ in ("Int32", "Boolean") and vab == "continuous":
            problems.append(f"{where}: an {typ} variable cannot be continuous (use discrete)")
        if typ == "Float64":
            unit = var.get("unit")
            # unit = "" declares a deliberately unit-less Float64 (e.g. a value that is s or m by a kind flag)
            if unit not in UNITS and unit != "":
                problems.append(f"{where}: unit = {unit!r}: expected one of {sorted(UNITS)} (every Float64 has a unit)")
        elif "unit" in var:
            problems.append(f"{where}: only Float64 variables carry a unit")
        if caus in ("parameter", "input"):
            if "start" not in var:
                problems.append(f"{where}: a {caus} needs a start value")
        elif "start" in var and caus != "output":
            problems.append(f"{where}: a {caus} takes no start value (it is calculated)")
        # an output's start value is what it holds before the model first writes it (C only: every output
        # is initial="calculated" in the model description, the framework calculates it at initialization)
        if "start" in var:
            start = var["start"]
            ok = (isinstance(start, bool) if typ == "Boolean" else
                  isinstance(start, int) and not isinstance(start, bool) if typ == "Int32" else
                  isinstance(start, (int, float)) and not isinstance(start, bool))
            if not ok:
                problems.append(f"{where}: start = {start!r} does not match type {typ}")
            elif typ == "Int32" and not -2**31 <= start < 2**31:
                problems.append(f"{where}: start = {start} outside the Int32 range")
            elif typ != "Boolean":
                if "min" in var and start < var["min"]:
                    problems.append(f"{where}: start = {start} < min = {var['min']}")
                if "max" in var and start > var["max"]:
                    problems.append(f"{where}: start = {start} > max = {var['max']}")
        for bound in ("min", "max"):
            if bound in var:
                if typ == "Boolean" or not isinstance(var[bound], (int, float)) or isinstance(var[bound], bool):
                    problems.append(f"{where}: {bound} = {var[bound]!r} is not allowed for this type")
        if "min" in var and "max" in var and var["min"] > var["max"]:
            problems.append(f"{where}: min = {var['min']} > max = {var['max']}")
        if "depends" in var:
            if caus != "output":
                problems.append(f"{where}: depends is only meaningful for outputs")
            elif not isinstance(var["depends"], list):
                problems.append(f"{where}: depends must be a list of input names")
        if not isinstance(var.get("description", ""), str):
            problems.append(f"{where}: description must be a string")
        if not isinstance(var.get("accept_invalid", False), bool):
            problems.append(f"{where}: accept_invalid must be true or false")
    by_name = {v.get("name"): v for v in variables}
    for var in variables:
        for dep in var.get("depends", []) if isinstance(var.get("depends", []), list) else []:
            if dep not in by_name or by_name[dep].get("causality") != "input":
                problems.append(f"variable {var.get('name')}: depends on {dep!r}, which is not an input")
    state = raw.get("state", [])
    state_names: set[str] = set()
    for i, st in enumerate(state):
        where = f"state[{i}] ({st.get('name', '?')})"
        name = st.get("name")
        if not isinstance(name, str) or not _IDENT.match(name) or name in C_KEYWORDS:
            problems.append(f"{where}: name {name!r} must be a C identifier")
        elif name in state_names:
            problems.append(f"{where}: duplicate name {name!r}")
        state_names.add(name)
        if st.get("type") not in STATE_TYPES:
            problems.append(f"{where}: type = {st.get('type')!r}: expected one of {sorted(STATE_TYPES)}")
        size = st.get("size", 1)
        if not isinstance(size, int) or isinstance(size, bool) or size < 1:
            problems.append(f"{where}: size = {size!r}: expected an integer >= 1")
        if set(st) - {"name", "type", "size", "description"}:
            problems.append(f"{where}: unknown keys {sorted(set(st) - {'name', 'type', 'size', 'description'})}")
    state_header = m.get("state_header")
    if state_header is not None and (state or not isinstance(state_header, str)):
        problems.append("[model] state_header: give either a header that defines ModelState or [[state]] entries")
    include = m.get("include", [])
    if not isinstance(include, list) or not all(isinstance(d, str) and _IDENT.match(d) for d in include):
        problems.append(f"[model] include = {include!r}: expected a list of folder names of fmu_sources")
        include = []
    include_dirs = tuple(SOURCES_ROOT / d for d in include)
    for d in include_dirs:
        if not d.is_dir():
            problems.append(f"[model] include: no shared source folder {d}")
    if problems:
        raise ValueError(f"{path}: invalid model.toml:\n  - " + "\n  - ".join(problems))
    variables = sorted(variables, key=lambda v: v["vr"])
    return Model(directory=model_dir, identifier=identifier, description=str(m.get("description", "")), token=token,
                 default_experiment=de, variables=variables, state=state, state_header=state_header,
                 generated=bool(m.get("generated", False)), include=include_dirs, raw=raw)


# ---------------------------------------------------------------------------------------------
# generators
# ---------------------------------------------------------------------------------------------

def _c_value(value: float | int | bool, typ: str) -> str:
    if typ == "Boolean":
        return "true" if value else "false"
    if typ == "Int32":
        return f"INT32_C({int(value)})" if value >= -2**31 + 1 else "INT32_MIN"
    return repr(float(value))


def _xml_value(value: float | int | bool, typ: str) -> str:
    if typ == "Boolean":
        return "true" if value else "false"
    if typ == "Int32":
        return str(int(value))
    return repr(float(value))


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def generate_variables_h(model: Model, identifier: str | None = None) -> str:
    """The C header of one model: vr enum, ``Variables`` and ``ModelState`` structs, table, start values."""
    identifier = identifier or model.identifier
    de = model.default_experiment
    lines = [
        f"/* variables.h -- generated by {GENERATION_TOOL} cosim/build.py from {model.identifier}/model.toml."
        " Do not edit. */",
        "#ifndef OPTISLIP_VARIABLES_H",
        "#define OPTISLIP_VARIABLES_H",
        "",
        "#include <stdbool.h>",
        "#include <stddef.h>",
        "#include <stdint.h>",
        "",
        f"#define MODEL_IDENTIFIER_STRING {_c_string(identifier)}",
        f"#define INSTANTIATION_TOKEN {_c_string(model.token)}",
        f"#define DEFAULT_START_TIME {de['start']!r}",
        f"#define DEFAULT_STOP_TIME {de['stop']!r}",
        f"#define DEFAULT_STEP_SIZE {de['step']!r}",
        f"#define N_VARIABLES {len(model.variables)}",
        "",
        "typedef enum {",
    ]
    lines += [f"    vr_{v['name']} = {v['vr']}," for v in model.variables]
    lines += ["} ValueReference;", "", "/* Every variable of model.toml, by name (value reference order); an array",
              " * variable (size = N) is one field name[N] holding the scalars name_1..name_N. */", "typedef struct {"]
    sizes = {v["array"]: v["index"] + 1 for v in model.variables if "array" in v}
    for v in model.variables:
        unit = f" [{v['unit']}]" if v.get("unit") else ""
        if "array" not in v:
            lines.append(f"    {TYPES[v['type']][0]} {v['name']}; /* {v['causality']}{unit} */")
        elif v["index"] == 0:
            lines.append(f"    {TYPES[v['type']][0]} {v['array']}[{sizes[v['array']]}]; /* {v['causality']}{unit} */")
    lines += ["} Variables;", ""]
    if model.state_header:
        lines += [f'#include "{model.state_header}" /* defines ModelState */', ""]
    else:
        lines += ["/* The model's internal state (model.toml [[state]]): no pointers. */", "typedef struct {"]
        if not model.state:
            lines.append("    char unused_; /* C forbids empty structs */")
        for st in model.state:
            size = st.get("size", 1)
            suffix = f"[{size}]" if size > 1 else ""
            lines.append(f"    {STATE_TYPES[st['type']]} {st['name']}{suffix};")
        lines += ["} ModelState;", ""]
    lines += ["#ifdef FRAMEWORK_VARIABLE_TABLE", "static const VariableInfo variable_table[N_VARIABLES] = {"]
    for v in model.variables:
        has_min, has_max = "min" in v, "max" in v
        offset = (f"offsetof(Variables, {v['name']})" if "array" not in v else
                  f"offsetof(Variables, {v['array']}) + {v['index']}u * sizeof({TYPES[v['type']][0]})")
        lines.append(
            f"    {{{_c_string(v['name'])}, {v['vr']}u, {TYPES[v['type']][1]}, {CAUSALITIES[v['causality']]}, "
            f"{VARIABILITIES[v['variability']]}, {offset}, "
            f"{'true' if has_min else 'false'}, {'true' if has_max else 'false'}, "
            f"{float(v.get('min', 0.0))!r}, {float(v.get('max', 0.0))!r}, "
            f"{'true' if v.get('accept_invalid', False) else 'false'}}},")
    outputs = [i for i, v in enumerate(model.variables) if v["causality"] == "output" and v["type"] == "Float64"]
    # the framework checks these after every calculation: a short list, not a walk over every parameter
    lines += ["};", "", f"#define N_FLOAT64_OUTPUTS {len(outputs)}",
              "/* variable_table indices of the Float64 outputs (one unused entry if there are none) */",
              f"static const uint32_t float64_outputs[{max(1, len(outputs))}] = {{"
              + ", ".join(f"{i}u" for i in outputs or [0]) + "};", "",
              "static void variables_set_start(Variables *v) {"]
    for v in model.variables:
        if "start" in v:
            target = v["name"] if "array" not in v else f"{v['array']}[{v['index']}]"
            lines.append(f"    v->{target} = {_c_value(v['start'], v['type'])};")
    lines += ["}", "#endif /* FRAMEWORK_VARIABLE_TABLE */", "", "#endif /* OPTISLIP_VARIABLES_H */", ""]
    return "\n".join(lines)


# What an importer shows: the physical quantity of a unit, and display units (value_display = factor *
# value_unit + offset). Speeds in km/h (default) or kt, angular speeds in rpm or deg/s, angles in deg.
QUANTITIES: dict[str, str] = {
    "s": "Time", "1/s": "Frequency", "m": "Length", "kg": "Mass", "rad": "Angle", "m/s": "Velocity",
    "m/s2": "Acceleration", "rad/s": "AngularVelocity", "rad/s2": "AngularAcceleration",
    "kg.m2": "MomentOfInertia", "N": "Force", "N.m": "Torque", "s/m": "InverseVelocity",
}
DISPLAY_UNITS: dict[str, tuple[tuple[str, float], ...]] = {
    "m/s": (("km/h", 3.6), ("kt", 3600.0 / 1852.0)),
    "rad/s": (("rpm", 30.0 / math.pi), ("deg/s", 180.0 / math.pi)),
    "rad": (("deg", 180.0 / math.pi),),
}


def _units_used(model: Model, fmi_version: int) -> list[str]:
    units = {v["unit"] for v in model.variables if v.get("unit")}  # "" (unit-less) is falsy
    if fmi_version == 3:
        units.add("s")  # the independent variable time
    return sorted(units)


def _unit_definitions(model: Model, fmi_version: int) -> list[str]:
    out = ["  <UnitDefinitions>"]
    for unit in _units_used(model, fmi_version):
        exps = UNITS[unit]
        attrs = " ".join(f'{k}="{e}"' for k, e in exps.items())
        display = "".join(f"<DisplayUnit name={quoteattr(name)} factor={quoteattr(repr(factor))}/>"
                          for name, factor in DISPLAY_UNITS.get(unit, ()))
        out.append(f"    <Unit name={quoteattr(unit)}>" + (f"<BaseUnit {attrs}/>" if attrs else "<BaseUnit/>")
                   + display + "</Unit>")
    out.append("  </UnitDefinitions>")
    return out


LOG_CATEGORIES = [("logEvents", "Information about the model"),
                  ("logStatusWarning", "Warnings"),
                  ("logStatusError", "Errors (always logged)")]


def _variable_attrs(v: dict) -> list[str]:
    """The XML attributes of a variable common to FMI 2 ``ScalarVariable`` and FMI 3 variable elements."""
    attrs = [f"name={quoteattr(v['name'])}", f'valueReference="{v["vr"]}"',
             f'causality="{v["causality"]}"', f'variability="{v["variability"]}"']
    if v["causality"] == "parameter":
        attrs.append('initial="exact"')
    # outputs are always initial="calculated" (the default): the framework computes every output at the
    # exit of initialization mode, so a start value is only what the C struct holds before that
    if v.get("description"):
        attrs.append(f"description={quoteattr(v['description'])}")
    return attrs


def _value_attrs(v: dict) -> list[str]:
    """start, unit, min, max: on the type element in FMI 2, on the variable element in FMI 3."""
    attrs = []
    if "start" in v and v["causality"] != "output":  # outputs are calculated: no start in the XML
        attrs.append(f'start="{_xml_value(v["start"], v["type"])}"')
    if v.get("unit"):
        unit = v["unit"]
        if unit in QUANTITIES:
            attrs.insert(0, f"quantity={quoteattr(QUANTITIES[unit])}")
        attrs.append(f"unit={quoteattr(unit)}")
        if unit in DISPLAY_UNITS:  # the first display unit is the one an importer shows by default
            attrs.append(f"displayUnit={quoteattr(DISPLAY_UNITS[unit][0][0])}")
    for bound in ("min", "max"):
        if bound in v:
            attrs.append(f'{bound}="{_xml_value(v[bound], v["type"])}"')
    return attrs


def _provenance_attrs() -> str:
    """version, author, license, copyright and generationDateAndTime of the root element (both FMI
    versions), from optislip.common.metadata (SOURCE_DATE_EPOCH fixes the time for reproducible builds)."""
    return (f"version={quoteattr(metadata.__version__)} author={quoteattr(metadata.AUTHOR)} "
            f"license={quoteattr(metadata.LICENSE)} copyright={quoteattr(metadata.COPYRIGHT)} "
            f"generationDateAndTime={quoteattr(metadata.generation_date_and_time())}")


def generate_model_description(model: Model, fmi_version: int, *, identifier: str | None = None,
                               source_files: Iterable[str] = (), annotations: Mapping[str, str] | None = None,
                               description: str | None = None) -> str:
    """The ``modelDescription.xml`` text of one model for FMI 2.0 or 3.0 co-simulation.

    ``annotations`` maps a tool name to an XML fragment placed in the tool's annotation element.
    """
    check_version(fmi_version)
    identifier = identifier or model.identifier
    description = model.description if description is None else description
    de = model.default_experiment
    index = {v["name"]: i + 1 for i, v in enumerate(model.variables)}
    outputs = [v for v in model.variables if v["causality"] == "output"]
    lines = ['<?xml version="1.0" encoding="UTF-8"?>']
    if fmi_version == 2:
        lines.append(f'<fmiModelDescription fmiVersion="2.0" modelName={quoteattr(identifier)} '
                     f'guid={quoteattr(model.token)} description={quoteattr(description)} '
                     f'generationTool="{GENERATION_TOOL}" {_provenance_attrs()} variableNamingConvention="flat" '
                     'numberOfEventIndicators="0">')
        lines.append(f'  <CoSimulation modelIdentifier={quoteattr(identifier)} '
                     'canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" '
                     'canSerializeFMUstate="true" canInterpolateInputs="false" maxOutputDerivativeOrder="0">')
        files = list(source_files)
        if files:
            lines.append("    <SourceFiles>")
            lines += [f"      <File name={quoteattr(f)}/>" for f in files]
            lines.append("    </SourceFiles>")
        lines.append("  </CoSimulation>")
        lines += _unit_definitions(model, 2)
        lines.append("  <LogCategories>")
        lines += [f"    <Category name={quoteattr(n)} description={quoteattr(d)}/>" for n, d in LOG_CATEGORIES]
        lines.append("  </LogCategories>")
        lines.append(f'  <DefaultExperiment startTime="{de["start"]!r}" stopTime="{de["stop"]!r}" '
                     f'stepSize="{de["step"]!r}"/>')
        if annotations:
            lines.append("  <VendorAnnotations>")
            for tool, fragment in annotations.items():
                lines.append(f"    <Tool name={quoteattr(tool)}>{fragment}</Tool>")
            lines.append("  </VendorAnnotations>")
        lines.append("  <ModelVariables>")
        elem = {"Float64": "Real", "Int32": "Integer", "Boolean": "Boolean"}
        for v in model.variables:
            attrs = _variable_attrs(v)
            tattrs = _value_attrs(v)
            lines.append(f"    <ScalarVariable {' '.join(attrs)}>")
            lines.append(f"      <{elem[v['type']]}{' ' if tattrs else ''}{' '.join(tattrs)}/>")
            lines.append("    </ScalarVariable>")
        lines.append("  </ModelVariables>")
        lines.append("  <ModelStructure>")
        if outputs:
            lines.append("    <Outputs>")
            for v in outputs:
                deps = ""
                if "depends" in v:
                    deps = ' dependencies="' + " ".join(str(index[d]) for d in v["depends"]) + '"'
                lines.append(f'      <Unknown index="{index[v["name"]]}"{deps}/>')
            lines.append("    </Outputs>")
            lines.append("    <InitialUnknowns>")  # every output is calculated at initialization
            lines += [f'      <Unknown index="{index[v["name"]]}"/>' for v in outputs]
            lines.append("    </InitialUnknowns>")
        lines.append("  </ModelStructure>")
    else:
        lines.append(f'<fmiModelDescription fmiVersion="3.0" modelName={quoteattr(identifier)} '
                     f'instantiationToken={quoteattr(model.token)} description={quoteattr(description)} '
                     f'generationTool="{GENERATION_TOOL}" {_provenance_attrs()} variableNamingConvention="flat">')
        lines.append(f'  <CoSimulation modelIdentifier={quoteattr(identifier)} '
                     'canHandleVariableCommunicationStepSize="true" canGetAndSetFMUState="true" '
                     'canSerializeFMUState="true" hasEventMode="false" providesIntermediateUpdate="false" '
                     'canReturnEarlyAfterIntermediateUpdate="false" maxOutputDerivativeOrder="0"/>')
        lines += _unit_definitions(model, 3)
        lines.append("  <LogCategories>")
        lines += [f"    <Category name={quoteattr(n)} description={quoteattr(d)}/>" for n, d in LOG_CATEGORIES]
        lines.append("  </LogCategories>")
        lines.append(f'  <DefaultExperiment startTime="{de["start"]!r}" stopTime="{de["stop"]!r}" '
                     f'stepSize="{de["step"]!r}"/>')
        lines.append("  <ModelVariables>")
        # FMI 3 wants exactly one independent variable; value reference 0 is reserved for it
        lines.append('    <Float64 name="time" valueReference="0" causality="independent" variability="continuous" '
                     'quantity="Time" unit="s" description="Simulation time"/>')
        for v in model.variables:
            attrs = _variable_attrs(v) + _value_attrs(v)  # FMI 3: one element per variable
            lines.append(f"    <{v['type']} {' '.join(attrs)}/>")
        lines.append("  </ModelVariables>")
        lines.append("  <ModelStructure>")
        for v in outputs:
            deps = ""
            if "depends" in v:
                deps = ' dependencies="' + " ".join(str(model.by_name(d)["vr"]) for d in v["depends"]) + '"'
            lines.append(f'    <Output valueReference="{v["vr"]}"{deps}/>')
        for v in outputs:  # every output is calculated at initialization
            lines.append(f'    <InitialUnknown valueReference="{v["vr"]}"/>')
        lines.append("  </ModelStructure>")
        if annotations:
            lines.append("  <Annotations>")
            for tool, fragment in annotations.items():
                lines.append(f"    <Annotation type={quoteattr(tool)}>{fragment}</Annotation>")
            lines.append("  </Annotations>")
    lines.append("</fmiModelDescription>")
    return "\n".join(lines) + "\n"


def generate_build_description(identifier: str, source_files: Iterable[str]) -> str:
    """FMI 3 ``sources/buildDescription.xml`` (all sources flat in ``sources/``, C99)."""
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<fmiBuildDescription fmiVersion="3.0">',
             f"  <BuildConfiguration modelIdentifier={quoteattr(identifier)}>",
             '    <SourceFileSet language="C99">']
    lines += [f"      <SourceFile name={quoteattr(f)}/>" for f in source_files]
    lines += ["    </SourceFileSet>", "  </BuildConfiguration>", "</fmiBuildDescription>", ""]
    return "\n".join(lines)


def variables_table_html(model: Model) -> str:
    """The HTML table of the model's variables: name, vr, type, causality, variability, start, unit, range,
    description (every generated documentation page shows it)."""
    esc = html.escape
    rows = []
    for v in model.variables:
        rng = ""
        if "min" in v or "max" in v:
            rng = f"[{v.get('min', '-inf')}, {v.get('max', 'inf')}]"
        rows.append(
            "<tr>" + "".join(f"<td>{esc(str(c))}</td>" for c in (
                v["name"], v["vr"], v["type"], v["causality"], v["variability"],
                "" if v["causality"] == "output" else v.get("start", ""),  # outputs: calculated
                v.get("unit", ""), rng, v.get("description", ""))) + "</tr>")
    return ("<table><tr><th>name</th><th>vr</th><th>type</th><th>causality</th><th>variability</th><th>start</th>"
            "<th>unit</th><th>range</th><th>description</th></tr>\n" + "\n".join(rows) + "\n</table>")


def generate_documentation(model: Model, fmi_version: int, identifier: str | None = None) -> str:
    """``documentation/index.html``: the variables with units, ranges and meaning, from model.toml."""
    identifier = identifier or model.identifier
    esc = html.escape
    de = model.default_experiment
    return (
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>" + esc(identifier) + "</title>\n"
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #999;padding:2px 6px;text-align:left}</style></head><body>\n"
        f"<h1>{esc(identifier)}</h1>\n<p>{esc(model.description)}</p>\n"
        f"<p>FMI {fmi_version}.0 co-simulation FMU generated by {GENERATION_TOOL}. Default experiment: "
        f"{de['start']} s to {de['stop']} s, step {de['step']} s. The FMU state can be saved, restored and "
        "serialized; the C sources are in <code>sources/</code>.</p>\n"
        + variables_table_html(model) + "\n</body></html>\n")


# ---------------------------------------------------------------------------------------------
# building
# ---------------------------------------------------------------------------------------------

def check_version(fmi_version: int) -> None:
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version = {fmi_version!r}: expected 2 or 3")


def fmi_include_dir() -> Path:
    """The FMI 2/3 headers shipped with the installed fmpy (``fmpy/c-code``)."""
    import fmpy

    path = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (path / "fmi2Functions.h").is_file() or not (path / "fmi3Functions.h").is_file():
        raise FileNotFoundError(f"FMI headers not found in {path} (is fmpy installed completely?)")
    return path


def _write(path: Path, data: FileData) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, (str, bytes)):
        path.write_bytes(data.encode() if isinstance(data, str) else data)
    else:
        shutil.copyfile(data, path)


def _safe_relpath(name: str, what: str) -> str:
    p = Path(name)
    if p.is_absolute() or ".." in p.parts or not name:
        raise ValueError(f"{what} file name {name!r}: expected a relative path inside the FMU")
    return p.as_posix()


def _source_files(model_dir: Path, fmi_version: int, generated_sources: Mapping[str, str] | None
                  ) -> dict[str, FileData]:
    """Every file of ``sources/``: framework, model folder (.c/.h), generated sources, variables.h."""
    files: dict[str, FileData] = {}
    for name in ("framework.c", "framework.h", "model.h", f"fmi{fmi_version}Functions.c"):
        files[name] = FRAMEWORK_DIR / name
    for folder in (model_dir, *load_model(model_dir).include):
        for p in sorted(folder.iterdir()):
            if p.suffix in (".c", ".h") and p.is_file():
                if p.name in files:
                    raise ValueError(f"{p}: the file name {p.name} is taken by the framework or another folder")
                files[p.name] = p
    for name, text in (generated_sources or {}).items():
        if "/" in name or "\\" in name or not name.endswith((".c", ".h")):
            raise ValueError(f"generated source {name!r}: expected a flat .c or .h file name")
        if name in ("framework.c", "framework.h", "model.h", "fmi2Functions.c", "fmi3Functions.c"):
            raise ValueError(f"generated source {name!r} would replace a framework file")
        files[name] = text
    return files


def compile_binary(sources_dir: Path, c_files: Iterable[str], out_so: Path,
                   target: str | None = None, identifier: str | None = None) -> None:
    """Compile the C files of ``sources_dir`` into the shared library ``out_so`` for ``target`` (default: this
    machine), with the system C compiler for the native target and ziglang otherwise (``cosim.platforms``)."""
    name = target or plat.native_target()
    if name is None:
        raise ValueError(f"this machine is none of the targets {list(plat.TARGETS)}: name one")
    plat.compile_target(plat.TARGETS[name], sources_dir, c_files, fmi_include_dir(), out_so, CFLAGS,
                             identifier or out_so.stem)


def compile_binaries(sources_dir: Path, c_files: Sequence[str], binaries_dir: Path, fmi_version: int,
                     identifier: str, targets: Sequence[str], log: Log = None) -> list[str]:
    """Compile one binary per target into the FMI ``binaries/<folder>/<identifier>.<suffix>`` layout; the
    two macOS architectures of FMI 2 become one universal Mach-O in ``darwin64``. Returns the folders."""
    folders = plat.binary_folders(targets, fmi_version)
    skipped = [t for t in targets if not any(t == x.name for ts in folders.values() for x in ts)]
    if skipped:
        _log(log, f"{identifier}: FMI {fmi_version}.0 has no binaries folder for {', '.join(skipped)} (left out)")
    if not folders:
        raise ValueError(f"platforms {list(targets)}: none has an FMI {fmi_version}.0 binaries folder "
                         f"(FMI 2.0: {sorted({t.fmi2_folder for t in plat.TARGETS.values() if t.fmi2_folder})})")
    for folder, ts in folders.items():
        out = binaries_dir / folder / f"{identifier}{ts[0].suffix}"
        if len(ts) == 1:
            compile_binary(sources_dir, c_files, out, ts[0].name, identifier)
            continue
        slices = []
        for t in ts:
            thin = binaries_dir / f".{t.name}" / out.name
            compile_binary(sources_dir, c_files, thin, t.name, identifier)
            slices.append(thin.read_bytes())
            shutil.rmtree(thin.parent)
        _write(out, plat.fat_macho(slices))
    return list(folders)


def with_start_values(model: Model, start_values: Mapping[str, float]) -> Model:
    """``model`` with other start values for some Float64 parameters; ``ValueError`` naming each unknown
    name, non-parameter or value outside the variable's min/max."""
    import dataclasses

    by_name = {v["name"]: v for v in model.variables}
    problems = []
    for name, value in start_values.items():
        var = by_name.get(name)
        if var is None or var["causality"] != "parameter" or var["type"] != "Float64":
            problems.append(f"{name}: not a Float64 parameter of {model.identifier}")
        elif not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
            problems.append(f"{name} = {value!r}: expected a finite number")
        elif ("min" in var and value < var["min"]) or ("max" in var and value > var["max"]):
            problems.append(f"{name} = {value!r}: outside [{var.get('min', '-inf')}, {var.get('max', 'inf')}]")
    if problems:
        raise ValueError("start values: " + "; ".join(problems))
    variables = [dict(v, start=float(start_values[v["name"]])) if v["name"] in start_values else v
                 for v in model.variables]
    return dataclasses.replace(model, variables=variables)


def build_fmu(model_dir: str | os.PathLike, out_path: str | os.PathLike, fmi_version: int, *,
              identifier: str | None = None, generated_sources: Mapping[str, str] | None = None,
              resources: Mapping[str, FileData] | None = None, documentation: Mapping[str, FileData] | None = None,
              extra_files: Mapping[str, FileData] | None = None, annotations: Mapping[str, str] | None = None,
              description: str | None = None, start_values: Mapping[str, float] | None = None,
              token: str | None = None, log: Log = None,
              platforms: str | Iterable[str] | None = None) -> Path:
    """Build one co-simulation FMU from a model folder and return its path.

    Parameters:
        model_dir: folder with ``model.toml`` and the model's ``.c``/``.h`` files.
        out_path: the ``.fmu`` to write (written atomically: built in a temporary file, then renamed).
        fmi_version: 2 or 3.
        identifier: model identifier (default: ``[model] identifier`` of model.toml).
        generated_sources: extra flat ``{filename: C text}`` placed in ``sources/`` (``.c`` files compiled),
            e.g. a generated ``network.h``.
        resources: ``{relative path: data or file}`` copied under ``resources/``.
        documentation: ``{relative path: data or file}`` under ``documentation/`` (``index.html`` is
            generated from model.toml unless given here).
        extra_files: ``{path inside the FMU: data or file}`` (for example ``extra/...``).
        annotations: ``{tool name: XML fragment}`` for the model description's tool annotations.
        description: model description text (default: model.toml's).
        start_values: ``{parameter name: value}`` replacing model.toml's start values of Float64 parameters
            (checked against their min/max), e.g. a default the packaged model was validated with.
        token: the guid / instantiationToken (default: model.toml's), e.g. one derived from the packaged data.
        log: called with one line per built FMU (None: silent).
        platforms: ``native`` (default), ``all`` or target names (``cosim.platforms.parse_platforms``): one
            binary per target under ``binaries/``.
    """
    check_version(fmi_version)
    targets = plat.parse_platforms(platforms)
    model = load_model(model_dir)
    if start_values:
        model = with_start_values(model, start_values)
    if token is not None:
        if not re.fullmatch(r"\{[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}\}", token):
            raise ValueError(f"token = {token!r}: expected a GUID like {{01234567-89ab-cdef-0123-456789abcdef}}")
        model = dataclasses.replace(model, token=token)
    identifier = identifier or model.identifier
    if not _IDENT.match(identifier):
        raise ValueError(f"identifier = {identifier!r}: expected a C identifier")
    out_path = Path(out_path)
    files = _source_files(model.directory, fmi_version, generated_sources)
    files["variables.h"] = generate_variables_h(model, identifier)
    c_files = sorted(f for f in files if f.endswith(".c"))
    with tempfile.TemporaryDirectory(prefix=f"optislip-{identifier}-") as tmp:
        root = Path(tmp) / "fmu"
        src = root / "sources"
        for name, data in files.items():
            _write(src / name, data)
        if fmi_version == 3:
            _write(src / "buildDescription.xml", generate_build_description(identifier, c_files))
        _write(root / "modelDescription.xml", generate_model_description(
            model, fmi_version, identifier=identifier, source_files=c_files if fmi_version == 2 else (),
            annotations=annotations, description=description))
        docs = dict(documentation or {})
        docs.setdefault("index.html", generate_documentation(model, fmi_version, identifier))
        for name, data in docs.items():
            _write(root / "documentation" / _safe_relpath(name, "documentation"), data)
        for name, data in (resources or {}).items():
            _write(root / "resources" / _safe_relpath(name, "resource"), data)
        for name, data in (extra_files or {}).items():
            rel = _safe_relpath(name, "extra")
            if rel.split("/")[0] in ("binaries", "sources", "modelDescription.xml"):
                raise ValueError(f"extra file {name!r} would overwrite a generated part of the FMU")
            _write(root / rel, data)
        folders = compile_binaries(src, c_files, root / "binaries", fmi_version, identifier, targets, log)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(out_path) as tmp_zip, zipfile.ZipFile(tmp_zip, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in sorted(root.rglob("*")):
                if p.is_file():
                    # fixed timestamps: the same sources give the same archive
                    info = zipfile.ZipInfo(p.relative_to(root).as_posix(), date_time=(2020, 1, 1, 0, 0, 0))
                    info.compress_type = zipfile.ZIP_DEFLATED
                    info.external_attr = 0o644 << 16
                    zf.writestr(info, p.read_bytes())
    _log(log, f"built {out_path} (FMI {fmi_version}.0 co-simulation, {identifier}, {', '.join(folders)}, "
              f"{out_path.stat().st_size // 1024} kB)")
    return out_path


def plain_model_names() -> list[str]:
    """Models of ``fmu_sources`` that :func:`build_all` builds directly (no ``generated = true``)."""
    return [name for name in fmu_sources.model_names() if not load_model(SOURCES_ROOT / name).generated]



# ---------------------------------------------------------------------------------------------
# cache
# ---------------------------------------------------------------------------------------------

def default_cache_dir() -> Path:
    """``$OPTISLIP_CACHE`` if set, else ``~/.cache/optislip``."""
    env = os.environ.get("OPTISLIP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "optislip"


def compiler_id() -> str:
    """The native C toolchain's version banner (system compiler, else ziglang; part of every build-cache key)."""
    native = plat.native_target()
    if native is None:
        return os.environ.get("CC", "cc")
    return plat.toolchain_id(plat.TARGETS[native])


def _hash_files(h: "hashlib._Hash", paths: Iterable[Path], base: Path) -> None:
    for p in sorted(paths):
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".pyc",):
            h.update(p.relative_to(base).as_posix().encode() + b"\0")
            h.update(p.read_bytes() + b"\0")


def source_hash(name: str, fmi_version: int, platforms: str | Iterable[str] | None = None) -> str:
    """Content hash of everything that goes into one FMU (sources, model.toml, generator, the targets and
    their compilers)."""
    h = hashlib.sha256()
    h.update(f"{name}\0{fmi_version}\0".encode())
    for target in plat.parse_platforms(platforms):
        h.update(f"{target}\0{plat.toolchain_id(plat.TARGETS[target])}\0".encode())
    _hash_files(h, FRAMEWORK_DIR.iterdir(), SOURCES_ROOT)
    _hash_files(h, (SOURCES_ROOT / name).rglob("*"), SOURCES_ROOT)
    for folder in load_model(SOURCES_ROOT / name).include:
        _hash_files(h, folder.rglob("*"), SOURCES_ROOT)
    here = Path(__file__).resolve().parent
    _hash_files(h, [Path(__file__).resolve(), Path(plat.__file__).resolve()], here)
    h.update(f"version {metadata.__version__}\0".encode())  # the model description carries it
    try:
        h.update(fmi_include_dir().joinpath(f"fmi{fmi_version}Functions.h").read_bytes())
    except FileNotFoundError:
        pass
    if load_model(SOURCES_ROOT / name).generated:
        # generated FMUs also depend on the code generator and the shipped model files
        root = here.parent
        for extra in (here / "export.py", root / "estimator", root / "models"):
            if extra.is_dir():
                _hash_files(h, extra.rglob("*"), root)
            elif extra.is_file():
                _hash_files(h, [extra], root)
    return h.hexdigest()[:20]


def ensure_plain_fmu(name: str, fmi_version: int, cache: Path, log: Log = None,
                     platforms: str | Iterable[str] | None = None) -> Path:
    """The cached FMU of one plain model (``cache/fmi<v>/<name>-<hash>.fmu``, the hash covering the targets),
    compiled on first use."""
    target = cache / f"fmi{fmi_version}" / f"{name}-{source_hash(name, fmi_version, platforms)}.fmu"
    if not target.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        build_fmu(SOURCES_ROOT / name, target, fmi_version, log=log, platforms=platforms)
    return target
