"""Training of the optimal-slip MLP (paper Section III-B) and its ONNX export.

``train_from_config(config_path, out_path)`` builds the dataset of :mod:`estimator.dataset`, trains a PyTorch
MLP (architecture, optimiser, epochs, batch size, early stopping on the validation loss from the config),
writes the ONNX model (:mod:`estimator.onnx_model`) and a metadata JSON beside it, and checks the exported
file with onnxruntime against torch on the validation windows (max abs difference must be <= 1e-5).

Determinism: one torch generator seeded from ``training.seed`` drives initialisation and batch order,
deterministic algorithms are enforced, and ``training.threads`` (default 1) fixes the CPU thread count, so a
seed gives the same weights bit for bit on one machine.

torch is imported only inside the functions here: it is the optional ``train`` extra.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import DEFAULT_CONFIG, load_config
from .dataset import Dataset, build_dataset
from .extras import require_torch
from .fit import fit
from .mlp import (METADATA_FORMAT, PARITY_TOLERANCE, build_mlp, export_onnx, library_versions, metadata_path,
                  onnx_parity)
from .onnx_model import INPUT_NAME, OUTPUT_NAME, OnnxSlipModel, sha256_file


def train_model(data: Dataset, cfg: dict[str, Any], log: Callable[[str], None] = print) -> tuple[Any, dict]:
    """Train the MLP on ``data`` per ``cfg['model']`` / ``cfg['training']``; returns (net, history dict).

    The best-validation-loss weights are restored at the end (early stopping after ``patience`` epochs
    without improvement; 0 disables it).
    """
    import torch

    tr = cfg["training"]
    torch.set_num_threads(tr["threads"])
    torch.use_deterministic_algorithms(True)
    gen = torch.Generator().manual_seed(tr["seed"])
    torch.manual_seed(tr["seed"])  # nn.Linear's default init draws from the global generator

    net = build_mlp(data.window, cfg["model"]["hidden"], cfg["model"]["activation"])
    if tr["optimizer"] == "sgd":
        opt = torch.optim.SGD(net.parameters(), lr=tr["lr"], momentum=tr["momentum"],
                              weight_decay=tr["weight_decay"])
    else:
        opt = torch.optim.Adam(net.parameters(), lr=tr["lr"], weight_decay=tr["weight_decay"])
    loss_fn = torch.nn.MSELoss()
    # Cosine annealing from lr to 0 over the configured epochs (stepped once per epoch).
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=tr["epochs"])
             if tr["lr_schedule"] == "cosine" else None)

    xt = torch.from_numpy(data.splits["train"].x)
    yt = torch.from_numpy(data.splits["train"].y).reshape(-1, 1)
    xv = torch.from_numpy(data.splits["validation"].x)
    yv = torch.from_numpy(data.splits["validation"].y).reshape(-1, 1)
    if xt.shape[0] == 0:
        raise ValueError("the training split has no windows; add curves or raise dataset.split[0]")

    def val_loss() -> float:
        if xv.shape[0] == 0:
            return float("nan")
        net.eval()
        with torch.no_grad():
            sq = sum(float(((net(xv[i:i + 65536]) - yv[i:i + 65536]) ** 2).sum())
                     for i in range(0, xv.shape[0], 65536))
        return sq / xv.shape[0]

    def evaluate(epoch: int, train_loss: float, lr: float) -> tuple[float, dict[str, Any], str]:
        vloss = val_loss()
        # Without a validation split the training loss decides.
        score = vloss if np.isfinite(vloss) else train_loss
        return score, {"train_mse": train_loss, "validation_mse": vloss, "lr": lr}, \
            f"train mse {train_loss:.3e}  val mse {vloss:.3e}  (val rmse {np.sqrt(vloss):.4f})"

    def batch_loss(idx):
        return loss_fn(net(xt[idx]), yt[idx])

    info = fit(net, xt.shape[0], batch_loss, opt, epochs=tr["epochs"], batch_size=tr["batch_size"], generator=gen,
               evaluate=evaluate, epoch_schedule=sched, patience=tr["patience"], log=log)
    return net, info


def rmse_by_split(model: OnnxSlipModel, data: Dataset) -> dict[str, float]:
    """RMSE of lambda* on every split of ``data`` (NaN for an empty split)."""
    out = {}
    for name, ws in data.splits.items():
        if len(ws) == 0:
            out[name] = float("nan")
            continue
        err = model.predict(ws.x).astype(np.float64) - ws.y.astype(np.float64)
        out[name] = float(np.sqrt(np.mean(err * err)))
    return out


def input_ranges(data: Dataset) -> dict[str, list[float]]:
    """Min/max of each feature kind over the training windows."""
    x = data.splits["train"].x
    return {"lambda": [float(x[:, 0::2].min()), float(x[:, 0::2].max())],
            "mu": [float(x[:, 1::2].min()), float(x[:, 1::2].max())]}


def train_from_config(config_path: str | Path | None = None, out_path: str | Path | None = None,
                      log: Callable[[str], None] = print) -> Path:
    """Train from a config file, write ``out_path`` plus its metadata JSON; return the ONNX path.

    ``config_path`` None: the paper's configuration (``configs/paper.toml``), written by default to
    ``models.PAPER_MODEL``. (Improved-estimator configs and recipes: :mod:`estimator.train_command`.) Raises
    if the onnxruntime/torch parity exceeds 1e-5."""
    require_torch()
    if out_path is None:
        from optislip.models import PAPER_MODEL

        out_path = PAPER_MODEL
    out_path = Path(out_path)
    if out_path.suffix != ".onnx":
        raise ValueError(f"output path must end in .onnx, got {str(out_path)!r}")
    cfg = load_config(config_path)
    log(f"config: {config_path or DEFAULT_CONFIG}")
    data = build_dataset(cfg, log=log)
    net, info = train_model(data, cfg, log=log)

    out_path.parent.mkdir(parents=True, exist_ok=True)
    # Write to temporary files and rename, so a reader never sees a half-written model.
    fd, tmp_name = tempfile.mkstemp(suffix=".onnx", dir=out_path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        export_onnx(net, data.window, cfg["model"]["activation"], tmp,
                    doc=f"optislip optimal-slip MLP, P = {data.window}, input x = (lam_1, mu_1, ..., lam_P, mu_P)")
        parity = onnx_parity(net, tmp, data.splits["validation"].x)
        log(f"onnx parity: max |onnxruntime - torch| = {parity:.2e} on {len(data.splits['validation'])} "
            "validation windows")
        if not parity <= PARITY_TOLERANCE:
            raise RuntimeError(f"ONNX export mismatch: max abs difference {parity:.3e} > {PARITY_TOLERANCE}")
        rmse = rmse_by_split(OnnxSlipModel(tmp), data)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; the model is package data others read
        meta = {
            "format": METADATA_FORMAT,
            "onnx_file": out_path.name,
            "onnx_sha256": sha256_file(tmp),
            "input": {"name": INPUT_NAME, "shape": ["N", 2 * data.window], "dtype": "float32",
                      "window_pairs": data.window, "order": ["lambda", "mu"],
                      "layout": "interleaved: x = (lambda_1, mu_1, lambda_2, mu_2, ..., lambda_P, mu_P), oldest first"},
            "output": {"name": OUTPUT_NAME, "shape": ["N", 1], "dtype": "float32", "meaning": "optimal slip lambda*"},
            "training_input_ranges": input_ranges(data),
            "config_file": str(config_path) if config_path else str(DEFAULT_CONFIG.name),
            "config": cfg,
            "dataset_seed": cfg["dataset"]["seed"],
            "training_seed": cfg["training"]["seed"],
            "dataset_sizes": {k: len(v) for k, v in data.splits.items()},
            "dataset_curves": int(data.curves.shape[0]),
            "versions": library_versions(),
            "metrics": {"rmse": rmse, "best_epoch": info["best_epoch"], "epochs_run": info["epochs_run"],
                        "train_seconds": info["train_seconds"], "history": info["history"]},
            "onnx_parity": {"max_abs_diff": parity, "tolerance": PARITY_TOLERANCE,
                            "windows": len(data.splits["validation"]), "split": "validation"},
        }
        mpath = metadata_path(out_path)
        tmp_meta = mpath.with_suffix(".json.tmp")
        tmp_meta.write_text(json.dumps(meta, indent=2, allow_nan=True) + "\n")
        # Both files are complete before either is renamed, so the pair is never out of step for long.
        os.replace(tmp, out_path)
        os.replace(tmp_meta, mpath)
    finally:
        if tmp.exists():
            tmp.unlink()
    log("rmse: " + ", ".join(f"{k} {v:.4f}" for k, v in rmse.items()))
    log(f"wrote {out_path} and {mpath} (training {info['train_seconds']:.0f} s, {info['epochs_run']} epochs)")
    return out_path
