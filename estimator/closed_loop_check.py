"""The fast closed-loop check of an estimator model: the paper's scenarios (or any) in the NumPy reference
closed loop with the estimator in the loop (FMU-exact inversion, window, fallback, clip, envelope), batched,
and the comparison with the paper's Tables II and III. The FMU campaign (``cosim``) is the confirmation.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .closed_loop_data import BatchEstimator, ControllerMirror
from .reference import simulate_batch


def closed_loop_eval(model_path: str | Path, scenarios: Sequence[Any], controller: str, *,
                     log: Callable[[str], None] | None = None, oracle: bool = False) -> list[dict[str, Any]]:
    """Run ``scenarios`` (objects with ``name``, ``segments`` (``friction``, ``until_time``,
    ``until_distance``), ``v0``, ``vehicle``, ``step``, ``stop_speed``, ``t_max``, ``brake_torque_request(c)``,
    e.g. :class:`cosim.scenarios.Scenario`) in the NumPy reference loop with this estimator (or the oracle
    set-point) and return per-scenario metrics like the campaign's: rmse_slip_opt, stopping_distance_m,
    braking_time_s. All scenarios must share vehicle and step."""
    scs = list(scenarios)
    B = len(scs)
    veh, step = scs[0].vehicle, scs[0].step
    if any(s.vehicle != veh or s.step != step for s in scs):
        raise ValueError("closed_loop_eval needs one vehicle and one step for all scenarios")
    t_max = max(s.t_max for s in scs)
    segs = [list(s.segments) for s in scs]
    max_seg = max(len(s) for s in segs)
    models = np.array([s[0].friction.model for s in segs])
    ptab = np.zeros((B, max_seg, 4))
    for i, s in enumerate(segs):
        for j, sg in enumerate(s):
            ptab[i, j] = sg.friction.params
    seg = np.zeros(B, np.int64)

    def friction(t: float, x: np.ndarray):
        for i, s in enumerate(segs):
            while seg[i] < len(s) - 1:
                sg = s[seg[i]]
                if (sg.until_time is not None and t >= sg.until_time) or \
                        (sg.until_distance is not None and x[i] >= sg.until_distance):
                    seg[i] += 1
                else:
                    break
        return models, ptab[np.arange(B), seg]

    tb = np.array([s.brake_torque_request(controller) for s in scs])
    est = None if oracle else BatchEstimator(model_path, B, veh, step)
    mirror = ControllerMirror(controller, tb, step)
    st = {"tw_prev": np.zeros(B), "v_prev": None, "tw_log": []}

    def slip_ref(t: float, v: np.ndarray, slip: np.ndarray) -> np.ndarray:
        active = v >= scs[0].stop_speed
        if st["v_prev"] is not None:
            active = active & (st["v_prev"] >= scs[0].stop_speed)
        w = v * (1.0 - slip) / veh.radius
        ref = est.sample(v, w, st["tw_prev"], active)
        # The torque applied over [t, t + h], for the next sample's inversion (checked after the run).
        st["tw_prev"] = mirror.torque(ref, slip, v)
        st["tw_log"].append(st["tw_prev"].copy())
        st["v_prev"] = v.copy()
        return ref

    t0 = time.perf_counter()
    out = simulate_batch(friction, controller=controller, brake_request=tb, slip_ref=None if oracle else slip_ref,
                         v0=np.array([s.v0 for s in scs]), step=step, stop_speed=scs[0].stop_speed, vehicle=veh,
                         t_max=t_max, batch=B)
    if not oracle:
        tw = np.stack(st["tw_log"])
        for b in range(B):
            n = out["n_rows"][b]
            if not np.allclose(tw[:n, b], out["brake_torque"][:n, b], rtol=1e-12, atol=1e-9):
                raise RuntimeError(f"{scs[b].name}: replicated controller torque differs from the simulator's")
    res = []
    for b, s in enumerate(scs):
        n = int(out["n_rows"][b])
        stopped = bool(out["stopped"][n - 1, b])
        m = n - 1 if stopped else n
        err = out["slip_ref"][:m, b] - out["slip_opt_true"][:m, b]
        res.append({"scenario": s.name, "controller": controller, "rmse_slip_opt": float(np.sqrt(np.mean(err ** 2))),
                    "stopping_distance_m": float(out["x"][n - 1, b]) if stopped else math.nan,
                    "braking_time_s": float(out["t"][n - 1]) if stopped else math.nan})
    if log:
        log(f"closed_loop_eval {controller}{' oracle' if oracle else ''}: {B} scenarios in "
            f"{time.perf_counter() - t0:.0f} s")
    return res


def comparison_table(rows: dict[str, dict[str, Any]], oracle: dict[str, float],
                     rls: dict[str, dict[str, Any]] | None = None) -> tuple[str, dict[str, int]]:
    """Markdown: per scenario, our RMSE open loop / PI / SMC beside the paper's MLP and RLS (and our RLS if
    given), and the stopping-distance gap to the oracle (PI, SMC). ``rows[name][controller]`` and
    ``rls[name][controller]`` are metric dicts (rmse_slip_opt, stopping_distance_m); ``oracle["name/c"]`` the
    oracle distance. Bold: below both paper estimators."""
    from .paper import TABLE2_OPEN_LOOP, TABLE3_CLOSED_LOOP

    head = ["Scenario", "OL ours", "OL MLP", "OL RLS"] + (["OL our RLS"] if rls else []) + \
        ["PI ours", "PI MLP", "PI RLS"] + (["PI our RLS"] if rls else []) + \
        ["SMC ours", "SMC MLP", "SMC RLS"] + (["SMC our RLS"] if rls else []) + ["PI gap %", "SMC gap %"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    wins = {"ol": 0, "pi": 0, "smc": 0, "gap": 0, "n": len(rows)}
    nan = {"mlp": math.nan, "rls": math.nan}
    for name, r in rows.items():
        t2 = TABLE2_OPEN_LOOP.get(name, nan)
        t3 = TABLE3_CLOSED_LOOP.get(name)
        paper = {"none": (t2["mlp"], t2["rls"])}
        for c in ("pi", "smc"):
            paper[c] = (t3[("mlp", c)]["rmse"], t3[("rls", c)]["rmse"]) if t3 else (math.nan, math.nan)
        cells = [name]
        for c, key in (("none", "ol"), ("pi", "pi"), ("smc", "smc")):
            v = r[c]["rmse_slip_opt"]
            best = min(paper[c])
            wins[key] += bool(v < best)
            cells += [f"**{v:.4f}**" if v < best else f"{v:.4f}", f"{paper[c][0]:.4f}", f"{paper[c][1]:.4f}"]
            if rls:
                cells.append(f"{rls[name][c]['rmse_slip_opt']:.4f}")
        gaps = []
        for c in ("pi", "smc"):
            g = 100.0 * (r[c]["stopping_distance_m"] / oracle[f"{name}/{c}"] - 1.0)
            r[c]["oracle_gap_pct"] = g
            gaps.append(g)
            cells.append(f"{g:+.2f}")
        wins["gap"] += all(abs(g) <= 1.0 for g in gaps)
        lines.append("| " + " | ".join(cells) + " |")
    n = len(rows)
    lines.append(f"\nRows below both paper estimators: open loop {wins['ol']}/{n}, PI {wins['pi']}/{n}, "
                 f"SMC {wins['smc']}/{n}; PI and SMC both within 1 % of the oracle distance: {wins['gap']}/{n}")
    return "\n".join(lines), wins


def paper_comparison(model_path: str | Path, scenarios: Sequence[Any], *, log: Callable[[str], None] = print,
                     oracle_cache: str | Path | None = None) -> dict[str, Any]:
    """The NumPy closed-loop check (:func:`closed_loop_eval`) of ``model_path`` on ``scenarios``, as the
    Markdown table of :func:`comparison_table`."""
    oracle: dict[str, Any] = {}
    if oracle_cache is not None and Path(oracle_cache).is_file():
        oracle = json.loads(Path(oracle_cache).read_text())
    for c in ("pi", "smc"):
        missing = [s for s in scenarios if f"{s.name}/{c}" not in oracle]
        if missing:
            for r in closed_loop_eval(model_path, missing, c, oracle=True, log=log):
                oracle[f"{r['scenario']}/{c}"] = r["stopping_distance_m"]
    if oracle_cache is not None:
        Path(oracle_cache).write_text(json.dumps(oracle, indent=1))
    rows: dict[str, dict[str, Any]] = {s.name: {} for s in scenarios}
    for c in ("none", "pi", "smc"):
        for r in closed_loop_eval(model_path, scenarios, c, log=log):
            rows[r["scenario"]][c] = r
    text, wins = comparison_table(rows, oracle)
    log(text)
    return {"rows": rows, "markdown": text, "wins": wins}
