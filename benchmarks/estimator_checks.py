"""Checks of an estimator model on braking scenarios (issue 7 measurements; prints tables, asserts nothing).

``check MODEL.onnx``: the NumPy reference loop with the estimator in the loop, on the paper's scenarios;
``random-check MODEL.onnx[,MODEL2...] [--rls] [--n 40] [--seed 2026]``: seeded random scenarios no training
run used (generator: :func:`random_scenarios`), summarised as RMSE and stopping-distance gap to the oracle;
``fmu-check MODEL.onnx [--rls]``: the same through the real FMUs (the model exported with ``cosim.export``,
run with ``cosim.simulate``), beside the paper's Tables II/III; ``robustness-check MODEL.onnx[,MODEL2...] [--rls]``:
scenarios never used in training (other surfaces, vehicles, noise, distance switches, Magic Formula);
``lock-check any``: the open-loop rows where the wheel locks, and the estimates (of any estimator) that could
beat the paper there (:func:`lock_check`; the model argument is ignored).

Usage: ``python3 benchmarks/estimator_checks.py fmu-check models/slip_mlp.onnx --rls``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable

from optislip import cosim
import optislip.cosim.export as export
import optislip.cosim.scenarios as scen
from optislip.estimator.closed_loop_check import comparison_table, paper_comparison

#: Samples after the lock before the window (P = 50) holds only locked pairs (lock-check).
P_SETTLE = 50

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


def random_scenarios(n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` random scenario tables, drawn afresh from ``seed`` (a stream no training run uses).

    - runway: 1-4 segments, switching after 0.7-3 s or 30-150 m each (half the scenarios by distance);
    - surfaces: Burckhardt (c1, c2, c3) uniform in the paper's friction cube, a quarter of them with one
      coefficient on the cube's edge, kept if plausible (mu(1) >= 0.05, peak mu* >= 0.1) with lambda* in
      [0.03, 0.35] (the estimator's clamp range with margin); or, in a fifth of the scenarios, Magic-Formula
      tyres (B 6-14, C 1.5-2.2, D 0.2-1.2, E 0.8-1) with lambda* in the same range;
    - vehicle: mass 800-3000 kg (log-uniform), radius 0.25-0.5 m, inertia such that the slip loop's gain
      r^2 M / J lies within 0.5-2x the paper vehicle's (the controller's default gains are tuned for that
      vehicle; outside this band the oracle itself oscillates, which says nothing about the estimator);
    - v0 30-90 m/s; sensor noise (v <= 0.05 m/s, omega <= 0.02 rad/s) in 30 % of the scenarios.
    """
    import numpy as np

    from optislip.common.friction import Burckhardt, MagicFormula
    from optislip.common.vehicle import Vehicle

    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6F70]))
    cube = ((0.15, 1.40), (20.0, 100.0), (0.05, 0.60))
    paper = Vehicle()
    paper_gain = paper.radius ** 2 * paper.mass / paper.inertia

    def burckhardt() -> dict[str, Any]:
        while True:
            c = [float(rng.uniform(lo, hi)) for lo, hi in cube]
            if rng.random() < 0.25:
                k = int(rng.integers(3))
                c[k] = cube[k][int(rng.integers(2))]
            f = Burckhardt(*c)
            lam, mu = f.peak()
            if 0.03 <= lam <= 0.35 and mu >= 0.1 and float(f.mu(1.0)) >= 0.05:
                return {"burckhardt": c}

    def magic_formula() -> dict[str, Any]:
        while True:
            b = {"B": float(rng.uniform(6, 14)), "C": float(rng.uniform(1.5, 2.2)),
                 "D": float(rng.uniform(0.2, 1.2)), "E": float(rng.uniform(0.8, 1.0))}
            lam, _ = MagicFormula(**b).peak()
            if 0.03 <= lam <= 0.35:
                return {"magic_formula": b}

    out = []
    for k in range(n):
        surface = magic_formula if rng.random() < 0.2 else burckhardt
        by_distance = rng.random() < 0.5
        segments, end = [], 0.0
        n_seg = int(rng.integers(1, 5))
        for i in range(n_seg):
            seg = surface()
            if i < n_seg - 1:
                end += float(rng.uniform(30, 150) if by_distance else rng.uniform(0.7, 3.0))
                seg["until_distance" if by_distance else "until_time"] = end
            segments.append(seg)
        mass = float(np.exp(rng.uniform(np.log(800.0), np.log(3000.0))))
        radius = float(rng.uniform(0.25, 0.5))
        inertia = radius ** 2 * mass / (paper_gain * float(np.exp(rng.uniform(np.log(0.5), np.log(2.0)))))
        sc: dict[str, Any] = {"name": f"random{k}", "v0": float(rng.uniform(30, 90)), "segments": segments,
                              "vehicle": {"mass": mass, "inertia": inertia, "radius": radius}}
        if rng.random() < 0.3:
            sc["sensors"] = {"speed_noise_std": float(rng.uniform(0, 0.05)),
                             "wheel_speed_noise_std": float(rng.uniform(0, 0.02)), "seed": k}
        out.append(sc)
    return out


