"""The training data sources of the improved estimator: the paper's sweep windows (:mod:`estimator.dataset`),
simulated closed-loop windows and on-policy (DAgger) windows (:mod:`estimator.closed_loop_data`), each
closed-loop window set cached by content.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .closed_loop_data import ClosedLoopConfig, build_closed_loop_windows
from .dataset import WindowSet, build_dataset
from .onnx_model import sha256_file

GENERATOR_VERSION = "closed-loop-windows/2"   # bump when estimator/closed_loop_data.py changes its output
# ClosedLoopConfig fields added after GENERATOR_VERSION 2: left out of the cache key at their defaults
LATER_FIELDS = ("min_window_pairs", "aircraft_vehicle_share", "aircraft_mass", "aircraft_inertia_ratio",
                "aircraft_radius", "delay_share", "actuator_share", "actuator_tau", "load_share", "load_mean",
                "load_amplitude", "load_frequency", "gain_share", "gain_scale", "quantum_share",
                "wheel_speed_quantum")


def build_training_data(cfg: dict[str, Any], log: Callable[[str], None] = print,
                        cache_dir: str | Path | None = None) -> dict[str, Any]:
    """The paper dataset (its splits) and the closed-loop windows (train, and validation from another seed);
    ``cache_dir``: where the window sets are cached (None: :func:`window_cache_dir`).

    With a training domain (``cfg["domain_source"]``, :class:`estimator.domain_data.TrainingDomain`) and no
    ``[domain]`` table, every closed-loop window comes from the domain's plants; with a ``[domain]`` table the
    config's own windows stay and ``domain.runs`` (validation: ``domain.validation_runs``) runs on the
    domain's plants are added."""
    t0 = time.perf_counter()
    paper = build_dataset(cfg["paper"], log=log)
    cl_cfg: ClosedLoopConfig = cfg["closed_loop"]
    tr = cfg["training"]
    td, table = cfg.get("domain_source"), cfg.get("domain")
    own = td is None or table is not None
    val_cfg = replace(cl_cfg, seed=tr["validation_seed"], runs=tr["validation_runs"])
    train_parts, val_parts = [], []
    if own:
        train_parts.append(cached_closed_loop_windows(cl_cfg, log=log, cache_dir=cache_dir))
        val_parts.append(cached_closed_loop_windows(val_cfg, log=None, cache_dir=cache_dir))
    if td is not None:
        d_train = td.closed_loop(cl_cfg if table is None else replace(cl_cfg, seed=table["seed"], runs=table["runs"]))
        d_val = td.closed_loop(val_cfg if table is None else replace(val_cfg, runs=table["validation_runs"]))
        train_parts.append(cached_closed_loop_windows(d_train, log=log, cache_dir=cache_dir, surfaces=td.sampler))
        val_parts.append(cached_closed_loop_windows(d_val, log=None, cache_dir=cache_dir, surfaces=td.sampler))
        log(f"domain {td.domain.name} ({td.sha256[:16]}): closed-loop train {len(train_parts[-1])} windows, "
            f"validation {len(val_parts[-1])}")
        if table is not None and table["sweep_curves"] > 0:   # Table I-style windows of the domain's curves
            from .domain_data import sweep_windows

            sweeps = sweep_windows(td, cl_cfg.window, table["seed"], table["sweep_curves"])
            train_parts += list(sweeps.values())
            log(f"domain {td.domain.name}: {sum(len(w) for w in sweeps.values())} sweep windows")
    width = 2 * cl_cfg.window
    cl_train, cl_val = (parts[0] if len(parts) == 1 else WindowSet.concat(parts, width)
                        for parts in (train_parts, val_parts))
    log(f"training data: paper train {len(paper.splits['train'])} windows, closed-loop train {len(cl_train)}, "
        f"closed-loop validation {len(cl_val)} ({time.perf_counter() - t0:.0f} s)")
    return {"paper": paper, "cl_train": cl_train, "cl_val": cl_val}


def window_cache_dir() -> Path:
    """``$OPTISLIP_DATA_CACHE``, default ``~/.cache/optislip_data/windows`` (outside the FMU cache
    ``~/.cache/optislip`` that tools may wipe)."""
    return Path(os.environ.get("OPTISLIP_DATA_CACHE", Path.home() / ".cache" / "optislip_data" / "windows"))


