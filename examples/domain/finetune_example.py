"""From your domain file to a fine-tuned estimator FMU and a closed-loop run on one of your surfaces.

Usage: python finetune_example.py DOMAIN.toml OUT_DIR [--recipe finetune] [--no-report]

1. ``optislip train --recipe finetune --domain DOMAIN.toml --out OUT_DIR/finetuned.onnx``: the shipped
   estimator fine-tuned on the domain's plants; prints the report (shipped vs fine-tuned on held-out curves
   and scenarios of the domain) and writes it beside the model (``finetuned.domain_report.json``/``.md``);
2. ``optislip export``: the model as an estimator FMU, whose provenance names the domain file's SHA-256;
3. a scenario made from the domain's first parameter-set surface (its top speed, a mid-range vehicle) and
   ``optislip simulate SCENARIO --estimator OUT_DIR/finetuned.fmu``: the closed loop with that FMU.

It uses only the ``optislip`` command line (run here as ``python -m optislip.cosim.cli``). docs/domain.md.
"""

import json
import subprocess
import sys
import tomllib
from pathlib import Path


def optislip(*args: str) -> str:
    """Run one optislip command; its output, or exit with its error."""
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(proc.stderr.strip() or f"optislip {args[0]} failed")
    return proc.stdout


def scenario_toml(domain: dict) -> str:
    """A scenario on the first surface given as parameters, at the domain's top speed, mid-range vehicle."""
    surface = next(s for s in domain["surfaces"] if "magic_formula" in s or "burckhardt" in s)
    if "magic_formula" in surface:
        p = surface["magic_formula"]
        friction = f"magic_formula = {{ B = {p['B']}, C = {p['C']}, D = {p['D']}, E = {p['E']} }}"
    else:
        p = surface["burckhardt"]
        friction = f"burckhardt = [{p['c1']}, {p['c2']}, {p['c3']}]"
    mid = {k: sum(domain["vehicle"][k]) / 2 for k in ("mass", "inertia", "radius")}
    return (f'name = "domain-example"\nv0 = {domain["speed"][1]}\n[vehicle]\nmass = {mid["mass"]}\n'
            f'inertia = {mid["inertia"]}\nradius = {mid["radius"]}\n[[segments]]\n{friction}\n')


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        sys.exit(__doc__)
    domain_file, out = Path(argv[0]), Path(argv[1])
    recipe = argv[argv.index("--recipe") + 1] if "--recipe" in argv else "finetune"
    out.mkdir(parents=True, exist_ok=True)
    model, fmu = out / "finetuned.onnx", out / "finetuned.fmu"
    print(optislip("train", "--recipe", recipe, "--domain", str(domain_file), "--work", str(out / "work"),
                   "--out", str(model), *(["--no-report"] if "--no-report" in argv else [])))
    optislip("export", str(model), "--out", str(fmu))
    with open(domain_file, "rb") as fh:
        domain = tomllib.load(fh)
    scenario = out / "scenario.toml"
    scenario.write_text(scenario_toml(domain))
    m = json.loads(optislip("simulate", str(scenario), "--estimator", str(fmu), "--controller", "pi", "--json"))
    gap = 100 * (m["stopping_distance_m"] / m["oracle_distance_m"] - 1)
    print(f"closed loop with {fmu.name}: stopping distance {m['stopping_distance_m']:.2f} m, oracle "
          f"{m['oracle_distance_m']:.2f} m (gap {gap:+.2f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
