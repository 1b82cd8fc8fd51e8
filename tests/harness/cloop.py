"""Build and drive ``cloop.c`` (a small C co-simulation master, Jacobi, for valgrind) on a ``System``."""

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


def write_plan(system, folder: str | Path, max_steps: int = 200000) -> Path:
    """The cloop plan of ``system`` (FMUs extracted under ``folder``); start values and connections by vr."""
    from fmpy import read_model_description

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
        so = dest / "binaries" / ("x86_64-linux" if v3 else "linux64") / f"{md.coSimulation.modelIdentifier}.so"
        token = md.instantiationToken if v3 else md.guid
        lines.append(f"fmu {3 if v3 else 2} {so} {token} {(dest / 'resources').as_uri()}/")
        vrs[comp.name] = {v.name: (v.valueReference, v.type) for v in md.modelVariables}
    for comp in system.components:
        for name, value in comp.start_values.items():
            vr, typ = vrs[comp.name][name]
            code = "r" if typ in ("Real", "Float64") else "b" if typ == "Boolean" else "i"
            lines.append(f"start {index[comp.name]} {code} {vr} {float(value)!r}")
    for c in system.connections:
        lines.append(f"conn {index[c.source[0]]} {vrs[c.source[0]][c.source[1]][0]} "
                     f"{index[c.target[0]]} {vrs[c.target[0]][c.target[1]][0]}")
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
