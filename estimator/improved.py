"""The improved optimal-slip estimator (issue 7): mixed training set, normalised MLP, asymmetric loss.

``train_improved(config_path, out_path)`` reads a config like ``estimator/configs/improved.toml``:

* ``[paper]``: the paper's dataset config (``estimator/configs/paper.toml`` by default, or a variant) whose
  *training* windows are kept in the mix (so that Table I is still earned on the paper's sweep windows);
* ``[closed_loop]``: :class:`estimator.closed_loop_data.ClosedLoopConfig` keys: the windows of simulated
  closed- and open-loop braking runs (:mod:`estimator.closed_loop_data`); a second generator with seed
  ``validation_seed`` gives the closed-loop validation windows;
* ``[model]``: hidden widths, activation (``relu`` / ``tanh``), ``features = "slope"`` for the window-slope
  front-end of :mod:`estimator.features` (the net then takes raw windows and normalises inside);
* ``[training]``: Adam, learning rate (one-cycle schedule), epochs, batch size, the undershoot weight of the
  loss (squared error times ``undershoot_weight`` where the estimate is below the label), the weight of the
  closed-loop windows against the paper windows, seed, threads; ``init``: a trained model to start from (its
  weights and normalisation; from a plain MLP, a slope front-end's own weights start at zero).

The exported ONNX graph (without the front-end) is ``Sub`` / ``Div`` (constant per-input normalisation, mean and
standard deviation of the training windows) followed by the ``Gemm`` layers of :func:`estimator.onnx_model.mlp_to_onnx`, input
``[N, 2P]`` interleaved (lambda, mu) oldest first, output ``[N, 1]``: exactly what the estimator-FMU
exporter takes. The metadata JSON beside it has the layout of :mod:`estimator.train` (``training_input_ranges``
are the min/max over all training windows, so the FMU's envelope check accepts what the training saw).

Why a second training entry instead of :func:`estimator.train.train_from_config`: that function takes one
window source (the paper's sweep) and the MSE loss only. The hook wanted there: ``build_dataset`` accepting
extra ``WindowSet`` sources, and a ``[training] loss`` option for the weighted loss and an input-normalisation
option in ``export_onnx``. This module reuses its pieces (``build_mlp``, ``onnx_parity``, ``input_ranges``
layout, ``mlp_to_onnx``).

``closed_loop_eval(model, scenarios)`` is the fast check: the 15 paper scenarios (or any) in the NumPy
reference closed loop with this estimator in the loop (FMU-exact inversion, window, fallback, clip, envelope),
batched; the FMU campaign (``cosim``) is the confirmation.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .closed_loop_data import BatchEstimator, ClosedLoopConfig, ControllerMirror, build_closed_loop_windows
from .config import CONFIG_DIR, load_config
from .dataset import WindowSet, build_dataset
from .onnx_model import INPUT_NAME, OUTPUT_NAME, START_PREFIX, OnnxSlipModel, mlp_to_onnx, sha256_file
from .reference import simulate_batch

IMPROVED_CONFIG = CONFIG_DIR / "improved.toml"
METADATA_FORMAT = "optislip-slip-mlp/1"
PARITY_TOLERANCE = 1e-5
GENERATOR_VERSION = "closed-loop-windows/2"   # bump when estimator/closed_loop_data.py changes its output
MIN_STEPS = 20                                # optimiser steps the one-cycle schedule needs at least
TRAINER_VERSION = "improved-trainer/1"        # bump when train_improved gives other weights for the same inputs

_MODEL_KEYS = {"hidden": list, "activation": str, "features": str}
_TRAIN_KEYS = {"seed": int, "optimizer": str, "lr": float, "epochs": int, "batch_size": int,
               "undershoot_weight": float, "closed_loop_weight": float, "weight_decay": float, "threads": int,
               "validation_seed": int, "validation_runs": int, "init": str}
_TOP_KEYS = {"paper", "closed_loop", "model", "training", "dagger", "fmu"}
REPO_ROOT = Path(__file__).resolve().parent.parent
_DAGGER_KEYS = ("policy", "runs", "share", "seed", "t_max")


def _repo_path(path: str) -> str:
    """A model path of a config: as given if it exists (or is absolute), else relative to the repository root."""
    return path if Path(path).is_file() or Path(path).is_absolute() else str(REPO_ROOT / path)


def load_improved_config(path: str | Path | None = None) -> dict[str, Any]:
    """Read and validate an improved-estimator config; one ``ValueError`` lists every problem."""
    path = Path(path) if path is not None else IMPROVED_CONFIG
    if not path.is_file():
        raise ValueError(f"configuration file {str(path)!r} does not exist")
    with open(path, "rb") as fh:
        try:
            raw = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"configuration file {str(path)!r} is not valid TOML: {exc}") from None
    return improved_config_from_raw(raw, str(path))


def improved_config_from_raw(raw: dict[str, Any], source: str,
                             model_path: Callable[[str], str] = _repo_path) -> dict[str, Any]:
    """Validate the tables of an improved-estimator config (``raw``, as read from TOML; ``source`` names it in
    messages); ``model_path`` turns a ``training.init`` / ``dagger.policy`` entry into a file path (a recipe
    maps stage names to its work dir). One ``ValueError`` lists every problem."""
    path = source
    problems = [f"{k}: unknown key (known: {', '.join(sorted(_TOP_KEYS))})" for k in raw if k not in _TOP_KEYS]
    paper = raw.get("paper", {})
    paper_cfg_path = paper.get("config", "paper.toml")
    for k in paper:
        if k not in ("config", "stride"):
            problems.append(f"paper.{k}: unknown key (known: config, stride)")
    model = {"hidden": [256, 256, 128], "activation": "relu", "features": "none", **raw.get("model", {})}
    for k, v in model.items():
        if k not in _MODEL_KEYS:
            problems.append(f"model.{k}: unknown key (known: {', '.join(_MODEL_KEYS)})")
    if not (isinstance(model["hidden"], list) and model["hidden"] and all(isinstance(h, int) and h > 0
                                                                         for h in model["hidden"])):
        problems.append(f"model.hidden = {model['hidden']!r}: expected a list of widths >= 1")
    if model["activation"] not in ("relu", "tanh"):
        problems.append(f"model.activation = {model['activation']!r}: expected 'relu' or 'tanh'")
    if model["features"] not in ("none", "slope"):
        problems.append(f"model.features = {model['features']!r}: expected 'none' or 'slope' (the window-slope "
                        "front-end of estimator.features)")
    training = {"seed": 0, "optimizer": "adam", "lr": 2e-3, "epochs": 12, "batch_size": 512,
                "undershoot_weight": 2.0, "closed_loop_weight": 1.0, "weight_decay": 0.0, "threads": 1,
                "validation_seed": 1001, "validation_runs": 192, **raw.get("training", {})}
    for k, v in training.items():
        if k not in _TRAIN_KEYS:
            problems.append(f"training.{k}: unknown key (known: {', '.join(_TRAIN_KEYS)})")
            continue
        want = _TRAIN_KEYS[k]
        if k == "init":   # warm start from a trained model
            if not isinstance(v, str) or not Path(model_path(v)).is_file():
                problems.append(f"training.{k} = {v!r}: expected the path of an ONNX model to start from")
            else:
                training[k] = model_path(v)
            continue
        if want is float and not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                  and v >= 0):
            problems.append(f"training.{k} = {v!r}: expected a finite number >= 0")
        if want is int and not (isinstance(v, int) and not isinstance(v, bool) and v >= (0 if "seed" in k else 1)):
            problems.append(f"training.{k} = {v!r}: expected an integer >= {0 if 'seed' in k else 1}")
    if training.get("optimizer") not in ("adam", "sgd"):
        problems.append(f"training.optimizer = {training.get('optimizer')!r}: expected 'adam' or 'sgd'")
    cl = None
    try:
        cl = ClosedLoopConfig.from_dict(raw.get("closed_loop", {}), f"{path} [closed_loop]")
    except ValueError as exc:
        problems.append(str(exc))
    pcfg = None
    try:
        p = Path(paper_cfg_path)
        pcfg = load_config(p if p.is_absolute() or p.is_file() else CONFIG_DIR / p)
        if "stride" in paper:
            pcfg["dataset"]["stride"] = int(paper["stride"])
    except ValueError as exc:
        problems.append(f"paper.config: {exc}")
    if pcfg is not None and cl is not None and pcfg["dataset"]["window"] != cl.window:
        problems.append(f"closed_loop.window = {cl.window} differs from the paper config's window "
                        f"{pcfg['dataset']['window']}")
    dagger = raw.get("dagger")
    if dagger is not None:
        dagger = {"policy": "self", "runs": 512, "share": 0.7, "seed": 4242, **dagger}
        for k in dagger:
            if k not in _DAGGER_KEYS:
                problems.append(f"dagger.{k}: unknown key (known: {', '.join(_DAGGER_KEYS)})")
        if not (isinstance(dagger["runs"], int) and dagger["runs"] >= 1):
            problems.append(f"dagger.runs = {dagger['runs']!r}: expected an integer >= 1")
        if not (isinstance(dagger["share"], (int, float)) and 0 < dagger["share"] <= 1):
            problems.append(f"dagger.share = {dagger['share']!r}: expected a share in (0, 1]")
        pol = dagger["policy"]
        pols = pol if isinstance(pol, list) else [pol]
        if not pols or not all(isinstance(x, str) for x in pols):
            problems.append(f"dagger.policy = {pol!r}: expected \"self\", an ONNX path or a list of paths")
        else:
            pols = [x if x == "self" else model_path(x) for x in pols]
            dagger["policy"] = pols if isinstance(pol, list) else pols[0]
            for x in pols:
                if x != "self" and not Path(x).is_file():
                    problems.append(f"dagger.policy = {x!r}: no such ONNX file")
            # horizon of the on-policy runs: one number, or one per policy (a drift that builds up over
            # seconds of closed loop is only seen by runs that long); default the closed-loop runs' t_max
            tm = dagger.get("t_max")
            tms = tm if isinstance(tm, list) else [tm] * len(pols)
            if tm is not None and (len(tms) != len(pols) or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in tms)):
                problems.append(f"dagger.t_max = {tm!r}: expected a time > 0 s, or a list of {len(pols)} "
                                f"(one per policy)")
    # [fmu]: start values of the estimator FMU's parameters this model was validated with (ONNX metadata
    # props "fmu_start.<name>"; cosim.export checks the names against the FMU's variable table)
    fmu = raw.get("fmu", {})
    for k, v in fmu.items():
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)):
            problems.append(f"fmu.{k} = {v!r}: expected a finite number (an estimator FMU parameter's start value)")
    if problems:
        raise ValueError(f"invalid improved-estimator configuration {str(path)!r}:\n  - " + "\n  - ".join(problems))
    return {"source": str(path), "paper_config": str(paper_cfg_path), "paper": pcfg, "closed_loop": cl,
            "model": model, "training": training, "dagger": dagger, "fmu": {k: float(v) for k, v in fmu.items()},
            "raw": raw}


# --------------------------------------------------------------------------------------------------------
# ONNX with constant input normalisation


def normalised_mlp_onnx(weights, biases, activation: str, window: int, mean: np.ndarray, std: np.ndarray,
                        doc: str = "", min_window_pairs: int | None = None,
                        fmu_start_values: dict[str, float] | None = None):
    """``(x - mean) / std`` (constant Sub and Div nodes, shape [1, 2P]) in front of the Gemm MLP; a model
    trained on partial windows declares its minimum fill as the ``min_window_pairs`` metadata property."""
    import onnx
    from onnx import helper, numpy_helper

    core = mlp_to_onnx(weights, biases, activation, window, doc)
    g = core.graph
    for node in g.node:
        for i, name in enumerate(node.input):
            if name == INPUT_NAME:
                node.input[i] = "x_normalised"
    norm = [helper.make_node("Sub", [INPUT_NAME, "input_mean"], ["x_centred"], name="normalise_sub"),
            helper.make_node("Div", ["x_centred", "input_std"], ["x_normalised"], name="normalise_div")]
    nodes = norm + list(g.node)
    del g.node[:]
    g.node.extend(nodes)
    g.initializer.extend([numpy_helper.from_array(mean.reshape(1, -1).astype(np.float32), "input_mean"),
                          numpy_helper.from_array(std.reshape(1, -1).astype(np.float32), "input_std")])
    if min_window_pairs is not None and min_window_pairs < window:
        prop = core.metadata_props.add()
        prop.key, prop.value = "min_window_pairs", str(int(min_window_pairs))
    for name, value in (fmu_start_values or {}).items():
        prop = core.metadata_props.add()
        prop.key, prop.value = START_PREFIX + name, repr(float(value))
    onnx.checker.check_model(core)
    return core


def read_normalised_mlp(path: str | Path) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray, str]:
    """(weights, biases, mean, std, activation) of an ONNX file written by :func:`normalised_mlp_onnx`
    (or of a plain :func:`estimator.onnx_model.mlp_to_onnx` file: mean 0, std 1)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    P2 = None
    weights, biases, act = [], [], "relu"
    for node in m.graph.node:
        if node.op_type == "Gemm":
            attrs = {a.name: a for a in node.attribute}
            w = init[node.input[1]]
            if not ("transB" in attrs and attrs["transB"].i == 1):
                w = w.T
            weights.append(w.astype(np.float64))
            biases.append(init[node.input[2]].astype(np.float64).reshape(-1))
        elif node.op_type in ("Relu", "Tanh"):
            act = node.op_type.lower()
        elif node.op_type not in ("Sub", "Div"):
            raise ValueError(f"{path}: unexpected node {node.op_type} for a normalised MLP")
    P2 = weights[0].shape[1]
    mean = init.get("input_mean", np.zeros((1, P2))).reshape(-1).astype(np.float64)
    std = init.get("input_std", np.ones((1, P2))).reshape(-1).astype(np.float64)
    return weights, biases, mean, std, act