def random_check(models: list[str], *, rls: bool, n: int, seed: int, fmi: int, log: Callable[[str], None],
                 params: dict[str, float] | None = None) -> str:
    """Every model (and our RLS) on :func:`random_scenarios` with PI and SMC; per-run lines, then a summary
    table: mean RMSE of lambda*, mean / 90th percentile / max stopping-distance gap to the oracle, runs > 1 %."""
    import numpy as np

    fmus = {m: str(export.ensure_estimator_fmu(m, fmi)) for m in models}
    ests = models + (["rls"] if rls else [])
    res: dict[str, list[tuple[float, float]]] = {e: [] for e in ests}
    t0 = time.perf_counter()
    for spec in random_scenarios(n, seed):
        sc = scen.scenario_from_dict(spec)
        for c in ("pi", "smc"):
            od = None
            cells = []
            for e in ests:
                m = cosim.simulate(sc, controller=c, estimator=fmus.get(e, e), fmi_version=fmi,
                                   oracle=od is None, estimator_params=params if e in fmus else None).metrics
                od = m["oracle_distance_m"] if od is None else od
                d = m["stopping_distance_m"]
                gap = 100.0 * (d / od - 1.0) if d is not None and od else math.inf  # inf: did not stop
                res[e].append((m["rmse_slip_opt"], gap))
                cells.append(f"{m['rmse_slip_opt']:.4f} / {gap:+.2f} %")
            log(f"{sc.name} ({len(sc.segments)} segments) {c}: " + " | ".join(cells)
                + f"  ({time.perf_counter() - t0:.0f} s)")
    lines = [f"Random scenarios: {n} x (PI, SMC), seed {seed}", "",
             "| estimator | RMSE mean | gap mean % | gap p90 % | gap max % | runs > 1 % |",
             "|---|---:|---:|---:|---:|---:|"]
    for e in ests:
        r = np.array(res[e])
        lines.append(f"| {Path(e).stem} | {r[:, 0].mean():.4f} | {r[:, 1].mean():+.3f} | "
                     f"{np.percentile(r[:, 1], 90):+.3f} | {r[:, 1].max():+.2f} | {(r[:, 1] > 1.0).sum()} / {len(r)} |")
    return "\n".join(lines)


