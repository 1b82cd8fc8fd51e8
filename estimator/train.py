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
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import DEFAULT_CONFIG, load_config
from .dataset import Dataset, build_dataset
from .onnx_model import INPUT_NAME, OUTPUT_NAME, OnnxSlipModel, mlp_to_onnx, sha256_file

PARITY_TOLERANCE = 1e-5
METADATA_FORMAT = "optislip-slip-mlp/1"


def metadata_path(onnx_path: str | Path) -> Path:
    """The metadata JSON that belongs to an ONNX model: same name, ``.json``."""
    return Path(onnx_path).with_suffix(".json")


def build_mlp(window: int, hidden: list[int], activation: str):
    """The torch MLP: Linear(2P, h1) act ... Linear(hk, 1)."""
    import torch.nn as nn

    layers: list[Any] = []
    width = 2 * window
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU() if activation == "relu" else nn.Tanh()]
        width = h
    layers.append(nn.Linear(width, 1))
    return nn.Sequential(*layers)


def _weights(net) -> tuple[list[np.ndarray], list[np.ndarray]]:
    import torch.nn as nn

    lin = [m for m in net if isinstance(m, nn.Linear)]
    return ([m.weight.detach().cpu().numpy().astype(np.float32) for m in lin],
            [m.bias.detach().cpu().numpy().astype(np.float32) for m in lin])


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

    best = (float("inf"), -1, None)
    history: list[dict[str, float]] = []
    bs = tr["batch_size"]
    t_start = time.perf_counter()
    for epoch in range(1, tr["epochs"] + 1):
        t0 = time.perf_counter()
        net.train()
        perm = torch.randperm(xt.shape[0], generator=gen)
        total = 0.0
        for i in range(0, xt.shape[0], bs):
            idx = perm[i:i + bs]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net(xt[idx]), yt[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * idx.shape[0]
        train_loss = total / xt.shape[0]
        lr_used = float(opt.param_groups[0]["lr"])
        if sched is not None:
            sched.step()
        vloss = val_loss()
        history.append({"epoch": epoch, "train_mse": train_loss, "validation_mse": vloss, "lr": lr_used,
                        "seconds": time.perf_counter() - t0})
        # Without a validation split the training loss decides.
        score = vloss if np.isfinite(vloss) else train_loss
        improved = score < best[0]
        if improved:
            best = (score, epoch, {k: v.detach().clone() for k, v in net.state_dict().items()})
        log(f"epoch {epoch:3d}/{tr['epochs']}  train mse {train_loss:.3e}  val mse {vloss:.3e}  "
            f"(val rmse {np.sqrt(vloss):.4f}){'  *' if improved else ''}  {time.perf_counter() - t0:.1f} s")
        if not np.isfinite(train_loss):
            raise RuntimeError(f"training diverged at epoch {epoch} (train loss {train_loss}); lower training.lr")
        if tr["patience"] > 0 and epoch - best[1] >= tr["patience"]:
            log(f"early stop: no better validation loss for {tr['patience']} epochs (best epoch {best[1]})")
            break
    net.load_state_dict(best[2])
    net.eval()
    return net, {"history": history, "best_epoch": best[1], "epochs_run": len(history),
                 "train_seconds": time.perf_counter() - t_start}


def export_onnx(net, window: int, activation: str, path: Path, doc: str = "") -> None:
    """Write ``net`` as ONNX to ``path``."""
    import onnx

    weights, biases = _weights(net)
    model = mlp_to_onnx(weights, biases, activation, window, doc)
    onnx.save(model, str(path))


def onnx_parity(net, onnx_path: Path, x: np.ndarray) -> float:
    """Max |onnxruntime - torch| over the windows ``x``."""
    import torch

    if x.shape[0] == 0:
        return 0.0
    with torch.no_grad():
        ref = np.concatenate([net(torch.from_numpy(x[i:i + 65536])).numpy().reshape(-1)
                              for i in range(0, x.shape[0], 65536)])
    got = OnnxSlipModel(onnx_path).predict(x)
    return float(np.max(np.abs(got.astype(np.float64) - ref.astype(np.float64))))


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


def _versions() -> dict[str, str]:
    import onnx
    import onnxruntime
    import torch

    return {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__,
            "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__, "platform": platform.platform()}


def train_from_config(config_path: str | Path | None = None, out_path: str | Path | None = None,
                      log: Callable[[str], None] = print) -> Path:
    """Train from a config file, write ``out_path`` plus its metadata JSON; return the ONNX path.

    ``config_path`` None: the paper's configuration (``configs/paper.toml``), written by default to
    ``models.PAPER_MODEL``. (Improved-estimator configs and recipes: :mod:`estimator.train_command`.) Raises
    if the onnxruntime/torch parity exceeds 1e-5."""
    from .train_command import require_torch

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
            "versions": _versions(),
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


def main(argv: list[str] | None = None) -> int:
    """``python -m estimator.train [--config FILE] [--out PATH.onnx]``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m estimator.train", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=None, help="TOML config (default: estimator/configs/paper.toml)")
    p.add_argument("--out", default=None, help="output .onnx (default: models/paper_mlp.onnx for the paper's config, models/slip_mlp.onnx for an improved config)")
    args = p.parse_args(argv)
    train_from_config(args.config, args.out, log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