def ensemble_onnx(paths: Sequence[str | Path], out_path: str | Path) -> Path:
    """The mean of several MLP estimators as ONE MLP (the FMU exporter's operators only): each member's input
    normalisation folded into its first layer, hidden layers stacked block-diagonally, the last layer the
    average. Writes ``out_path`` and a metadata JSON (members, their SHA-256, the union of their training
    input ranges); returns the path."""
    import onnx

    members = [read_normalised_mlp(p) for p in paths]
    depth = {len(m[0]) for m in members}
    acts = {m[4] for m in members}
    if len(depth) != 1 or len(acts) != 1:
        raise ValueError("ensemble members need the same depth and activation")
    k = len(members)
    W, B = [], []
    for layer in range(depth.pop()):
        ws, bs = [], []
        for w_, b_, mean, std, _ in members:
            w, b = w_[layer], b_[layer]
            if layer == 0:
                b = b - w @ (mean / std)
                w = w / std[None, :]
            ws.append(w)
            bs.append(b)
        if layer == 0:
            W.append(np.concatenate(ws, axis=0))
        elif layer == len(members[0][0]) - 1:
            W.append(np.concatenate(ws, axis=1) / k)
        else:
            rows = sum(w.shape[0] for w in ws)
            cols = sum(w.shape[1] for w in ws)
            blk = np.zeros((rows, cols))
            r = c = 0
            for w in ws:
                blk[r:r + w.shape[0], c:c + w.shape[1]] = w
                r += w.shape[0]
                c += w.shape[1]
            W.append(blk)
        B.append(np.sum(bs, axis=0) / k if layer == len(members[0][0]) - 1 else np.concatenate(bs))
    P = W[0].shape[1] // 2
    out_path = Path(out_path)
    model = mlp_to_onnx([w.astype(np.float32) for w in W], [b.astype(np.float32) for b in B], acts.pop(), P,
                        doc=f"optislip ensemble (mean) of {k} optimal-slip MLPs: "
                            + ", ".join(Path(p).name for p in paths))
    # the mean is only defined once every member estimates: the largest minimum window fill
    from .onnx_model import min_window_pairs

    min_pairs = max(min_window_pairs({q.key: q.value for q in onnx.load(str(p)).metadata_props}, P, p)
                    for p in paths)
    if min_pairs < P:
        prop = model.metadata_props.add()
        prop.key, prop.value = "min_window_pairs", str(min_pairs)
    onnx.save(model, str(out_path))
    metas = [json.loads(Path(p).with_suffix(".json").read_text()) for p in paths]
    rng = {"lambda": [min(m["training_input_ranges"]["lambda"][0] for m in metas),
                      max(m["training_input_ranges"]["lambda"][1] for m in metas)],
           "mu": [min(m["training_input_ranges"]["mu"][0] for m in metas),
                  max(m["training_input_ranges"]["mu"][1] for m in metas)]}
    meta = {k_: metas[0][k_] for k_ in ("format", "input", "output", "config", "dataset_seed") if k_ in metas[0]}
    meta["input"] = {k_: v for k_, v in meta["input"].items() if k_ != "normalisation"}
    meta["input"]["min_window_pairs"] = min_pairs
    meta.update({"onnx_file": out_path.name, "onnx_sha256": sha256_file(out_path), "training_input_ranges": rng,
                 "ensemble_members": [{"path": str(p), "sha256": sha256_file(p),
                                       "metrics": m.get("metrics", {}).get("rmse")} for p, m in zip(paths, metas)],
                 "config_file": "ensemble of " + ", ".join(str(m.get("config_file")) for m in metas)})
    out_path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return out_path


