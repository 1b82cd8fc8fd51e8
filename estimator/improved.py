"""The improved optimal-slip estimator: its config and its trainer (mixed windows, normalised MLP, asymmetric
loss, on-policy rounds).

``train_improved(config, out_path)`` trains from a config like a stage of ``estimator/configs/recipes/
default.toml`` (tables below) and writes the ONNX model and its metadata JSON:

* ``[paper]``: the paper's dataset config (``estimator/configs/paper.toml`` by default, or a variant) whose
  *training* windows are kept in the mix (so that Table I is still earned on the paper's sweep windows);
* ``[closed_loop]``: :class:`estimator.closed_loop_data.ClosedLoopConfig` keys: the windows of simulated
  closed- and open-loop braking runs; a second generator with seed ``validation_seed`` gives the closed-loop
  validation windows;
* ``[model]``: hidden widths, activation (``relu`` / ``tanh``), ``features = "slope"`` for the window-slope
  front-end of :mod:`estimator.features` (the net then takes raw windows and normalises inside);
* ``[training]``: Adam, learning rate (one-cycle schedule), epochs, batch size, the undershoot weight of the
  loss (squared error times ``undershoot_weight`` where the estimate is below the label), the weight of the
  closed-loop windows against the paper windows, seed, threads; ``init``: a trained model to start from (its
  weights and normalisation; from a plain MLP, a slope front-end's own weights start at zero);
* ``[dagger]``: on-policy windows, one set per policy model (:mod:`estimator.data_sources`); ``policy_fmu``:
  estimator-FMU parameters the policies run with in the loop (``output_tau``, ``hold_slip_spread``; absent: each
  policy's own declared ones, as the recorded stages were made);
* ``[fmu]``: start values of estimator-FMU parameters the model declares (ONNX metadata properties);
* ``[domain]``: ``runs``, ``seed``, ``validation_runs`` of closed-loop runs on a user's domain's plants added to
  the config's own, ``policy_runs`` on-policy runs per ``[dagger]`` policy on them, ``sweep_curves`` Table I-style
  curves per surface of the domain's sampling (seed ``seed``) (``optislip train
  --domain FILE``, :mod:`estimator.domain_data`); needs a domain. With a domain and no such table, every
  closed-loop and on-policy window comes from the domain's plants.

The data come from :mod:`estimator.data_sources`, the epochs from the one training loop
:func:`estimator.fit.fit`, the ONNX forms and export checks from :mod:`estimator.mlp`. The exported graph
(without the front-end) is ``Sub`` / ``Div`` (constant per-input normalisation) followed by the ``Gemm``
layers, input ``[N, 2P]`` interleaved (lambda, mu) oldest first, output ``[N, 1]``: what the estimator-FMU
exporter takes. ``training_input_ranges`` in the metadata are the min/max over all training windows, so the
FMU's envelope check accepts what the training saw.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .closed_loop_data import ClosedLoopConfig
from .config import CONFIG_DIR, load_config
from .data_sources import build_training_data, on_policy_window_set
from .dataset import WindowSet
from .fit import fit
from .mlp import (METADATA_FORMAT, PARITY_TOLERANCE, build_mlp, library_versions, normalised_mlp_onnx, onnx_parity,
                  read_normalised_mlp)
from .onnx_model import INPUT_NAME, OUTPUT_NAME, START_PREFIX, OnnxSlipModel, sha256_file

IMPROVED_CONFIG = CONFIG_DIR / "improved.toml"
MIN_STEPS = 20                                # optimiser steps the one-cycle schedule needs at least
TRAINER_VERSION = "improved-trainer/1"        # bump when train_improved gives other weights for the same inputs

_MODEL_KEYS = {"hidden": list, "activation": str, "features": str, "slope_eps": float, "excitation_scales": list}
_TRAIN_KEYS = {"seed": int, "optimizer": str, "lr": float, "epochs": int, "batch_size": int,
               "undershoot_weight": float, "closed_loop_weight": float, "weight_decay": float, "threads": int,
               "validation_seed": int, "validation_runs": int, "init": str}
_TOP_KEYS = {"paper", "closed_loop", "model", "training", "dagger", "fmu", "domain"}
_DOMAIN_KEYS = {"runs": 256, "seed": 11, "validation_runs": 64, "policy_runs": 0, "sweep_curves": 0}
_DAGGER_KEYS = ("policy", "runs", "share", "seed", "t_max", "policy_fmu")
POLICY_FMU_KEYS = ("output_tau", "hold_slip_spread")   # estimator-FMU parameters a policy can be run with


def _path_beside(config: Path) -> Callable[[str], str]:
    """The model-path rule of a config file: as given if absolute or found from the working directory, else
    relative to the config file's folder (never the repository's: an installed package has none)."""
    def resolve(path: str) -> str:
        return path if Path(path).is_absolute() or Path(path).is_file() else str(config.parent / path)

    return resolve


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
    return improved_config_from_raw(raw, str(path), _path_beside(path))


def improved_config_from_raw(raw: dict[str, Any], source: str, model_path: Callable[[str], str] = str, *,
                             check_files: bool = True, domain: Any = None) -> dict[str, Any]:
    """Validate the tables of an improved-estimator config (``raw``, as read from TOML; ``source`` names it in
    messages); ``model_path`` turns a ``training.init`` / ``dagger.policy`` entry into a file path (a recipe
    maps stage names to its work dir); ``check_files`` False skips the check that those files exist (a recipe
    validates its later stages before their models are trained); ``domain``: the
    :class:`estimator.domain_data.TrainingDomain` to train on (None: none; a ``[domain]`` table then needs
    ``check_files`` False, as when a recipe is validated before its domain is given). One ``ValueError`` lists
    every problem."""
    path = source
    not_tables = [f"{k} = {v!r}: expected a table" for k, v in raw.items() if k in _TOP_KEYS and not isinstance(v, dict)]
    if not_tables:
        raise ValueError(f"invalid improved-estimator configuration {str(path)!r}:\n  - " + "\n  - ".join(not_tables))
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
    # the front-end's constants (default: estimator.features' own); only a slope front-end has them
    for k in ("slope_eps", "excitation_scales"):
        if k in model and model["features"] != "slope":
            problems.append(f"model.{k}: only for features = \"slope\" (the window-slope front-end)")
    eps = model.get("slope_eps", 1.0)
    if not (isinstance(eps, float) and math.isfinite(eps) and eps > 0):
        problems.append(f"model.slope_eps = {eps!r}: expected a finite number > 0 (the slope's denominator floor)")
    scales = model.get("excitation_scales", [1.0])
    if not (isinstance(scales, list) and scales and all(isinstance(e, float) and math.isfinite(e) and e > 0
                                                        for e in scales)):
        problems.append(f"model.excitation_scales = {scales!r}: expected a list of numbers > 0")
    training = {"seed": 0, "optimizer": "adam", "lr": 2e-3, "epochs": 12, "batch_size": 512,
                "undershoot_weight": 2.0, "closed_loop_weight": 1.0, "weight_decay": 0.0, "threads": 1,
                "validation_seed": 1001, "validation_runs": 192, **raw.get("training", {})}
    for k, v in training.items():
        if k not in _TRAIN_KEYS:
            problems.append(f"training.{k}: unknown key (known: {', '.join(_TRAIN_KEYS)})")
            continue
        want = _TRAIN_KEYS[k]
        if k == "init":   # warm start from a trained model
            if not isinstance(v, str) or (check_files and not Path(model_path(v)).is_file()):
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
        dagger = {"policy": [], "runs": 512, "share": 0.7, "seed": 4242, **dagger}
        for k in dagger:
            if k not in _DAGGER_KEYS:
                problems.append(f"dagger.{k}: unknown key (known: {', '.join(_DAGGER_KEYS)})")
        if not (isinstance(dagger["runs"], int) and dagger["runs"] >= 1):
            problems.append(f"dagger.runs = {dagger['runs']!r}: expected an integer >= 1")
        pf = dagger.get("policy_fmu")
        if pf is not None and not (isinstance(pf, dict) and all(
                k in POLICY_FMU_KEYS and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                and v >= 0 for k, v in pf.items())):
            problems.append(f"dagger.policy_fmu = {pf!r}: expected a table of {', '.join(POLICY_FMU_KEYS)} = a number "
                            ">= 0 (the estimator-FMU parameters the policies run with in the loop)")
        if not (isinstance(dagger["share"], (int, float)) and 0 < dagger["share"] <= 1):
            problems.append(f"dagger.share = {dagger['share']!r}: expected a share in (0, 1]")
        pol = dagger["policy"]
        pols = pol if isinstance(pol, list) else [pol]
        if not pols or not all(isinstance(x, str) for x in pols):
            problems.append(f"dagger.policy = {pol!r}: expected an ONNX path or a list of paths (the models "
                            "whose on-policy windows to add)")
        elif "self" in pols:   # the rounds of the first DAgger configs
            problems.append("dagger.policy = 'self': on-policy rounds are the stages of a recipe now "
                            "(estimator/configs/recipes, docs/estimator.md); expected an ONNX path")
        else:
            pols = [model_path(x) for x in pols]
            dagger["policy"] = pols
            for x in pols:
                if check_files and not Path(x).is_file():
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
    dom = raw.get("domain")
    if dom is not None:
        for k in dom:
            if k not in _DOMAIN_KEYS:
                problems.append(f"domain.{k}: unknown key (known: {', '.join(_DOMAIN_KEYS)})")
        dom = {**_DOMAIN_KEYS, **dom}
        for k, low in (("runs", 1), ("seed", 0), ("validation_runs", 1), ("policy_runs", 0), ("sweep_curves", 0)):
            v = dom[k]
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= low):
                problems.append(f"domain.{k} = {v!r}: expected an integer >= {low}")
        if domain is None and check_files:
            problems.append("[domain]: this config trains on a user's domain: give the domain file "
                            "(optislip train --domain FILE)")
    if problems:
        raise ValueError(f"invalid improved-estimator configuration {str(path)!r}:\n  - " + "\n  - ".join(problems))
    return {"source": str(path), "paper_config": str(paper_cfg_path), "paper": pcfg, "closed_loop": cl,
            "model": model, "training": training, "dagger": dagger, "fmu": {k: float(v) for k, v in fmu.items()},
            "domain": dom, "domain_source": domain, "raw": raw}


# --------------------------------------------------------------------------------------------------------
# Training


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
                   cache_dir: str | Path | None = None) -> Path:
    """Train the improved estimator per the config and write ONNX + metadata JSON; returns the ONNX path.

    With a ``[dagger]`` table the closed-loop training windows are extended by on-policy windows, one set per
    model of ``dagger.policy`` (runs whose set-point comes from that estimator in the loop); successive rounds
    are successive stages of a recipe (:mod:`estimator.recipe`). ``config_path``: a config file, or a config
    already loaded (:func:`improved_config_from_raw`); ``data``: the output of
    :func:`estimator.data_sources.build_training_data` if already built; ``cache_dir``: where the closed-loop
    window sets are cached (None: :func:`estimator.data_sources.window_cache_dir`)."""
    import torch

    cfg = config_path if isinstance(config_path, dict) else load_improved_config(config_path)
    out_path = Path(out_path)
    if out_path.suffix != ".onnx":
        raise ValueError(f"output path must end in .onnx, got {str(out_path)!r}")
    tr = cfg["training"]
    if data is None:
        data = build_training_data(cfg, log, cache_dir=cache_dir)
    paper, cl_train, cl_val = data["paper"], data["cl_train"], data["cl_val"]
    dg = cfg["dagger"]
    policy_path = None
    if dg is not None:
        policy_path = [str(p) for p in dg["policy"]]
        extras = [cl_train] + [on_policy_window_set(cfg, i, pol, log, cache_dir=cache_dir)
                               for i, pol in enumerate(policy_path)]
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
        from .features import EXCITATION_SCALES, SLOPE_EPS

        net = build_slope_net(P, cfg["model"]["hidden"], cfg["model"]["activation"], mean, std,
                              eps=cfg["model"].get("slope_eps", SLOPE_EPS),
                              excitation_scales=cfg["model"].get("excitation_scales", EXCITATION_SCALES))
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

    def evaluate(epoch: int, train_loss: float, lr: float) -> tuple[float, dict[str, Any], str]:
        sc = scores()
        # Model selection: the mean of the paper validation and the closed-loop validation MSE.
        sel = 0.5 * (sc["paper_validation"] ** 2 + sc["closed_loop_validation"] ** 2)
        return sel, {"train_loss": train_loss, **sc}, (
            f"loss {train_loss:.3e}  paper val {sc['paper_validation']:.4f} test {sc['paper_test']:.4f} "
            f"ref {sc['paper_reference']:.4f}  closed-loop val {sc['closed_loop_validation']:.4f}")

    def batch_loss(idx):
        err = net(xt[idx]) - yt[idx]
        w = wt[idx] * torch.where(err < 0, uw, 1.0)
        return (w * err * err).mean()

    info = fit(net, n, batch_loss, opt, epochs=tr["epochs"], batch_size=bs, generator=gen, evaluate=evaluate,
               step_schedule=sched, log=log)
    train_seconds, history, best_epoch = info["train_seconds"], info["history"], info["best_epoch"]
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
        td = cfg.get("domain_source")
        domain_props = td.metadata() if td is not None else {}
        if slope_features:
            from .features import slope_net_onnx

            props = {START_PREFIX + k: repr(float(v)) for k, v in cfg["fmu"].items()}
            props.update(domain_props)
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
            for k, v in domain_props.items():
                entry = model.metadata_props.add()
                entry.key, entry.value = k, v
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
        "metrics": {"rmse": rmse, "best_epoch": best_epoch, "epochs_run": len(history),
                    "train_seconds": train_seconds, "history": history},
        "domain": None if td is None else {"sha256": td.sha256, "summary": td.summary(), "file": Path(td.path).name,
                                           "table": cfg.get("domain")},
        "onnx_parity": {"max_abs_diff": parity, "tolerance": PARITY_TOLERANCE,
                        "windows": int(min(20000, len(cl_val))), "split": "closed_loop_validation"},
    }
    meta["versions"] = library_versions()
    mpath = out_path.with_suffix(".json")
    tmp_meta = mpath.with_suffix(".json.tmp")
    tmp_meta.write_text(json.dumps(meta, indent=2, allow_nan=True) + "\n")
    os.replace(tmp_meta, mpath)
    log("rmse: " + ", ".join(f"{k} {v:.4f}" for k, v in rmse.items()))
    log(f"wrote {out_path} and {mpath} (training {train_seconds:.0f} s, best epoch {best_epoch})")
    return out_path


# --------------------------------------------------------------------------------------------------------
# Fast closed-loop check: NumPy reference + this estimator in the loop
