"""PNG plots of braking runs: one run, and the campaign's figures shaped like the paper's Figs. 3-4."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # files only; no display needed
import matplotlib.pyplot as plt  # noqa: E402

from optislip.common.atomic import atomic_path  # noqa: E402


def save_figure(fig: Any, path: Path) -> Path:
    """Save ``fig`` as PNG atomically (temp file in the same folder + rename) and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)
    return path


def plot_simulation(sim: Any, path: Path) -> Path:
    """Time histories of one run: λ*_GT and the set-point, slip, speeds, brake torque."""
    s, t, m = sim.signals, sim.t, sim.metrics
    # legends sit right of the axes (constrained layout makes room): inside, they covered the curves
    fig, axes = plt.subplots(4, 1, figsize=(9.5, 9), sharex=True, layout="constrained")
    ax = axes[0]
    ax.plot(t, s["plant.slip_opt_true"], "k", lw=1.5, label=r"$\lambda^*_{GT}$")
    ax.plot(t, s["controller.slip_ref"], "C0", lw=1, label=rf"$\hat\lambda^*$ ({m['estimator']})")
    ax.set_ylabel("optimal slip [1]")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.set_title(f"{m['scenario']}: controller {m['controller']}, estimator {m['estimator']}, "
                 f"FMI {m['fmi_version']}")
    axes[1].plot(t, s["plant.slip"], "C1", lw=0.8)
    axes[1].set_ylabel("slip [1]")
    axes[2].plot(t, s["plant.v"], "C2", label="v")
    if "plant.omega" in s:
        axes[2].plot(t, s["plant.omega"] * sim.scenario.vehicle.radius, "C3", lw=0.8, label=r"$r\omega$")
    axes[2].set_ylabel("speed [m/s]")
    axes[2].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    axes[3].plot(t, s["controller.brake_torque"], "C4", lw=0.8)
    axes[3].set_ylabel("brake torque [N m]")
    axes[3].set_xlabel("t [s]")
    for a in axes:
        a.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_figure(series: Mapping[str, Mapping[str, Any]], scenarios: Sequence[str], title: str, path: Path) -> Path:
    """A paper-style figure: one column per scenario; rows λ*_GT with λ̂*_MLP and λ̂*_RLS, slip, speed.

    ``series[estimator]`` maps scenario → {"t", "slip_opt_true", "slip_ref", "slip", "v"} (arrays). In closed
    loop each estimator drives its own run, so its slip and speed are drawn per estimator.
    """
    ncol = max(1, len(scenarios))
    fig, axes = plt.subplots(3, ncol, figsize=(4.6 * ncol, 8), squeeze=False)
    colours = {"mlp": "C0", "rls": "C3", "oracle": "C2"}
    # In open loop every estimator sees the same plant: its slip and speed curves coincide. A wide solid
    # MLP line under a thin dashed RLS one keeps both visible wherever they overlap.
    styles = {"mlp": ("-", 2.2), "rls": ("--", 1.0), "oracle": (":", 1.4)}
    labels = {"mlp": r"$\hat\lambda^*_{MLP}$", "rls": r"$\hat\lambda^*_{RLS}$", "oracle": "oracle"}
    for j, name in enumerate(scenarios):
        gt_drawn = False
        for est, by_scenario in series.items():
            d = by_scenario.get(name)
            if d is None:
                continue
            c = colours.get(est, None)
            ls, lw = styles.get(est, ("-", 1.0))
            if not gt_drawn:
                axes[0, j].plot(d["t"], d["slip_opt_true"], "k", lw=1.6, label=r"$\lambda^*_{GT}$")
                gt_drawn = True
            if est != "oracle":
                axes[0, j].plot(d["t"], d["slip_ref"], color=c, ls=ls, lw=lw, label=labels.get(est, est))
            axes[1, j].plot(d["t"], d["slip"], color=c, ls=ls, lw=lw * 0.7, label=est)
            axes[2, j].plot(d["t"], d["v"], color=c, ls=ls, lw=lw, label=est)
        axes[0, j].set_title(name.replace("-", "→"))
        axes[0, j].set_ylim(0, 0.45)
        axes[2, j].set_xlabel("t [s]")
        for i in range(3):
            axes[i, j].grid(alpha=0.3)
        axes[0, j].legend(loc="upper right", fontsize=8)
        axes[2, j].legend(loc="upper right", fontsize=8)
    axes[0, 0].set_ylabel("optimal slip [1]")
    axes[1, 0].set_ylabel("slip [1]")
    axes[2, 0].set_ylabel("v [m/s]")
    fig.suptitle(title, fontsize=12 if ncol > 1 else 9)  # one column: the title must fit its width
    fig.tight_layout()
    return save_figure(fig, path)
