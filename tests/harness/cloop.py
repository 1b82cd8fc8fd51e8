"""Build and drive ``cloop.c`` (a small C co-simulation master, Jacobi) on a ``System``: natively for valgrind
(tests/test_valgrind.py), cross-compiled with ziglang for wine64 and qemu-user (tests/test_platforms.py)."""

from __future__ import annotations

import shutil
import subprocess
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent


def build_cloop(out_dir: str | Path) -> Path:
    """Compile cloop.c (with debug information, for valgrind's reports) → the executable."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise FileNotFoundError("no C compiler (cc) on PATH")
    exe = Path(out_dir) / "cloop"
    subprocess.run([cc, "-std=c99", "-D_DEFAULT_SOURCE", "-O1", "-g", "-Wall", "-Wextra", "-Werror",
                    str(HERE / "cloop.c"), "-o", str(exe), "-ldl"], check=True, capture_output=True, text=True)
    return exe


def five_fmu_system(fmus):
    """The RLS closed loop on D with the MLP estimator as a shadow (inputs connected, output unused): all five
    models of the project in one loop."""
    from dataclasses import replace

    from optislip.cosim.scenarios import paper_scenario
    from optislip.cosim.system import Component, Connection, braking_system

    sc = paper_scenario("D")
    sys_ = braking_system(sc, controller="smc", estimator="rls", fmus=fmus, coupling="jacobi")
    est = sys_.component("estimator")
    shadow = Component("shadow", fmus["slip_estimator"], dict(est.start_values), role="estimator")
    conns = [Connection(c.source, ("shadow", c.target[1])) for c in sys_.connections if c.target[0] == "estimator"]
    return replace(sys_, components=sys_.components + (shadow,), connections=sys_.connections + tuple(conns),
                   order=sys_.order + ("shadow",))


def build_cloop_for(target: str, out_dir: str | Path) -> Path:
    """cloop.c cross-compiled with ziglang for one ``cosim.platforms`` target (the FMUs' ``-ffp-contract=off``,
    so the driver adds no fused rounding of its own; their ``-O2`` and ``-s`` too, so that zig links the C
    runtime it built for the FMUs instead of building a second one, minutes in a fresh environment)."""
    import sys

    from optislip.cosim.platforms import TARGETS

    t = TARGETS[target]
    exe = Path(out_dir) / f"cloop-{target}{'.exe' if t.system == 'windows' else ''}"
    cmd = [sys.executable, "-m", "ziglang", "cc", "-target", t.zig_triple, "-std=c99", "-D_DEFAULT_SOURCE", "-O2",
           "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", str(HERE / "cloop.c"), "-o", str(exe)]
    cmd += ["-s"] + ([] if t.system == "windows" else ["-ldl"])
    subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=out_dir)
    return exe


def host_path(path: Path, target: str) -> str:
    """``path`` as the driver of ``target`` sees it (wine maps the Unix root to drive Z:)."""
    return f"Z:{path.as_posix()}" if target.endswith("-windows") else str(path)


def write_plan(system, folder: str | Path, max_steps: int = 200000, target: str = "x86_64-linux",
               watch: tuple[tuple[str, str], ...] = ()) -> Path:
    """The cloop plan of ``system`` (FMUs extracted under ``folder``); start values and connections by vr.
    ``target``: whose binaries the plan loads (a ``cosim.platforms`` target name); ``watch``: (instance,
    Float64 output) pairs printed every 250 steps and at the end."""
    from fmpy import read_model_description

    from optislip.cosim.platforms import TARGETS

    folder = Path(folder)
    index = {c.name: i for i, c in enumerate(system.components)}
    vrs: dict[str, dict[str, tuple[int, str]]] = {}
    lines = [f"step {system.step!r}", f"maxsteps {max_steps}"]
    for comp in system.components:
        md = read_model_description(str(comp.fmu))
        v3 = md.fmiVersion.startswith("3")
        dest = folder / f"{comp.name}-fmu"
        with zipfile.ZipFile(comp.fmu) as zf:
            zf.extractall(dest)
        t = TARGETS[target]
        folder_name = t.name if v3 else t.fmi2_folder
        so = dest / "binaries" / str(folder_name) / f"{md.coSimulation.modelIdentifier}{t.suffix}"
        token = md.instantiationToken if v3 else md.guid
        lines.append(f"fmu {3 if v3 else 2} {host_path(so, target)} {token} {(dest / 'resources').as_uri()}/")
        vrs[comp.name] = {v.name: (v.valueReference, v.type) for v in md.modelVariables}
    for comp in system.components:
        for name, value in comp.start_values.items():
            vr, typ = vrs[comp.name][name]
            code = "r" if typ in ("Real", "Float64") else "b" if typ == "Boolean" else "i"
            lines.append(f"start {index[comp.name]} {code} {vr} {float(value)!r}")
    for c in system.connections:
        lines.append(f"conn {index[c.source[0]]} {vrs[c.source[0]][c.source[1]][0]} "
                     f"{index[c.target[0]]} {vrs[c.target[0]][c.target[1]][0]}")
    for inst, var in watch:
        lines.append(f"watch {index[inst]} {vrs[inst][var][0]}")
    if system.stop_signal:
        inst, var = system.stop_signal
        lines.append(f"stop {index[inst]} {vrs[inst][var][0]}")
    plan = folder / "plan.txt"
    plan.write_text("\n".join(lines) + "\n")
    return plan


def parse_output(text: str) -> tuple[int, dict[tuple[int, int], float]]:
    """(steps, {(instance index, vr): final value}) from cloop's stdout."""
    steps, out = -1, {}
    for line in text.splitlines():
        parts = line.split()
        if parts[:1] == ["steps"]:
            steps = int(parts[1])
        elif parts[:1] == ["out"]:
            out[(int(parts[1]), int(parts[2]))] = float(parts[3])
    return steps, out


def parse_trace(text: str) -> dict[tuple[int, int, int], float]:
    """{(step, instance index, vr): value} of the watched outputs from cloop's stdout."""
    return {(int(p[1]), int(p[2]), int(p[3])): float(p[4])
            for p in (line.split() for line in text.splitlines()) if p[:1] == ["at"]}
