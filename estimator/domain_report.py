"""How well estimators do on a user's domain: the report of ``optislip train --domain FILE``.

Two measures, both on draws of the domain that training never saw (:data:`HELD_OUT_SEED`):

* Table I-style RMSE of lambda*: curves drawn with the domain's own sampling (``Domain.sample_surfaces``),
  each discretised like the paper's (1000 slips on [0, 1], AWGN 0.005 on mu, windows of P pairs, stride 8),
  scored per surface and over all;
* the closed-loop gap to the oracle: braking scenarios made from the domain (a drawn vehicle, one or two
  held-out surfaces switching at 2 s, v0 in the speed range, each of the domain's closed-loop controllers) in
  the NumPy closed loop of :mod:`estimator.closed_loop_check`; gap = stopping distance / the oracle's - 1.

:func:`domain_report` compares several models (e.g. shipped and fine-tuned) and writes JSON and Markdown.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from optislip.common.atomic import write_text_atomic
from optislip.common.friction import get_surface
from optislip.common.vehicle import Vehicle

from .closed_loop_check import closed_loop_eval
from .closed_loop_data import steady_peak_torque
from .dataset import WindowSet
from .domain_data import TrainingDomain, sweep_windows
from .onnx_model import OnnxSlipModel

HELD_OUT_SEED = 90_017        # never a training seed of a shipped recipe
MAX_HELD_OUT_PER_SURFACE = 20


def held_out_windows(td: TrainingDomain, window: int, seed: int = HELD_OUT_SEED,
                     per_surface: int = MAX_HELD_OUT_PER_SURFACE) -> dict[str, WindowSet]:
    """Sweep windows of held-out curves of each surface (at most ``per_surface`` draws), by surface name."""
    return sweep_windows(td, window, seed, per_surface)


@dataclass(frozen=True)
class _Segment:
    friction: Any
    until_time: float | None
    until_distance: float | None = None


@dataclass(frozen=True)
class DomainScenario:
    """A braking scenario of the domain, in the form :func:`closed_loop_eval` takes."""

    name: str
    segments: tuple
    v0: float
    vehicle: Vehicle
    step: float = 1e-3
    stop_speed: float = 1.0
    t_max: float = 300.0

    def brake_torque_request(self, controller: str) -> float:
        """The scenarios' default pilot torque (cosim.scenarios): closed loop twice dry asphalt's steady torque."""
        if controller == "none":
            return steady_peak_torque(self.segments[0].friction, self.vehicle)
        return 2.0 * steady_peak_torque(get_surface("dry_asphalt"), self.vehicle)


def domain_scenarios(td: TrainingDomain, vehicles: int = 1, per_vehicle: int = 8,
                     seed: int = HELD_OUT_SEED) -> list[list[DomainScenario]]:
    """``vehicles`` groups (one drawn vehicle each) of ``per_vehicle`` scenarios: one held-out surface, or
    (every other scenario) two switching at 2 s; v0 uniform in the domain's speed range."""
    rng = np.random.default_rng([seed, 2])
    sampler = td.sampler
    groups = []
    for g, veh in enumerate(td.domain.sample_vehicles(vehicles, rng)):
        group = []
        for k in range(per_vehicle):
            first = sampler.draw(rng)
            segs = (_Segment(first, None),) if k % 2 == 0 else (_Segment(first, 2.0), _Segment(sampler.draw(rng), None))
            v0 = float(rng.uniform(*td.domain.speed))
            # 3 x the physics limit's braking time on the poorest surface: a poor estimator may brake far
            # less, and a run that has not stopped by then counts as not stopped (no distance)
            t_max = 3.0 * v0 / (min(float(sg.friction.peak()[1]) for sg in segs) * veh.g) + 2.0
            group.append(DomainScenario(f"domain-{g}-{k}", segs, v0, veh, t_max=t_max))
        groups.append(group)
    return groups