def lock_check(names: list[str], *, log: Callable[[str], None]) -> str:
    """Open loop: where the wheel is locked, is there ANY estimate that beats the paper's numbers?

    With the wheel locked (omega = 0) every pair the estimator inverts is (1, Tb / (r M g)): the same window
    on every surface, so every estimator fed these windows (MLP, RLS, any) gives one value c for the whole
    locked phase, whatever surface is in force. The RMSE over the run is then at least
    sqrt(sum over locked samples of (c - lambda*)^2 / samples). Per row: the range of c that keeps this bound
    below the better paper estimator; per group of rows with the same initial surface (same Tb, so the same
    locked window): the c that would do so in every row of the group."""
    import numpy as np

    from optislip.estimator.paper import TABLE2_OPEN_LOOP

    cs = np.linspace(0.0, 0.5, 50001)
    groups: dict[float, list[str]] = {}
    feasible: dict[float, np.ndarray] = {}
    lines = ["| Scenario | locked share | locked window (lambda, mu) | lambda* while locked | paper best | "
             "estimates that could beat it |", "|---|---:|---|---|---:|---|"]
    for name in names:
        r = cosim.simulate(name, controller="none", estimator="rls", oracle=False, record=["plant.slip"])
        n = len(r.t) - 1
        locked = r.signals["plant.slip"][:n] >= 1.0 - 1e-9
        if not locked.any():
            continue
        lam, mu = r.signals["estimator.slip_meas"][:n][locked], r.signals["estimator.mu_meas"][:n][locked]
        truth = r.signals["plant.slip_opt_true"][:n][locked]
        if np.ptp(lam[P_SETTLE:]) != 0.0 or np.ptp(mu[P_SETTLE:]) != 0.0:
            raise RuntimeError(f"{name}: the locked window is not constant; the bound does not apply")
        ref = min(TABLE2_OPEN_LOOP[name]["mlp"], TABLE2_OPEN_LOOP[name]["rls"])
        bound = np.sqrt(((cs[:, None] - truth[None, :]) ** 2).sum(axis=1) / n)
        ok = bound < ref
        key = round(float(mu[-1]), 9)
        groups.setdefault(key, []).append(name)
        feasible[key] = feasible.get(key, np.ones_like(ok)) & ok
        span = f"[{cs[ok].min():.3f}, {cs[ok].max():.3f}]" if ok.any() else "none"
        lines.append(f"| {name} | {100 * locked.mean():.0f} % | ({lam[-1]:.3f}, {mu[-1]:.4f}) | "
                     f"{', '.join(f'{v:.3f}' for v in sorted(set(np.round(truth, 3))))} | {ref:.4f} | {span} |")
        log(lines[-1])
    lines.append("")
    for key, rows in groups.items():
        ok = feasible[key]
        lines.append(f"Rows sharing the locked window mu = {key:.4f} ({', '.join(rows)}): one estimate beating the "
                     f"paper in all of them: {f'[{cs[ok].min():.3f}, {cs[ok].max():.3f}]' if ok.any() else 'none exists'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run one of the checks (see the module docstring)."""
    import argparse

    p = argparse.ArgumentParser(prog="benchmarks/estimator_checks.py", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("check", "fmu-check", "robustness-check", "random-check", "lock-check"):
        c = sub.add_parser(name)
        c.add_argument("model")
        c.add_argument("--scenarios", default="paper")
        c.add_argument("--out", default=None, help="write the Markdown table (and a .json of the rows) here")
        c.add_argument("--oracle-cache", default="/tmp/optislip_oracle_cache.json")
        c.add_argument("--rls", action="store_true", help="fmu-check: also run our RLS FMU")
        c.add_argument("--fmi", type=int, default=2)
        c.add_argument("--n", type=int, default=40, help="random-check: number of scenarios")
        c.add_argument("--seed", type=int, default=2026, help="random-check: generator seed")
        c.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                       help="a start value for the model's estimator FMU (e.g. min_speed=5); repeatable")
    a = p.parse_args(argv)
    logf = lambda s: print(s, flush=True)  # noqa: E731
    from optislip.common.start_values import parse_start_values
    from optislip.cosim import build

    table = build.load_model(build.SOURCES_ROOT / "slip_estimator").variables  # each exported estimator FMU's
    settable = {v["name"]: v["type"] for v in table if v["causality"] == "parameter"}
    params, problems = parse_start_values(a.param, settable, option="--param")
    if problems:
        p.error("; ".join(problems))
    names = list(scen.PAPER_SCENARIOS) if a.scenarios == "paper" else a.scenarios.split(",")
    if a.cmd == "lock-check":
        text = lock_check(names, log=logf)
        logf(text)
        if a.out:
            Path(a.out).write_text(text + "\n")
        return 0
    if a.cmd == "random-check":
        text = random_check(a.model.split(","), rls=a.rls, n=a.n, seed=a.seed, fmi=a.fmi, log=logf, params=params)
        logf(text)
        if a.out:
            Path(a.out).write_text(text + "\n")
        return 0
    if a.cmd == "robustness-check":
        models = a.model.split(",")
        fmus = {m: export.ensure_estimator_fmu(m, a.fmi) for m in models}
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
                                       oracle=od is None, estimator_params=params if e in fmus else None).metrics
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
        fmu = export.ensure_estimator_fmu(a.model, a.fmi)
        rows, rls, oracle = {}, {}, {}
        t0 = time.perf_counter()
        for n in names:
            rows[n], rls[n] = {}, {}
            for c in ("none", "pi", "smc"):
                m = cosim.simulate(n, controller=c, estimator=str(fmu), fmi_version=a.fmi,
                                   estimator_params=params).metrics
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