# --------------------------------------------------------------------------------------------------------
# Training


def build_training_data(cfg: dict[str, Any], log: Callable[[str], None] = print,
                        cache_dir: str | Path | None = None) -> dict[str, Any]:
    """The paper dataset (its splits) and the closed-loop windows (train, and validation from another seed);
    ``cache_dir``: where the window sets are cached (None: :func:`window_cache_dir`)."""
    t0 = time.perf_counter()
    paper = build_dataset(cfg["paper"], log=log)
    cl_cfg: ClosedLoopConfig = cfg["closed_loop"]
    from dataclasses import replace

    tr = cfg["training"]
    cl_train = cached_closed_loop_windows(cl_cfg, log=log, cache_dir=cache_dir)
    cl_val = cached_closed_loop_windows(replace(cl_cfg, seed=tr["validation_seed"], runs=tr["validation_runs"]),
                                        log=None, cache_dir=cache_dir)
    log(f"training data: paper train {len(paper.splits['train'])} windows, closed-loop train {len(cl_train)}, "
        f"closed-loop validation {len(cl_val)} ({time.perf_counter() - t0:.0f} s)")
    return {"paper": paper, "cl_train": cl_train, "cl_val": cl_val}


def window_cache_dir() -> Path:
    """``$OPTISLIP_DATA_CACHE``, default ``~/.cache/optislip_data/windows`` (outside the FMU cache
    ``~/.cache/optislip`` that tools may wipe)."""
    return Path(os.environ.get("OPTISLIP_DATA_CACHE", Path.home() / ".cache" / "optislip_data" / "windows"))


