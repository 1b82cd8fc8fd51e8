"""SSP 1.0 packages of the braking system: write one from a scenario, read one back into a ``System``.

A package written by :func:`write_ssp` (``optislip ssp SCENARIO``) is a ZIP archive::

    SystemStructure.ssd        the system: components, connectors, connections, units, DefaultExperiment
    resources/<id>.fmu         the FMUs (one file per distinct FMU)
    resources/<instance>.ssv   the parameter (and input start) values of each instance

The SSD follows SSP 1.0 (namespaces ``http://ssp-standard.org/SSP1/...``): every instance is an
``ssd:Component`` of type ``application/x-fmu-sharedlibrary`` whose ``ssd:Connectors`` list the FMU's inputs
and outputs (and the parameters set by its .ssv), bound to its parameter set by an ``ssd:ParameterBinding``
``source="resources/<instance>.ssv"``. The ``ssd:DefaultExperiment`` (start 0, stop = the scenario's t_max)
carries the OSP annotation ``osp:FixedStepAlgorithm baseStepSize=<step>`` so that libcosim runs it as is
(``CosimExecution.from_ssp_file``). One more annotation, ``org.optislip``, records what only our master
needs: the coupling scheme and the Gauss-Seidel order, the stop signal (``plant.stopped``) and the scenario
itself (JSON), so that ``optislip simulate FILE.ssp`` reproduces the scenario's run and its metrics exactly.
Tools that do not know the annotation ignore it (SSP 1.0, 1.7).

Reading (:func:`read_ssp`) is strict about paths: the archive is extracted with
``cosim.archives.safe_extract`` (absolute entries, ``..`` components, links and duplicates refused,
nothing written outside the extraction folder; the size and entry caps count every FMU inside the
package too), and every ``source`` of a component or parameter binding must be a relative path inside the
package. The experiment's stopTime and baseStepSize must be finite and > 0, startTime 0, and Real
parameter values finite. Names that become entries of a written package (component names, model
identifiers) go through one whitelist (``_file_stem``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Mapping

from optislip.common.atomic import atomic_path
from optislip.cosim.system import Component, Connection, System

SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
OSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"
OPTISLIP_NS = "https://optislip.invalid/SSP/1"
OPTISLIP_ANNOTATION = "org.optislip"
FMU_MIME = "application/x-fmu-sharedlibrary"
SSD_NAME = "SystemStructure.ssd"

_NS = {"ssd": SSD_NS, "ssc": SSC_NS, "ssv": SSV_NS, "osp": OSP_NS, "os": OPTISLIP_NS}
for _prefix, _uri in _NS.items():
    ET.register_namespace(_prefix, _uri)

_SSC_TYPE = {"Real": "Real", "Float64": "Real", "Integer": "Integer", "Int32": "Integer", "Enumeration": "Integer",
             "Boolean": "Boolean"}
_BASE_UNIT_KEYS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


def _q(prefix: str, tag: str) -> str:
    return f"{{{_NS[prefix]}}}{tag}"


# --------------------------------------------------------------------------------------------------------
# Scenario <-> JSON (the org.optislip annotation)


def scenario_to_dict(scenario: Any) -> dict[str, Any]:
    """A scenario as the table ``cosim.scenarios.scenario_from_dict`` reads back into an equal scenario."""
    segs = []
    for seg in scenario.segments:
        d: dict[str, Any] = {}
        f = seg.friction
        if f.model == 2:
            d["table"] = {"slip": list(f.slip_points), "mu": list(f.mu_points)}
        elif f.model == 0:
            d["burckhardt"] = [float(f.c1), float(f.c2), float(f.c3)]
        else:
            d["magic_formula"] = {"B": float(f.B), "C": float(f.C), "D": float(f.D), "E": float(f.E)}
        if seg.until_time is not None:
            d["until_time"] = float(seg.until_time)
        if seg.until_distance is not None:
            d["until_distance"] = float(seg.until_distance)
        segs.append(d)
    out: dict[str, Any] = {
        "name": scenario.name,
        "v0": float(scenario.v0),
        "step": float(scenario.step),
        "stop_speed": float(scenario.stop_speed),
        "t_max": float(scenario.t_max),
        "vehicle": {k: float(getattr(scenario.vehicle, k)) for k in ("mass", "inertia", "radius", "g")},
        "sensors": {
            "speed_noise_std": float(scenario.sensors.speed_noise_std),
            "wheel_speed_noise_std": float(scenario.sensors.wheel_speed_noise_std),
            "seed": int(scenario.sensors.seed),
        },
        "segments": segs,
        # named surfaces, kept so that the read-back scenario names them too
        "_surfaces": [seg.surface for seg in scenario.segments],
        "_source": scenario.source,
    }
    if scenario.brake_request is not None:
        out["brake_request"] = float(scenario.brake_request)
    return out


def scenario_from_annotation(data: Mapping[str, Any]) -> Any:
    """The ``Scenario`` stored by :func:`scenario_to_dict` (validated again)."""
    from dataclasses import replace

    from optislip.cosim.scenarios import scenario_from_dict

    table = {k: v for k, v in data.items() if not k.startswith("_")}
    sc = scenario_from_dict(table, source="SSP annotation")
    sc = replace(sc, source=data.get("_source"))
    names = list(data.get("_surfaces") or [])
    if len(names) == len(sc.segments) and any(names):
        segs = tuple(replace(s, surface=n) if n else s for s, n in zip(sc.segments, names))
        sc = replace(sc, segments=segs)
    return sc


# --------------------------------------------------------------------------------------------------------
# Writing


def _fmt(value: Any, kind: str) -> str:
    if kind == "Real":
        x = float(value)
        if not math.isfinite(x):
            raise ValueError(f"SSP parameter value {value!r}: expected a finite number")
        return repr(x)
    if kind == "Integer":
        return str(int(value))
    return "true" if bool(value) else "false"


def _resource_name(fmu: Path, md: Any, used: dict[str, str]) -> str:
    """``resources/<modelIdentifier>.fmu``, one per distinct file (suffixed if identifiers collide)."""
    digest = hashlib.sha256(fmu.read_bytes()).hexdigest()
    for name, d in used.items():
        if d == digest:
            return name
    base = _file_stem(md.coSimulation.modelIdentifier, f"{fmu.name}: modelIdentifier")
    name, i = f"resources/{base}.fmu", 2
    while name in used:
        name, i = f"resources/{base}_{i}.fmu", i + 1
    used[name] = digest
    return name


def system_to_ssp(system: System, out_path: str | Path, *, annotation: Mapping[str, Any] | None = None,
                  log: Callable[[str], None] | None = None) -> Path:
    """Write ``system`` as an SSP 1.0 package at ``out_path`` (atomically) and return the path.

    ``annotation``: extra JSON-able data stored in the ``org.optislip`` annotation (e.g. the scenario).
    """
    from optislip.cosim.master import load_fmu

    out_path = Path(out_path)
    if out_path.suffix.lower() != ".ssp":
        raise ValueError(f"SSP output path {str(out_path)!r}: expected a file name ending in .ssp")
    ssd = ET.Element(_q("ssd", "SystemStructureDescription"), {"version": "1.0", "name": system.name})
    sys_el = ET.SubElement(ssd, _q("ssd", "System"), {"name": system.name,
                                                     "description": "optislip closed-loop braking system"})
    elements = ET.SubElement(sys_el, _q("ssd", "Elements"))
    files: dict[str, bytes] = {}
    used: dict[str, str] = {}
    units: dict[str, Any] = {}
    connected = {c.source for c in system.connections} | {c.target for c in system.connections}
    for comp in system.components:
        _, md = load_fmu(comp.fmu)
        for u in md.unitDefinitions:
            units.setdefault(u.name, u)
        res = _resource_name(Path(comp.fmu), md, used)
        files[res] = Path(comp.fmu).read_bytes()
        el = ET.SubElement(elements, _q("ssd", "Component"), {"name": comp.name, "type": FMU_MIME, "source": res})
        conns = ET.SubElement(el, _q("ssd", "Connectors"))
        by_name = {v.name: v for v in md.modelVariables}
        unknown = [n for n in comp.start_values if n not in by_name]
        if unknown:
            raise ValueError(f"component {comp.name!r} ({Path(comp.fmu).name}): no variable(s) {unknown}")
        for v in md.modelVariables:
            kind = _SSC_TYPE.get(v.type)
            if kind is None:
                continue
            if v.causality in ("input", "output") or (v.causality == "parameter" and v.name in comp.start_values):
                c = ET.SubElement(conns, _q("ssd", "Connector"), {"name": v.name, "kind": v.causality})
                attrs = {"unit": v.unit} if (kind == "Real" and v.unit) else {}
                ET.SubElement(c, _q("ssc", kind), attrs)
        for end in connected:
            if end[0] == comp.name and end[1] not in by_name:
                raise ValueError(f"connection end {end[0]}.{end[1]}: {Path(comp.fmu).name} has no such variable")
        if comp.start_values:
            ssv_name = f"resources/{_file_stem(comp.name, 'component name')}.ssv"
            pset = ET.Element(_q("ssv", "ParameterSet"), {"version": "1.0", "name": comp.name})
            params = ET.SubElement(pset, _q("ssv", "Parameters"))
            for name, value in comp.start_values.items():
                kind = _SSC_TYPE.get(by_name[name].type)
                if kind is None:
                    raise ValueError(f"{comp.name}.{name}: type {by_name[name].type} cannot be stored in an .ssv")
                p = ET.SubElement(params, _q("ssv", "Parameter"), {"name": name})
                ET.SubElement(p, _q("ssv", kind), {"value": _fmt(value, kind)})
            files[ssv_name] = _xml_bytes(pset)
            pb = ET.SubElement(el, _q("ssd", "ParameterBindings"))
            ET.SubElement(pb, _q("ssd", "ParameterBinding"), {"source": ssv_name})
    cons = ET.SubElement(sys_el, _q("ssd", "Connections"))
    for conn in system.connections:
        ET.SubElement(cons, _q("ssd", "Connection"), {
            "startElement": conn.source[0], "startConnector": conn.source[1],
            "endElement": conn.target[0], "endConnector": conn.target[1]})
    if units:
        units_el = ET.SubElement(ssd, _q("ssd", "Units"))
        for name, u in units.items():
            ue = ET.SubElement(units_el, _q("ssc", "Unit"), {"name": name})
            bu = u.baseUnit
            attrs: dict[str, str] = {}
            if bu is not None:
                for k in _BASE_UNIT_KEYS:
                    if getattr(bu, k, 0):
                        attrs[k] = str(int(getattr(bu, k)))
                if getattr(bu, "factor", 1.0) != 1.0:
                    attrs["factor"] = repr(float(bu.factor))
                if getattr(bu, "offset", 0.0) != 0.0:
                    attrs["offset"] = repr(float(bu.offset))
            ET.SubElement(ue, _q("ssc", "BaseUnit"), attrs)
    de = ET.SubElement(ssd, _q("ssd", "DefaultExperiment"),
                       {"startTime": "0.0", "stopTime": repr(float(system.stop_time))})
    de_ann = ET.SubElement(ET.SubElement(de, _q("ssd", "Annotations")), _q("ssc", "Annotation"),
                           {"type": "com.opensimulationplatform"})
    ET.SubElement(ET.SubElement(de_ann, _q("osp", "Algorithm")), _q("osp", "FixedStepAlgorithm"),
                  {"baseStepSize": repr(float(system.step))})
    info = {
        "coupling": system.coupling,
        "order": list(system.order),
        "stop_signal": list(system.stop_signal) if system.stop_signal else None,
        "step": float(system.step),
        "stop_time": float(system.stop_time),
        "metadata": {k: v for k, v in dict(system.metadata).items() if _jsonable(v)},
    }
    info.update(dict(annotation or {}))
    ann = ET.SubElement(ET.SubElement(ssd, _q("ssd", "Annotations")), _q("ssc", "Annotation"),
                        {"type": OPTISLIP_ANNOTATION})
    ET.SubElement(ann, _q("os", "System"), {"format": "json"}).text = json.dumps(info, sort_keys=True)
    files[SSD_NAME] = _xml_bytes(ssd)

    # atomic_path: readers see the old or the complete package, mode 0644 like every other output
    with atomic_path(out_path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in [SSD_NAME] + sorted(n for n in files if n != SSD_NAME):
            zi = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_DEFLATED
            zi.external_attr = 0o644 << 16
            zf.writestr(zi, files[name])
    if log:
        log(f"wrote {out_path} ({len(system.components)} components, {len(system.connections)} connections, "
            f"{out_path.stat().st_size // 1024} kB)")
    return out_path


def _file_stem(name: str, what: str) -> str:
    """``name`` as a file name inside the package: letters, digits, ``_``, ``-``, ``.`` (not leading), at most
    128 characters; ValueError naming ``what`` otherwise (the one whitelist for names that become entries)."""
    if not (isinstance(name, str) and 0 < len(name) <= 128 and name[0] != "."
            and all(ch.isascii() and (ch.isalnum() or ch in "_-.") for ch in name)):
        raise ValueError(f"{what} {name!r}: expected 1-128 ASCII letters, digits, '_', '-' or '.' (not leading)"
                         " to be used as a file name in the package")
    return name


def _jsonable(v: Any) -> bool:
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


def _xml_bytes(el: ET.Element) -> bytes:
    ET.indent(el)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(el, encoding="utf-8") + b"\n"


def write_ssp(scenario: Any, *, controller: str = "smc", estimator: str | Path = "mlp",
              out_path: str | Path | None = None, fmi_version: int = 2, log: Callable[[str], None] | None = print,
              fmus: Mapping[str, Path] | None = None, cache_dir: Path | None = None, coupling: str = "gauss-seidel",
              controller_params: Mapping[str, Any] | None = None,
              estimator_params: Mapping[str, Any] | None = None) -> Path:
    """Write the closed-loop system of ``scenario`` as an SSP 1.0 package and return its path.

    ``scenario``: a built-in name, a TOML file or a ``Scenario``; ``controller``: ``none``, ``pi`` or
    ``smc``; ``estimator``: ``mlp``, ``rls``, ``oracle`` or the path of an estimator FMU (as
    ``cosim.simulate``). ``out_path`` defaults to ``<scenario name>.ssp`` in the current folder. The FMUs
    are built on first use (cached). ``optislip simulate FILE.ssp`` (``cosim.simulate``) runs it and gives
    the same result as the run built from the scenario.
    """
    from optislip.cosim.scenarios import load_scenario
    from optislip.cosim.system import braking_system

    sc = load_scenario(scenario)
    system = braking_system(sc, controller=controller, estimator=estimator, fmi_version=fmi_version, fmus=fmus,
                            coupling=coupling, controller_params=controller_params,
                            estimator_params=estimator_params, cache_dir=cache_dir, log=log)
    est = str(estimator)
    label = est if est in ("mlp", "rls", "oracle") else Path(est).name
    if out_path is None:
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in sc.name)
        out_path = Path(f"{safe}.ssp")
    annotation = {
        "scenario": scenario_to_dict(sc),
        "controller": controller,
        "estimator": label,
        "fmi_version": int(fmi_version),
        "controller_params": dict(controller_params or {}),
    }
    return system_to_ssp(system, out_path, annotation=annotation, log=log)


# --------------------------------------------------------------------------------------------------------
# Reading


def _package_path(root: Path, source: str, what: str) -> Path:
    """A relative ``source`` inside the package folder ``root``; ValueError for anything else."""
    if not source:
        raise ValueError(f"{what}: empty source")
    if "://" in source or source.startswith("file:"):
        raise ValueError(f"{what}: source {source!r}: only relative paths inside the package are supported")
    pure = PurePosixPath(source.replace("\\", "/"))
    if pure.is_absolute() or (len(source) > 1 and source[1] == ":") or ".." in pure.parts:
        raise ValueError(f"{what}: source {source!r} points outside the package (absolute path or '..')")
    path = (root / pure).resolve()
    if root.resolve() not in path.parents:
        raise ValueError(f"{what}: source {source!r} resolves outside the package")
    if not path.is_file():
        raise ValueError(f"{what}: source {source!r} not found in the package")
    return path


def _parse_xml(path: Path, what: str) -> ET.Element:
    data = path.read_bytes()
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
        raise ValueError(f"{what}: DTDs and entity declarations are not accepted in SSP files")
    try:
        return ET.fromstring(data)
    except ET.ParseError as exc:
        raise ValueError(f"{what}: not well-formed XML ({exc})") from None


def _parse_parameter_set(pset: ET.Element, what: str) -> dict[str, Any]:
    if pset.tag != _q("ssv", "ParameterSet"):
        raise ValueError(f"{what}: expected an ssv:ParameterSet, got {pset.tag}")
    out: dict[str, Any] = {}
    params = pset.find("ssv:Parameters", _NS)
    for p in (params if params is not None else []):
        name = p.get("name")
        if not name:
            raise ValueError(f"{what}: a parameter without a name")
        for kind, conv in (("Real", float), ("Integer", int), ("Boolean", _bool)):
            el = p.find(f"ssv:{kind}", _NS)
            if el is not None:
                raw = el.get("value")
                try:
                    out[name] = conv(raw)
                except (TypeError, ValueError):
                    raise ValueError(f"{what}: parameter {name!r} = {raw!r}: not a valid {kind}") from None
                if kind == "Real" and not math.isfinite(out[name]):
                    raise ValueError(f"{what}: parameter {name!r} = {raw!r}: expected a finite number")
                break
        else:
            raise ValueError(f"{what}: parameter {name!r}: only Real, Integer and Boolean values are supported")
    return out


def _experiment_value(raw: Any, what: str, *, zero: bool = False) -> float:
    """A finite time > 0 (>= 0 with ``zero``) from the SSD, or ValueError naming ``what`` and the value."""
    try:
        if isinstance(raw, bool):
            raise ValueError(raw)
        x = float(raw)
    except (TypeError, ValueError):
        raise ValueError(f"{what} = {raw!r}: expected a number") from None
    if not math.isfinite(x) or x < 0 or (x == 0 and not zero):
        expected = "a finite number >= 0" if zero else "a finite number > 0"
        raise ValueError(f"{what} = {raw!r}: expected {expected}")
    return x


def _bool(raw: str | None) -> bool:
    if raw in ("true", "1"):
        return True
    if raw in ("false", "0"):
        return False
    raise ValueError(raw)


def open_package(path: str | Path, dest: str | Path | None = None) -> Path:
    """The folder of an SSP package: ``path`` itself if it is a folder, else a safe extraction of it."""
    from optislip.cosim.master import _tmp_root, safe_extract

    path = Path(path)
    if path.is_dir():
        return path
    if not path.is_file():
        raise FileNotFoundError(f"SSP package not found: {path}")
    folder = Path(dest) if dest is not None else Path(tempfile.mkdtemp(prefix="ssp-", dir=_tmp_root()))
    try:
        # the FMUs inside count, with their entries, against the package's size and entry caps
        safe_extract(path, folder, nested=(".fmu",))
    except BaseException:
        if dest is None:
            shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder


def read_ssp(path: str | Path, *, extract_dir: str | Path | None = None) -> System:
    """The ``System`` of an SSP 1.0 package (an ``.ssp`` archive or its extracted folder).

    Components are the SSD's FMU components (their files under the package, safe-extracted), start values
    come from their parameter bindings (an .ssv ``source`` or inline ``ssd:ParameterValues``), connections
    from ``ssd:Connections``, the step from the OSP ``FixedStepAlgorithm`` annotation (else the
    ``org.optislip`` one, else 1 ms), the stop time from ``ssd:DefaultExperiment``. The ``org.optislip``
    annotation (packages written by :func:`write_ssp`) adds the coupling, order, stop signal and the
    scenario (``System.metadata['ssp']``). Raises ValueError naming the problem for anything unsupported.
    """
    root = open_package(path, extract_dir)
    ssd_path = root / SSD_NAME
    if not ssd_path.is_file():
        raise ValueError(f"{path}: no {SSD_NAME} in the package")
    ssd = _parse_xml(ssd_path, f"{path}: {SSD_NAME}")
    if ssd.tag != _q("ssd", "SystemStructureDescription"):
        raise ValueError(f"{path}: the root element is {ssd.tag}, expected ssd:SystemStructureDescription (SSP 1.0)")
    info: dict[str, Any] = {}
    for ann in ssd.findall("ssd:Annotations/ssc:Annotation", _NS):
        if ann.get("type") == OPTISLIP_ANNOTATION:
            el = ann.find("os:System", _NS)
            if el is not None and el.text:
                try:
                    info = json.loads(el.text)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}: the {OPTISLIP_ANNOTATION} annotation is not valid JSON ({exc})") from None
    sys_el = ssd.find("ssd:System", _NS)
    if sys_el is None:
        raise ValueError(f"{path}: no ssd:System")
    components = []
    for el in sys_el.findall("ssd:Elements/*", _NS):
        name = el.get("name")
        if el.tag != _q("ssd", "Component"):
            raise ValueError(f"{path}: element {name!r}: only ssd:Component elements are supported (got {el.tag})")
        ctype = el.get("type", FMU_MIME)
        if ctype != FMU_MIME:
            raise ValueError(f"{path}: component {name!r}: type {ctype!r} is not an FMU ({FMU_MIME})")
        fmu = _package_path(root, el.get("source", ""), f"{path}: component {name!r}")
        start: dict[str, Any] = {}
        for pb in el.findall("ssd:ParameterBindings/ssd:ParameterBinding", _NS):
            if pb.get("prefix"):
                raise ValueError(f"{path}: component {name!r}: parameter binding prefixes are not supported")
            src = pb.get("source")
            if src:
                ssv = _package_path(root, src, f"{path}: component {name!r} parameter binding")
                start.update(_parse_parameter_set(_parse_xml(ssv, f"{path}: {src}"), f"{path}: {src}"))
            else:
                inline = pb.find("ssd:ParameterValues/ssv:ParameterSet", _NS)
                if inline is not None:
                    start.update(_parse_parameter_set(inline, f"{path}: component {name!r}"))
        components.append(Component(str(name), fmu, start, role=str(name)))
    connections = []
    for c in sys_el.findall("ssd:Connections/ssd:Connection", _NS):
        if c.find("ssc:LinearTransformation", _NS) is not None or len(list(c)):
            raise ValueError(f"{path}: connection {c.attrib}: transformations are not supported")
        try:
            connections.append(Connection((c.attrib["startElement"], c.attrib["startConnector"]),
                                          (c.attrib["endElement"], c.attrib["endConnector"])))
        except KeyError as exc:
            raise ValueError(f"{path}: a connection lacks the attribute {exc}") from None
    step = _experiment_value(info.get("step"), f"{path}: {OPTISLIP_ANNOTATION} annotation step") \
        if info.get("step") is not None else None
    fs = ssd.find("ssd:DefaultExperiment/ssd:Annotations/ssc:Annotation/osp:Algorithm/osp:FixedStepAlgorithm", _NS)
    if fs is not None and fs.get("baseStepSize"):
        step = _experiment_value(fs.get("baseStepSize"), f"{path}: osp:FixedStepAlgorithm baseStepSize")
    de = ssd.find("ssd:DefaultExperiment", _NS)
    if de is not None and de.get("stopTime"):
        stop_time = _experiment_value(de.get("stopTime"), f"{path}: DefaultExperiment stopTime")
    else:
        stop_time = _experiment_value(info.get("stop_time", 300.0),
                                      f"{path}: {OPTISLIP_ANNOTATION} annotation stop_time")
    if de is not None and de.get("startTime"):
        start = _experiment_value(de.get("startTime"), f"{path}: DefaultExperiment startTime", zero=True)
        if start != 0.0:
            raise ValueError(f"{path}: DefaultExperiment startTime = {de.get('startTime')}: expected 0")
    stop_signal = tuple(info["stop_signal"]) if info.get("stop_signal") else None
    metadata = dict(info.get("metadata") or {})
    metadata["ssp"] = info
    metadata["ssp_path"] = str(path)
    return System(
        name=ssd.get("name") or sys_el.get("name") or Path(path).stem,
        components=tuple(components),
        connections=tuple(connections),
        step=float(step) if step else 1e-3,
        stop_time=float(stop_time),
        order=tuple(info.get("order") or ()),
        coupling=str(info.get("coupling") or "gauss-seidel"),
        stop_signal=stop_signal,
        metadata=metadata,
    )


def is_ssp(spec: Any) -> bool:
    """Whether ``spec`` names an SSP package (a path ending in .ssp)."""
    return isinstance(spec, (str, os.PathLike)) and str(spec).lower().endswith(".ssp")


def extract_to(path: str | Path, dest: str | Path) -> Path:
    """Extract an SSP package into ``dest`` (safe extraction; see the module docstring)."""
    dest = Path(dest)
    if dest.exists() and any(dest.iterdir()):
        raise ValueError(f"extraction folder {dest} is not empty")
    return open_package(path, dest)


__all__ = ["write_ssp", "read_ssp", "system_to_ssp", "is_ssp", "scenario_to_dict",
           "scenario_from_annotation", "open_package", "extract_to"]

