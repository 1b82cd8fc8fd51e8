"""Aircraft rollouts as commands: one scenario (``optislip simulate 737-D``) and the aircraft campaign
(``optislip campaign --scenarios aircraft``): every built-in aircraft scenario with PI and SMC, the MLP with
and without the normal-force connection, the oracle, the fixed 0.10 target, and JSBSim's stock brakes.

Outputs (docs/aircraft.md): per run a JSON of the metrics (``<scenario>_<controller>_<estimator>.json``),
a PNG plot (speed, per-gear slip and set-point vs the true optimum, normal load), and for the campaign
``aircraft_table.md`` / ``aircraft_metrics.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, Sequence

from optislip.common.atomic import atomic_path
from optislip.common.escape import file_name_component
from optislip.cosim.rollout import AircraftRun, run_rollout
from optislip.cosim.scenarios import load_scenario
from optislip.cosim.scenarios.aircraft import aircraft_scenario_names

__all__ = ["is_aircraft_scenario", "simulate_aircraft", "run_aircraft_campaign", "plot_rollout", "VARIANTS"]

#: The campaign's runs per scenario and controller: (label, estimator, normal-force connection).
VARIANTS: tuple[tuple[str, str, bool], ...] = (
    ("mlp", "mlp", True), ("mlp-noFz", "mlp", False), ("oracle", "oracle", True), ("fixed-0.10", "fixed", True))


def is_aircraft_scenario(spec: Any) -> bool:
    """Whether ``spec`` (a name or a TOML path) is an aircraft rollout (a built-in or a file with [aircraft])."""
    if isinstance(spec, str) and spec in aircraft_scenario_names():
        return True
    path = Path(str(spec))
    if path.suffix.lower() == ".toml" and path.is_file():
        try:
            return load_scenario(path).aircraft is not None
        except ValueError:
            return False  # the ordinary path reports the problems
    return False


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _stem(m: dict[str, Any], label: str) -> str:
    return "_".join(file_name_component(str(p)) for p in (m["scenario"], m["controller"], label))


def simulate_aircraft(spec: Any, *, controller: str = "pi", estimator: str = "mlp", normal_force: bool = True,
                      fmi_version: int = 2, out_dir: Path | None = None, oracle: bool = True,
                      log: Callable[[str], None] | None = None) -> AircraftRun:
    """One aircraft rollout; with ``oracle`` also the oracle run, for ``gap_to_oracle`` (relative distance).
    With ``out_dir``: the metrics JSON and the plot."""
    scenario = load_scenario(spec)
    run = run_rollout(scenario, controller=controller, estimator=estimator, normal_force=normal_force,
                      fmi_version=fmi_version, log=log)
    if oracle and controller != "stock" and estimator != "oracle":
        ref = run_rollout(scenario, controller=controller, estimator="oracle", fmi_version=fmi_version, log=log)
        _add_gap(run.metrics, ref.metrics["stopping_distance_m"])
    elif estimator == "oracle":
        _add_gap(run.metrics, run.metrics["stopping_distance_m"])
    if out_dir is not None:
        write_run(run, Path(out_dir), estimator if normal_force else f"{estimator}-noFz")
    return run


def _add_gap(m: dict[str, Any], oracle_distance: float) -> None:
    m["oracle_distance_m"] = float(oracle_distance)
    m["gap_to_oracle"] = m["stopping_distance_m"] / oracle_distance - 1.0


def write_run(run: AircraftRun, out_dir: Path, label: str) -> list[Path]:
    """The run's metrics (JSON) and plot (PNG) in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = _stem(run.metrics, label)
    js = out_dir / f"{stem}.json"
    with atomic_path(js) as tmp:
        Path(tmp).write_text(json.dumps(_json_safe(run.metrics), indent=2, sort_keys=True) + "\n", encoding="utf-8")
    png = plot_rollout(run, out_dir / f"{stem}.png")
    return [js, png]