def cached_closed_loop_windows(cfg: ClosedLoopConfig, log: Callable[[str], None] | None = None, *,
                               policy: str | Path | None = None, policy_share: float = 0.0,
                               cache_dir: str | Path | None = None) -> WindowSet:
    """:func:`build_closed_loop_windows`, cached under ``cache_dir`` (None: :func:`window_cache_dir`) by a
    hash of the config, the policy model and ``GENERATOR_VERSION`` (bump it whenever the generator's output
    changes)."""
    import hashlib
    from dataclasses import asdict

    pol = "" if policy is None else sha256_file(policy) + f"/{policy_share}"
    fields_ = asdict(cfg)
    if not fields_["min_window_pairs"]:  # added later: its default keeps the keys of earlier caches
        del fields_["min_window_pairs"]
    key = hashlib.sha256((json.dumps(fields_, sort_keys=True, default=list) + GENERATOR_VERSION + pol)
                         .encode()).hexdigest()[:20]
    root = Path(cache_dir) if cache_dir is not None else window_cache_dir()
    path = root / f"closed_loop_{key}.npz"
    if path.is_file():
        with np.load(path) as z:
            if log:
                log(f"closed-loop windows from cache {path}")
            return WindowSet(z["x"], z["y"], z["curve"])
    ws = build_closed_loop_windows(cfg, log=log, policy=policy, policy_share=policy_share)
    root.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=root, suffix=".npz")
    os.close(fd)
    np.savez(tmp, x=ws.x, y=ws.y, curve=ws.curve)
    os.replace(tmp, path)
    return ws


