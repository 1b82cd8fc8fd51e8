"""Checks of an estimator model on braking scenarios (issue 7 measurements; prints tables, asserts nothing).

``check MODEL.onnx``: the NumPy reference loop with the estimator in the loop, on the paper's scenarios;
``fmu-check MODEL.onnx [--rls]``: the same through the real FMUs (the model exported with ``cosim.export``,
run with ``cosim.simulate``), beside the paper's Tables II/III; ``robustness-check MODEL.onnx[,MODEL2...] [--rls]``:
scenarios never used in training (other surfaces, vehicles, noise, distance switches, Magic Formula).

Usage: ``PYTHONPATH=. python3 benchmarks/estimator_checks.py fmu-check models/slip_mlp.onnx --rls``.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cosim  # noqa: E402
import cosim.export as export  # noqa: E402
import cosim.scenarios as scen  # noqa: E402
from estimator.improved import comparison_table, paper_comparison  # noqa: E402

#: Robustness scenarios outside the paper's 15 (not used in training; scenario tables of ``cosim.scenarios``).
ROBUSTNESS_SCENARIOS: tuple[dict[str, Any], ...] = (
    {"name": "dry_concrete", "segments": [{"surface": "dry_concrete"}]},
    {"name": "wet_cobblestone", "segments": [{"surface": "wet_cobblestone"}]},
    {"name": "dry_cobblestone(peak 0.40)", "segments": [{"surface": "dry_cobblestone"}]},
    {"name": "cube-edge B(0.3,90,0.05)-B(1.35,22,0.58)", "segments": [
        {"burckhardt": [0.3, 90.0, 0.05], "until_time": 2.5}, {"burckhardt": [1.35, 22.0, 0.58]}]},
    {"name": "5 segments by distance D-W-S-W-D", "segments": [
        {"surface": "dry_asphalt", "until_distance": 80.0}, {"surface": "wet_asphalt", "until_distance": 160.0},
        {"surface": "snow", "until_distance": 240.0}, {"surface": "wet_asphalt", "until_distance": 320.0},
        {"surface": "dry_asphalt"}]},
    {"name": "heavy wheel W-S-D, v0 60", "v0": 60.0, "vehicle": {"mass": 3000.0, "inertia": 1.2, "radius": 0.4},
     "segments": [{"surface": "wet_asphalt", "until_time": 2.0}, {"surface": "snow", "until_time": 4.0},
                  {"surface": "dry_asphalt"}]},
    {"name": "light wheel D-S-W, v0 40", "v0": 40.0, "vehicle": {"mass": 900.0, "inertia": 0.3, "radius": 0.28},
     "segments": [{"surface": "dry_asphalt", "until_time": 1.5}, {"surface": "snow", "until_time": 3.0},
                  {"surface": "wet_asphalt"}]},
    {"name": "noisy D-S-D", "sensors": {"speed_noise_std": 0.05, "wheel_speed_noise_std": 0.01, "seed": 3},
     "segments": [{"surface": "dry_asphalt", "until_time": 2.0}, {"surface": "snow", "until_time": 4.0},
                  {"surface": "dry_asphalt"}]},
    {"name": "MF tyres 3 segments", "segments": [
        {"magic_formula": {"B": 10.0, "C": 1.9, "D": 1.0, "E": 0.97}, "until_time": 2.0},
        {"magic_formula": {"B": 5.0, "C": 2.0, "D": 0.3, "E": 1.0}, "until_time": 4.0},
        {"magic_formula": {"B": 12.0, "C": 2.3, "D": 0.82, "E": 1.0}}]},
)



def main(argv: list[str] | None = None) -> int:
    """Run one of the checks (see the module docstring)."""
    import argparse

    p = argparse.ArgumentParser(prog="benchmarks/estimator_checks.py", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("check", "fmu-check", "robustness-check"):
        c = sub.add_parser(name)
        c.add_argument("model")
        c.add_argument("--scenarios", default="paper")
        c.add_argument("--out", default=None, help="write the Markdown table (and a .json of the rows) here")
        c.add_argument("--oracle-cache", default="/tmp/optislip_oracle_cache.json")
        c.add_argument("--rls", action="store_true", help="fmu-check: also run our RLS FMU")
        c.add_argument("--fmi", type=int, default=2)
    a = p.parse_args(argv)
    logf = lambda s: print(s, flush=True)  # noqa: E731
    names = list(scen.PAPER_SCENARIOS) if a.scenarios == "paper" else a.scenarios.split(",")
    if a.cmd == "robustness-check":
        models = a.model.split(",")
        fmus = {}
        for m in models:
            fmus[m] = Path(tempfile.mkdtemp(prefix="optislip_fmu_")) / "slip_estimator.fmu"
            export.export_estimator_fmu(m, fmus[m], a.fmi, log=None)
        ests = models + (["rls"] if a.rls else [])
        lines = ["| Scenario | controller | oracle m | " + " | ".join(
            f"{Path(e).stem} RMSE / gap %" for e in ests) + " |", "|---|---|---:|" + "---:|" * len(ests)]
        for spec in ROBUSTNESS_SCENARIOS:
            sc = scen.scenario_from_dict(dict(spec))
            for c in ("pi", "smc"):
                cells = []
                od = None
                for e in ests:
                    m = cosim.simulate(sc, controller=c, estimator=str(fmus.get(e, e)), fmi_version=a.fmi,
                                       oracle=od is None).metrics
                    od = m["oracle_distance_m"] if od is None else od
                    gap = 100.0 * (m["stopping_distance_m"] / od - 1.0) if m["stopping_distance_m"] else math.nan
                    cells.append(f"{m['rmse_slip_opt']:.4f} / {gap:+.2f}")
                lines.append(f"| {sc.name} | {c} | {od:.1f} | " + " | ".join(cells) + " |")
                logf(lines[-1])
        text = "\n".join(lines)
        logf(text)
        if a.out:
            Path(a.out).write_text(text + "\n")
        return 0
    if a.cmd == "check":
        res = paper_comparison(a.model, [scen.load_scenario(n) for n in names], log=logf,
                               oracle_cache=a.oracle_cache)
        text, rows = res["markdown"], res["rows"]
    else:
        fmu = Path(tempfile.mkdtemp(prefix="optislip_fmu_")) / "slip_estimator.fmu"
        export.export_estimator_fmu(a.model, fmu, a.fmi, log=None)
        rows, rls, oracle = {}, {}, {}
        t0 = time.perf_counter()
        for n in names:
            rows[n], rls[n] = {}, {}
            for c in ("none", "pi", "smc"):
                m = cosim.simulate(n, controller=c, estimator=str(fmu), fmi_version=a.fmi).metrics
                rows[n][c] = m
                if c != "none":
                    oracle[f"{n}/{c}"] = m["oracle_distance_m"]
                if a.rls:
                    rls[n][c] = cosim.simulate(n, controller=c, estimator="rls", fmi_version=a.fmi,
                                               oracle=False).metrics
            logf(f"{n}: " + ", ".join(f"{c} rmse {rows[n][c]['rmse_slip_opt']:.4f} "
                                       f"d {rows[n][c]['stopping_distance_m']:.1f}" for c in ("none", "pi", "smc"))
                 + f"  ({time.perf_counter() - t0:.0f} s)")
        text, _ = comparison_table(rows, oracle, rls if a.rls else None)
        logf(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
        Path(a.out).with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float) + "\n")
    return 0




if __name__ == "__main__":
    sys.exit(main())
