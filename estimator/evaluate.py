"""Evaluation of a trained estimator: the paper's Table I and Fig. 2.

``evaluate_model(model_path, config_path, out_dir)`` rebuilds the dataset, runs the ONNX model on
onnxruntime and writes to ``out_dir``:

* ``table1.md``: RMSE of lambda* on the training / validation / test / reference sets next to the paper's
  Table I (also per reference road), printed as well;
* ``friction_curves.png``: the friction-curve set (paper Fig. 2: generated curves blue, reference roads red);
* ``reference_predictions.png``: the estimate along each reference road against its true lambda*.

Which dataset: ``config_path`` if given; otherwise the config recorded in the model's metadata JSON (so a
model trained on a custom config is scored on its own dataset); otherwise the paper's config.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import load_config, validate_config
from .dataset import SPLITS, Dataset, build_dataset
from .onnx_model import OnnxSlipModel, check_window

COLUMNS = (("train", "Training"), ("validation", "Validation"), ("test", "Test"), ("reference", "Reference"))


def _config_for(model_path: Path, config_path: str | Path | None) -> tuple[dict[str, Any], str]:
    if config_path is not None:
        return load_config(config_path), str(config_path)
    meta = model_path.with_suffix(".json")
    if meta.is_file():
        try:
            cfg = json.loads(meta.read_text()).get("config")
        except json.JSONDecodeError as exc:
            raise ValueError(f"model metadata {str(meta)!r} is not valid JSON: {exc}") from None
        if cfg is not None:
            return validate_config(cfg, f"{meta} (config recorded at training)"), f"{meta.name} (recorded config)"
    return load_config(None), "paper.toml (default)"


def model_label(model_path: Path) -> str:
    """How a results file names the model: ``models/NAME`` for a shipped model, the path relative to the
    current folder for one inside it, else the file name (never an absolute path: results are shared)."""
    from optislip.models import DEFAULT_MODEL

    path = model_path.resolve()
    if path.parent == Path(DEFAULT_MODEL).resolve().parent:
        return f"models/{path.name}"
    try:
        return path.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return path.name


def rmse_table(rmse: dict[str, float], per_road: dict[str, float], paper: dict[str, float],
               model_name: str) -> str:
    """Table I as Markdown: the paper's row and ours, then the per-road RMSE."""
    head = "| RMSE of λ* | " + " | ".join(c for _, c in COLUMNS) + " |"
    sep = "|---|" + "---:|" * len(COLUMNS)
    paper_row = "| Paper (Table I) | " + " | ".join(f"{paper[k]:.4f}" for k, _ in COLUMNS) + " |"
    ours_row = f"| This model (`{model_name}`) | " + " | ".join(f"{rmse[k]:.4f}" for k, _ in COLUMNS) + " |"
    roads = "\n".join(f"| {name} | {value:.4f} |" for name, value in per_road.items())
    return (f"{head}\n{sep}\n{paper_row}\n{ours_row}\n\n"
            f"| Reference road | RMSE of λ* |\n|---|---:|\n{roads}\n")


def _plot_curves(data: Dataset, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lam = np.linspace(0.0, 1.0, 400)
    p = data.curves
    fig, ax = plt.subplots(figsize=(8, 5), dpi=120)
    mu = p[:, 0:1] * (1.0 - np.exp(-p[:, 1:2] * lam[None, :])) - p[:, 2:3] * lam[None, :]
    ax.plot(lam, mu.T, color="tab:blue", lw=0.4, alpha=0.25)
    # one colour and dash per reference road: they must be told apart, also in greyscale
    styles = [("tab:red", "-"), ("tab:orange", "--"), ("tab:purple", "-."), ("tab:green", ":")]
    for i, (name, c) in enumerate(zip(data.reference_names, data.reference_curves)):
        colour, dash = styles[i % len(styles)]
        ax.plot(lam, c[0] * (1.0 - np.exp(-c[1] * lam)) - c[2] * lam, color=colour, ls=dash, lw=2.2, label=name)
    ax.plot([], [], color="tab:blue", lw=1, label=f"generated curves ({p.shape[0]})")
    ax.set_xlabel("slip λ [1]")
    ax.set_ylabel("friction μ [1]")
    ax.set_title("Friction-curve set (paper Fig. 2): generated (blue), reference roads (bold)")
    ax.set_xlim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_reference(data: Dataset, pred: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ws = data.splits["reference"]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    for i, name in enumerate(data.reference_names):
        sel = ws.curve == i
        centre = ws.x[sel, 0::2].mean(axis=1)  # the window's mean slip
        line, = ax.plot(centre, pred[sel], lw=1.2, label=f"{name}: estimate")
        ax.axhline(ws.y[sel][0], color=line.get_color(), ls="--", lw=1, label=f"{name}: true λ*")
    ax.set_xlabel("mean slip of the window [1]")
    ax.set_ylabel("λ* [1]")
    ax.set_title("Estimated optimal slip along the reference roads")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def evaluate_model(model_path: str | Path | None = None, config_path: str | Path | None = None,
                   out_dir: str | Path = "results", log: Callable[[str], None] = print) -> dict[str, Any]:
    """Score an ONNX estimator on the dataset; write ``table1.md`` and the plots to ``out_dir``.

    Returns ``{"rmse": {split: value}, "per_road": {...}, "paper": {...}, "table": markdown, "files": [...]}``.
    Raises ``ValueError`` if the model's input width is not 2P of the config.
    """
    from .paper import TABLE1

    if model_path is None:
        from optislip.models import DEFAULT_MODEL

        model_path = DEFAULT_MODEL
    model_path = Path(model_path)
    cfg, cfg_name = _config_for(model_path, config_path)
    check_window(model_path, cfg["dataset"]["window"])
    model = OnnxSlipModel(model_path)
    log(f"evaluating {model_path} on the dataset of {cfg_name}")
    data = build_dataset(cfg, log=log)
    rmse: dict[str, float] = {}
    preds: dict[str, np.ndarray] = {}
    for split in (*SPLITS, "reference"):
        ws = data.splits[split]
        preds[split] = model.predict(ws.x) if len(ws) else np.zeros(0, np.float32)
        err = preds[split].astype(np.float64) - ws.y.astype(np.float64)
        rmse[split] = float(np.sqrt(np.mean(err * err))) if len(ws) else float("nan")
    ref = data.splits["reference"]
    per_road = {}
    for i, name in enumerate(data.reference_names):
        sel = ref.curve == i
        err = preds["reference"][sel].astype(np.float64) - ref.y[sel].astype(np.float64)
        per_road[name] = float(np.sqrt(np.mean(err * err)))
    table = rmse_table(rmse, per_road, TABLE1, model_path.name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table1.md").write_text(f"# Table I: optimal-slip RMSE\n\nModel `{model_label(model_path)}`, dataset from "
                                   f"{cfg_name}.\n\n"
                                   + table)
    _plot_curves(data, out / "friction_curves.png")
    _plot_reference(data, preds["reference"], out / "reference_predictions.png")
    log(table)
    files = [out / "table1.md", out / "friction_curves.png", out / "reference_predictions.png"]
    log("wrote " + ", ".join(str(f) for f in files))
    return {"rmse": rmse, "per_road": per_road, "paper": dict(TABLE1), "table": table, "files": files}


def main(argv: list[str] | None = None) -> int:
    """``python -m estimator.evaluate [--model PATH.onnx] [--config FILE] [--out DIR]``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m estimator.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None)
    p.add_argument("--config", default=None)
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    evaluate_model(args.model, args.config, args.out)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