def _rmse(pred: np.ndarray, y: np.ndarray) -> float:
    if y.size == 0:
        return float("nan")
    e = pred.astype(np.float64) - y.astype(np.float64)
    return float(np.sqrt(np.mean(e * e)))


def _warm_start(net, init: tuple | dict, model_cfg: dict[str, Any], slope_features: bool, source: str) -> None:
    """Copy a trained model into ``net``: a plain MLP (``read_normalised_mlp`` tuple; the slope front-end's own
    first-layer weights then start at zero) or a slope-feature model (``read_slope_net`` dict, every weight), so
    training starts from exactly the starting model."""
    import torch
    import torch.nn as nn

    if isinstance(init, dict):
        if not slope_features:
            raise ValueError(f"training.init = {source!r} has the window-slope front-end; the config's model "
                             "needs features = \"slope\" to start from it")
        n = sum(1 for k in init if k[0] == "W" and k[1:].isdigit())
        weights = [init[f"W{i}"].astype(np.float64) for i in range(n)]
        biases = [init[f"b{i}"].astype(np.float64) for i in range(n)]
        act = model_cfg["activation"]
    else:
        weights, biases, _, _, act = init
    widths = [w.shape[0] for w in weights[:-1]]
    if widths != list(model_cfg["hidden"]) or act != model_cfg["activation"]:
        raise ValueError(f"training.init = {source!r}: hidden {widths} / {act} differ from the config's model "
                         f"{model_cfg['hidden']} / {model_cfg['activation']}")
    lin = ([net.first] + [m for m in net.rest if isinstance(m, nn.Linear)] if slope_features
           else [m for m in net if isinstance(m, nn.Linear)])
    with torch.no_grad():
        for m, w, b in zip(lin, weights, biases):
            m.weight.copy_(torch.from_numpy(w.astype(np.float32)))
            m.bias.copy_(torch.from_numpy(b.astype(np.float32)))
        if isinstance(init, dict):
            net.first_slope.weight.copy_(torch.from_numpy(init["Ws"].T.astype(np.float32)))
            net.first_excite.weight.copy_(torch.from_numpy(init["We"].T.astype(np.float32)))
        elif slope_features:
            net.first_slope.weight.zero_()
            net.first_excite.weight.zero_()