def plot_rollout(run: AircraftRun, path: Path) -> Path:
    """Speed, per-gear slip with the set-point against the true optimal slip, and the normal load per gear."""
    from optislip.cosim.plots import plt, save_figure

    s, t, m = run.signals, run.t, run.metrics
    fig, axes = plt.subplots(3, 1, figsize=(9.5, 8), sharex=True, layout="constrained")
    axes[0].plot(t, s["speed"], "k", lw=1.2, label="aircraft")
    for g, name in enumerate(run.gear_names):
        axes[0].plot(t, s[f"v_ground[{g}]"], lw=0.8, label=f"axle {name}")
    axes[0].set_ylabel("ground speed [m/s]")
    axes[0].set_title(f"{m['scenario']}: controller {m['controller']}, estimator {m['estimator']}"
                      f"{'' if m['normal_force_connected'] else ' (no Fz)'}, FMI {m['fmi_version']}")
    for g, name in enumerate(run.gear_names):
        axes[1].plot(t, s[f"slip[{g}]"], lw=0.6, label=f"slip {name}")
        axes[1].plot(t, s[f"slip_ref[{g}]"], lw=1.0, label=rf"$\hat\lambda^*$ {name}")
        axes[1].plot(t, s[f"slip_opt_true[{g}]"], "k--", lw=0.8, label=rf"$\lambda^*$ {name}")
    axes[1].set_ylabel("slip [1]")
    axes[1].set_ylim(0, 0.5)
    n_w = 1 if m["controller"] == "stock" else None
    for g, name in enumerate(run.gear_names):
        fz = s[f"normal_force[{g}]"]
        axes[2].plot(t, fz / 1e3 * (n_w or 1), lw=0.8, label=f"{name} (per wheel)" if n_w is None else name)
    axes[2].set_ylabel("normal load [kN]")
    axes[2].set_xlabel("time since touchdown [s]")
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def run_aircraft_campaign(names: Sequence[str] | None = None, *, out_dir: Path = Path("results"),
                          fmi_version: int = 2, controllers: Sequence[str] = ("pi", "smc"),
                          log: Callable[[str], None] | None = print, plots: bool = True) -> list[dict[str, Any]]:
    """The aircraft campaign (module docstring); writes ``aircraft_table.md`` and ``aircraft_metrics.json``."""
    names = list(names or aircraft_scenario_names())
    out_dir = Path(out_dir)
    rows: list[dict[str, Any]] = []
    for name in names:
        scenario = load_scenario(name)
        stock = run_rollout(scenario, controller="stock")
        stock_row = dict(stock.metrics, variant="stock")
        rows.append(stock_row)
        for ctrl in controllers:
            runs = {}
            for label, est, fz in VARIANTS:
                runs[label] = run_rollout(scenario, controller=ctrl, estimator=est, normal_force=fz,
                                          fmi_version=fmi_version)
            oracle_d = runs["oracle"].metrics["stopping_distance_m"]
            if "oracle_distance_m" not in stock_row:
                _add_gap(stock_row, oracle_d)  # the stock brakes against the first controller's oracle
            for label, run in runs.items():
                _add_gap(run.metrics, oracle_d)
                rows.append(dict(run.metrics, variant=label))
                if plots and label in ("mlp", "oracle"):
                    write_run(run, out_dir / "aircraft", label)
            if log:
                log(f"{name} {ctrl}: " + ", ".join(f"{k} {r.metrics['stopping_distance_m']:.1f} m" for k, r in runs.items())
                    + f"; stock {stock.metrics['stopping_distance_m']:.1f} m")
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "aircraft_metrics.json") as tmp:
        Path(tmp).write_text(json.dumps(_json_safe(rows), indent=1, sort_keys=True) + "\n", encoding="utf-8")
    with atomic_path(out_dir / "aircraft_table.md") as tmp:
        Path(tmp).write_text(aircraft_table(rows), encoding="utf-8")
    return rows


def aircraft_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown table of the campaign: distance, time, gap to the oracle, normal-load range per gear."""
    lines = ["| scenario | controller | variant | distance [m] | time [s] | gap to oracle | RMSE lambda* |"
             " normal load L / R [kN] |", "|---|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        gap = r.get("gap_to_oracle")
        rmse = [x for x in r["rmse_slip_opt"] if isinstance(x, float) and math.isfinite(x)]
        loads = " / ".join(f"{lo / 1e3:.0f}-{hi / 1e3:.0f}" for lo, hi in r["normal_load_range_n"])
        lines.append(f"| {r['scenario']} | {r['controller']} | {r['variant']} | {r['stopping_distance_m']:.1f} |"
                     f" {r['braking_time_s']:.2f} | {'' if gap is None else f'{gap:+.2%}'} |"
                     f" {(max(rmse) if rmse else float('nan')):.4f} | {loads} |")
    return "\n".join(lines) + "\n"