def cached_closed_loop_windows(cfg: ClosedLoopConfig, log: Callable[[str], None] | None = None, *,
                               policy: str | Path | None = None, policy_share: float = 0.0,
                               policy_fmu: dict[str, float] | None = None,
                               cache_dir: str | Path | None = None, surfaces: Any = None) -> WindowSet:
    """:func:`build_closed_loop_windows`, cached under ``cache_dir`` (None: :func:`window_cache_dir`) by a
    hash of the config, the policy model, the surface sampler's ``digest()`` (a domain's, with its file's
    SHA-256) and ``GENERATOR_VERSION`` (bump it whenever the generator's output changes)."""
    pol = "" if policy is None else sha256_file(policy) + f"/{policy_share}"
    if policy is not None and policy_fmu:   # the policy's FMU parameters in the loop (absent: its own)
        pol += "/" + json.dumps(policy_fmu, sort_keys=True)
    if surfaces is not None:   # absent: the key of every earlier config stays as it was
        pol += "/surfaces:" + surfaces.digest()
    fields_ = asdict(cfg)
    defaults = asdict(ClosedLoopConfig())
    for name in LATER_FIELDS:   # added later: at their defaults they keep the keys of earlier caches
        if fields_[name] == defaults[name]:
            del fields_[name]
    key = hashlib.sha256((json.dumps(fields_, sort_keys=True, default=list) + GENERATOR_VERSION + pol)
                         .encode()).hexdigest()[:20]
    root = Path(cache_dir) if cache_dir is not None else window_cache_dir()
    path = root / f"closed_loop_{key}.npz"
    if path.is_file():
        with np.load(path) as z:
            if log:
                log(f"closed-loop windows from cache {path}")
            return WindowSet(z["x"], z["y"], z["curve"])
    ws = build_closed_loop_windows(cfg, log=log, policy=policy, policy_share=policy_share, policy_fmu=policy_fmu,
                                   surfaces=surfaces)
    root.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=root, suffix=".npz")
    os.close(fd)
    np.savez(tmp, x=ws.x, y=ws.y, curve=ws.curve)
    os.replace(tmp, path)
    return ws


def on_policy_window_set(cfg: dict[str, Any], i: int, policy: str | Path, log: Callable[[str], None] = print,
                         cache_dir: str | Path | None = None) -> WindowSet:
    """The on-policy windows of policy ``i`` (the ``policy`` model): ``dagger.runs`` closed-loop runs,
    ``dagger.share`` of them with the set-point from that policy in the loop, seed ``dagger.seed + i`` (so
    adding a policy to the list keeps the earlier windows and their cache), horizon ``dagger.t_max`` (one
    number or one per policy; default the closed-loop runs' ``t_max``). With a training domain
    (``cfg["domain_source"]``) and no ``[domain]`` table the runs are on the domain's plants; with a
    ``[domain]`` table they stay on the config's own and ``domain.policy_runs`` runs on the domain's plants
    are added."""
    dg = cfg["dagger"]
    tm = dg.get("t_max")
    tm = (tm[i] if isinstance(tm, list) else tm) if tm is not None else cfg["closed_loop"].t_max
    cl = replace(cfg["closed_loop"], seed=dg["seed"] + i, runs=dg["runs"], t_max=float(tm))
    td, table = cfg.get("domain_source"), cfg.get("domain")
    parts = []
    if td is None or table is not None:
        parts.append(cached_closed_loop_windows(cl, log, policy=policy, policy_share=dg["share"], cache_dir=cache_dir,
                                                policy_fmu=dg.get("policy_fmu")))
    if td is not None and (table is None or table["policy_runs"] > 0):
        d_cl = td.closed_loop(cl if table is None else replace(cl, runs=table["policy_runs"]))
        parts.append(cached_closed_loop_windows(d_cl, log, policy=policy, policy_share=dg["share"],
                                                cache_dir=cache_dir, surfaces=td.sampler,
                                                policy_fmu=dg.get("policy_fmu")))
    ws = parts[0] if len(parts) == 1 else WindowSet.concat(parts, 2 * cl.window)
    log(f"on-policy windows (policy {policy}): {len(ws)}")
    return ws