def train_improved(config_path: str | Path | dict[str, Any] | None = None,
                   out_path: str | Path = "models/candidates/improved.onnx",
                   log: Callable[[str], None] = print, data: dict[str, Any] | None = None, *,
                   dagger: bool = True, policies: list[str] | None = None,
                   cache_dir: str | Path | None = None) -> Path:
    """Train the improved estimator per the config and write ONNX + metadata JSON; returns the ONNX path.

    With a ``[dagger]`` section (and ``dagger`` True) the closed-loop training windows are extended by
    on-policy windows, one set per entry of ``dagger.policy``: runs whose set-point comes from that policy
    estimator in the loop. An entry ``"self"`` at position i is the model this config trains with the first i
    policies only (written to ``<out>_round<i>.onnx``), so ``["self", "self"]`` is two DAgger rounds started
    from the config without on-policy data. ``policies`` overrides the list (used for those rounds).
    ``config_path`` may also be a config already loaded (:func:`improved_config_from_raw`); ``cache_dir``: where
    the closed-loop window sets are cached (None: :func:`window_cache_dir`)."""
    import torch

    from .train import build_mlp, onnx_parity

    cfg = config_path if isinstance(config_path, dict) else load_improved_config(config_path)
    out_path = Path(out_path)
    if out_path.suffix != ".onnx":
        raise ValueError(f"output path must end in .onnx, got {str(out_path)!r}")
    tr = cfg["training"]
    if data is None:
        data = build_training_data(cfg, log, cache_dir=cache_dir)
    paper, cl_train, cl_val = data["paper"], data["cl_train"], data["cl_val"]
    dg = cfg["dagger"] if dagger else None
    if dg is not None and policies is None:
        policies = dg["policy"] if isinstance(dg["policy"], list) else [dg["policy"]]
    policy_path = None
    if dg is not None and policies:
        from dataclasses import replace

        policy_path = []
        extras = [cl_train]
        for i, pol in enumerate(policies):
            if pol == "self":
                pol = train_improved(cfg, out_path.with_name(out_path.stem + f"_round{i}.onnx"), log,
                                     data, policies=list(policy_path), cache_dir=cache_dir)
            policy_path.append(str(pol))
            # Policy i: seed + i, so that adding a policy to the list keeps the earlier windows (and cache).
            tm = dg.get("t_max")
            tm = (tm[i] if isinstance(tm, list) else tm) if tm is not None else cfg["closed_loop"].t_max
            extra = cached_closed_loop_windows(replace(cfg["closed_loop"], seed=dg["seed"] + i, runs=dg["runs"],
                                                       t_max=float(tm)),
                                               log, policy=pol, policy_share=dg["share"], cache_dir=cache_dir)
            log(f"on-policy windows (policy {pol}): {len(extra)}")
            extras.append(extra)
        cl_train = WindowSet.concat(extras, cl_train.x.shape[1])
    torch.set_num_threads(tr["threads"])
    torch.manual_seed(tr["seed"])
    gen = torch.Generator().manual_seed(tr["seed"])
    P = paper.window
    xs = np.concatenate([paper.splits["train"].x, cl_train.x])
    ys = np.concatenate([paper.splits["train"].y, cl_train.y]).astype(np.float32)
    ws = np.concatenate([np.ones(len(paper.splits["train"]), np.float32),
                         np.full(len(cl_train), tr["closed_loop_weight"], np.float32)])
    # Per-kind normalisation constants (one mean/std for every lambda input, one for every mu input).
    mean = np.empty(2 * P, np.float32)
    std = np.empty(2 * P, np.float32)
    for k in (0, 1):
        mean[k::2] = xs[:, k::2].mean()
        std[k::2] = xs[:, k::2].std() + 1e-6
    init = None
    if tr.get("init"):
        from .features import read_slope_net

        # a slope-feature model continues as it is; a plain MLP gets a front-end starting at zero
        init = read_slope_net(tr["init"]) or read_normalised_mlp(tr["init"])
    if init is not None:   # a warm start keeps the starting model's normalisation
        mean, std = (init["mean"], init["std"]) if isinstance(init, dict) else (init[2], init[3])
        mean, std = mean.astype(np.float32), std.astype(np.float32)
    # features = "slope": the net takes raw windows and normalises inside (its front-end needs raw slips)
    slope_features = cfg["model"]["features"] == "slope"
    if slope_features:
        from .features import build_slope_net

        xt = torch.from_numpy(np.ascontiguousarray(xs, np.float32))
        net = build_slope_net(P, cfg["model"]["hidden"], cfg["model"]["activation"], mean, std)
        scale = (np.zeros_like(mean), np.ones_like(std))
    else:
        xt = torch.from_numpy((xs - mean) / std)
        net = build_mlp(P, cfg["model"]["hidden"], cfg["model"]["activation"])
        scale = (mean, std)
    if init is not None:
        _warm_start(net, init, cfg["model"], slope_features, tr["init"])
    yt = torch.from_numpy(ys).reshape(-1, 1)
    wt = torch.from_numpy(ws).reshape(-1, 1)
    if tr["optimizer"] == "adam":
        opt = torch.optim.Adam(net.parameters(), lr=tr["lr"], weight_decay=tr["weight_decay"])
    else:
        opt = torch.optim.SGD(net.parameters(), lr=tr["lr"], momentum=0.9, weight_decay=tr["weight_decay"])
    n = xt.shape[0]
    bs = tr["batch_size"]
    steps = tr["epochs"] * math.ceil(n / bs)
    if steps < MIN_STEPS:   # torch's OneCycleLR divides by zero at 10 steps and has no warm-up below
        raise ValueError(f"training: {steps} optimiser steps (training.epochs = {tr['epochs']} x "
                         f"{math.ceil(n / bs)} batches of training.batch_size = {bs} over {n} windows); the "
                         f"one-cycle schedule needs at least {MIN_STEPS}: raise epochs or lower batch_size")
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tr["lr"], total_steps=steps, pct_start=0.1)
    uw = tr["undershoot_weight"]

    def predict(x: np.ndarray) -> np.ndarray:
        net.eval()
        with torch.no_grad():
            return np.concatenate([net(torch.from_numpy(((x[i:i + 65536] - scale[0]) / scale[1]).astype(np.float32)))
                                   .numpy().reshape(-1)
                                   for i in range(0, x.shape[0], 65536)]) if x.shape[0] else np.zeros(0)

    def scores() -> dict[str, float]:
        return {"paper_validation": _rmse(predict(paper.splits["validation"].x), paper.splits["validation"].y),
                "paper_test": _rmse(predict(paper.splits["test"].x), paper.splits["test"].y),
                "paper_reference": _rmse(predict(paper.splits["reference"].x), paper.splits["reference"].y),
                "closed_loop_validation": _rmse(predict(cl_val.x), cl_val.y)}

    history = []
    best = (float("inf"), 0, None)
    t_start = time.perf_counter()
    for epoch in range(1, tr["epochs"] + 1):
        t0 = time.perf_counter()
        net.train()
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, bs):
            idx = perm[i:i + bs]
            pred = net(xt[idx])
            err = pred - yt[idx]
            w = wt[idx] * torch.where(err < 0, uw, 1.0)
            loss = (w * err * err).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * idx.shape[0]
        sc = scores()
        # Model selection: the mean of the paper validation and the closed-loop validation MSE.
        sel = 0.5 * (sc["paper_validation"] ** 2 + sc["closed_loop_validation"] ** 2)
        history.append({"epoch": epoch, "train_loss": total / n, **sc, "seconds": time.perf_counter() - t0})
        if sel < best[0]:
            best = (sel, epoch, {k: v.detach().clone() for k, v in net.state_dict().items()})
        log(f"epoch {epoch:2d}/{tr['epochs']} loss {total / n:.3e}  paper val {sc['paper_validation']:.4f} "
            f"test {sc['paper_test']:.4f} ref {sc['paper_reference']:.4f}  closed-loop val "
            f"{sc['closed_loop_validation']:.4f}  {time.perf_counter() - t0:.0f} s")
    net.load_state_dict(best[2])
    net.eval()
    train_seconds = time.perf_counter() - t_start
    import torch.nn as nn

    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(suffix=".onnx", dir=out_path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        import onnx

        class _Wrapped(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.net = net
                self.register_buffer("m", torch.from_numpy(mean))
                self.register_buffer("s", torch.from_numpy(std))

            def forward(self, x):
                return self.net((x - self.m) / self.s)

        doc = (f"optislip improved optimal-slip MLP (issue 7), P = {P}, input x = (lam_1, mu_1, ..., lam_P, "
               "mu_P), normalised inside the graph" + (", window-slope features" if slope_features else ""))
        if slope_features:
            from .features import slope_net_onnx

            props = {START_PREFIX + k: repr(float(v)) for k, v in cfg["fmu"].items()}
            if cfg["closed_loop"].first_estimate_pairs < P:
                props["min_window_pairs"] = str(int(cfg["closed_loop"].first_estimate_pairs))
            model = slope_net_onnx(net, P, cfg["model"]["activation"], doc=doc, metadata=props)
            wrapped = net
        else:
            lin = [m for m in net if isinstance(m, nn.Linear)]
            model = normalised_mlp_onnx([m.weight.detach().numpy().astype(np.float32) for m in lin],
                                        [m.bias.detach().numpy().astype(np.float32) for m in lin],
                                        cfg["model"]["activation"], P, mean, std, doc=doc,
                                        min_window_pairs=cfg["closed_loop"].first_estimate_pairs,
                                        fmu_start_values=cfg["fmu"])
            wrapped = _Wrapped().eval()
        onnx.save(model, str(tmp))

        parity = onnx_parity(wrapped, tmp, cl_val.x[:20000])
        if not parity <= PARITY_TOLERANCE:
            raise RuntimeError(f"ONNX export mismatch: max abs difference {parity:.3e} > {PARITY_TOLERANCE}")
        os.replace(tmp, out_path)
        os.chmod(out_path, 0o644)   # mkstemp made it private
    finally:
        if tmp.exists():
            tmp.unlink()
    onnx_model = OnnxSlipModel(out_path)
    rmse = {name: _rmse(onnx_model.predict(w.x), w.y) for name, w in paper.splits.items()}
    rmse["closed_loop_validation"] = _rmse(onnx_model.predict(cl_val.x), cl_val.y)
    lam_all = np.concatenate([paper.splits["train"].x[:, 0::2].ravel(), cl_train.x[:, 0::2].ravel()])
    mu_all = np.concatenate([paper.splits["train"].x[:, 1::2].ravel(), cl_train.x[:, 1::2].ravel()])
    from dataclasses import asdict

    meta = {
        "format": METADATA_FORMAT,
        "onnx_file": out_path.name,
        "onnx_sha256": sha256_file(out_path),
        "input": {"name": INPUT_NAME, "shape": ["N", 2 * P], "dtype": "float32", "window_pairs": P,
                  "min_window_pairs": cfg["closed_loop"].first_estimate_pairs,
                  "order": ["lambda", "mu"],
                  "layout": "interleaved: x = (lambda_1, mu_1, lambda_2, mu_2, ..., lambda_P, mu_P), oldest first",
                  "normalisation": {"mean_lambda": float(mean[0]), "std_lambda": float(std[0]),
                                    "mean_mu": float(mean[1]), "std_mu": float(std[1]),
                                    "where": "inside the graph (Sub, Div constants)"}},
        "output": {"name": OUTPUT_NAME, "shape": ["N", 1], "dtype": "float32", "meaning": "optimal slip lambda*"},
        "fmu_start_values": cfg["fmu"],
        "training_input_ranges": {"lambda": [float(lam_all.min()), float(lam_all.max())],
                                  "mu": [float(mu_all.min()), float(mu_all.max())]},
        "config_file": cfg["source"],
        # The paper dataset config (what `optislip evaluate` scores Table I on).
        "config": cfg["paper"],
        "improved_config": {"closed_loop": asdict(cfg["closed_loop"]), "model": cfg["model"], "dagger": dg,
                            "training": cfg["training"], "paper_config": cfg["paper_config"]},
        "dataset_seed": cfg["paper"]["dataset"]["seed"],
        "training_seed": tr["seed"],
        "dagger_policies": None if policy_path is None else [{"path": p_, "sha256": sha256_file(p_)}
                                                             for p_ in policy_path],
        "dataset_sizes": {**{k: len(v) for k, v in paper.splits.items()}, "closed_loop_train": len(cl_train),
                          "closed_loop_validation": len(cl_val)},
        "dataset_curves": int(paper.curves.shape[0]),
        "metrics": {"rmse": rmse, "best_epoch": best[1], "epochs_run": len(history),
                    "train_seconds": train_seconds, "history": history},
        "onnx_parity": {"max_abs_diff": parity, "tolerance": PARITY_TOLERANCE,
                        "windows": int(min(20000, len(cl_val))), "split": "closed_loop_validation"},
    }
    try:
        from .train import _versions

        meta["versions"] = _versions()
    except Exception:  # pragma: no cover
        pass
    mpath = out_path.with_suffix(".json")
    tmp_meta = mpath.with_suffix(".json.tmp")
    tmp_meta.write_text(json.dumps(meta, indent=2, allow_nan=True) + "\n")
    os.replace(tmp_meta, mpath)
    log("rmse: " + ", ".join(f"{k} {v:.4f}" for k, v in rmse.items()))
    log(f"wrote {out_path} and {mpath} (training {train_seconds:.0f} s, best epoch {best[1]})")
    return out_path


# --------------------------------------------------------------------------------------------------------
# Fast closed-loop check: NumPy reference + this estimator in the loop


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


def main(argv: list[str] | None = None) -> int:
    """``python -m estimator.improved train [--config FILE] [--out X.onnx]`` and
    ``python -m estimator.improved ensemble MODEL.onnx ... --out X.onnx``. The checks on the paper's scenarios
    (NumPy loop, real FMUs, robustness set) need the co-simulation and live in
    ``benchmarks/estimator_checks.py``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m estimator.improved")
    sub = p.add_subparsers(dest="cmd", required=True)
    en = sub.add_parser("ensemble")
    en.add_argument("models", nargs="+")
    en.add_argument("--out", required=True)
    t = sub.add_parser("train")
    t.add_argument("--config", default=None)
    t.add_argument("--out", default="models/candidates/improved.onnx")
    a = p.parse_args(argv)
    logf = lambda s: print(s, flush=True)  # noqa: E731
    if a.cmd == "train":
        train_improved(a.config, a.out, log=logf)
    else:
        logf(f"wrote {ensemble_onnx(a.models, a.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