def _rmse(pred: np.ndarray, y: np.ndarray) -> float:
    e = pred.astype(np.float64) - y.astype(np.float64)
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def score_model(model: str | Path, td: TrainingDomain, windows: dict[str, WindowSet],
                groups: Sequence[Sequence[DomainScenario]], oracle: dict[str, float],
                log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Held-out RMSE (per surface, all; ``windows`` of the model's P) and closed-loop gaps (per controller:
    mean and max %) of ``model``."""
    net = OnnxSlipModel(model)
    per = {name: _rmse(net.predict(w.x), w.y) for name, w in windows.items()}
    every = WindowSet.concat(list(windows.values()), 2 * net.window)
    res: dict[str, Any] = {"held_out_rmse": _rmse(net.predict(every.x), every.y), "held_out_rmse_per_surface": per}
    for c in (c for c in td.domain.controllers if c != "none"):
        gaps = []
        for group in groups:
            for r in closed_loop_eval(model, group, c, log=log):
                gaps.append(100.0 * (r["stopping_distance_m"] / oracle[f"{r['scenario']}/{c}"] - 1.0))
        # a run that did not stop within its t_max has no distance: the mean and max are then +inf
        g = np.where(np.isnan(gaps), np.inf, gaps)
        res[f"gap_{c}_mean_pct"] = float(np.mean(g))
        res[f"gap_{c}_max_pct"] = float(np.max(g))
        res[f"not_stopped_{c}"] = int(np.isnan(gaps).sum())
    return res


def _paper_test_rmse(models: dict[str, Path]) -> dict[str, float]:
    """Table I test RMSE of each model on the paper dataset its metadata records (``optislip evaluate``'s)."""
    from .dataset import build_dataset
    from .evaluate import _config_for

    tests: dict[str, WindowSet] = {}
    out = {}
    for k, p in models.items():
        cfg, _ = _config_for(p, None)
        key = json.dumps(cfg, sort_keys=True, default=str)
        if key not in tests:
            tests[key] = build_dataset(cfg).splits["test"]
        out[k] = _rmse(OnnxSlipModel(p).predict(tests[key].x), tests[key].y)
    return out


def report_markdown(doc: dict[str, Any]) -> str:
    """The report as a Markdown table (one column per model)."""
    names = list(doc["models"])
    rows = [("held-out RMSE of lambda* (all surfaces)", "held_out_rmse", "{:.4f}")]
    for s in doc["models"][names[0]]["held_out_rmse_per_surface"]:
        rows.append((f"held-out RMSE, {s}", ("held_out_rmse_per_surface", s), "{:.4f}"))
    for c in ("pi", "smc"):
        if f"gap_{c}_mean_pct" in doc["models"][names[0]]:
            rows += [(f"closed-loop gap to the oracle, {c.upper()}, mean %", f"gap_{c}_mean_pct", "{:+.3f}"),
                     (f"closed-loop gap to the oracle, {c.upper()}, max %", f"gap_{c}_max_pct", "{:+.3f}")]
    rows.append(("paper Table I test RMSE", "paper_test_rmse", "{:.4f}"))
    lines = [f"Domain {doc['domain']['name']} (SHA-256 {doc['domain']['sha256']}): {doc['held_out']['windows']} "
             f"held-out windows of {doc['held_out']['curves']} curves, {doc['scenarios']} scenarios (seed "
             f"{doc['held_out']['seed']})", "", "| measure | " + " | ".join(names) + " |",
             "|---|" + "---:|" * len(names)]
    for label, key, fmt in rows:
        cells = []
        for n in names:
            m = doc["models"][n]
            v = m[key[0]][key[1]] if isinstance(key, tuple) else m[key]
            cells.append(fmt.format(v))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def domain_report(models: dict[str, str | Path], td: TrainingDomain, out_stem: str | Path | None = None, *,
                  vehicles: int = 1, per_vehicle: int = 8, per_surface: int = MAX_HELD_OUT_PER_SURFACE,
                  seed: int = HELD_OUT_SEED, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Score ``models`` (label -> ONNX path) on the domain's held-out curves and scenarios; print the table and
    write ``<out_stem>.json`` and ``.md`` if ``out_stem`` is given. Returns the report."""
    t0 = time.perf_counter()
    windows = {}   # by P: the same curves and noise for every model of that window length
    for path in models.values():
        p = OnnxSlipModel(path).window
        if p not in windows:
            windows[p] = held_out_windows(td, p, seed, per_surface)
    groups = domain_scenarios(td, vehicles, per_vehicle, seed)
    oracle: dict[str, float] = {}
    for c in (c for c in td.domain.controllers if c != "none"):
        for group in groups:
            for r in closed_loop_eval(next(iter(models.values())), group, c, oracle=True):
                oracle[f"{r['scenario']}/{c}"] = r["stopping_distance_m"]
    scored = {}
    for label, path in models.items():
        scored[label] = score_model(path, td, windows[OnnxSlipModel(path).window], groups, oracle)
        log(f"domain report: {label} scored ({time.perf_counter() - t0:.0f} s)")
    for label, v in _paper_test_rmse({k: Path(p) for k, p in models.items()}).items():
        scored[label]["paper_test_rmse"] = v
    first = next(iter(windows.values()))
    doc = {"format": "optislip-domain-report/1",
           "domain": {"name": td.domain.name, "sha256": td.sha256, "summary": td.summary()},
           "held_out": {"seed": seed, "curves": int(sum(len(set(w.curve.tolist())) for w in first.values())),
                        "windows": int(sum(len(w) for w in first.values()))},
           "scenarios": sum(len(g) for g in groups), "models": scored,
           "seconds": time.perf_counter() - t0}
    doc["markdown"] = report_markdown(doc)
    log(doc["markdown"])
    if out_stem is not None:
        stem = Path(out_stem)
        write_text_atomic(stem.with_name(stem.name + ".json"), json.dumps(doc, indent=1) + "\n")
        write_text_atomic(stem.with_name(stem.name + ".md"), doc["markdown"])
    return doc
