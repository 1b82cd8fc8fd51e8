"""The mean of several MLP estimators as ONE MLP, for the estimator FMU (its operators only)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from .mlp import read_normalised_mlp
from .onnx_model import mlp_to_onnx, sha256_file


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


def main(argv: list[str] | None = None) -> int:
    """``python -m optislip.estimator.ensemble MODEL.onnx ... --out X.onnx``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m optislip.estimator.ensemble", description=__doc__)
    p.add_argument("models", nargs="+")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    print(f"wrote {ensemble_onnx(a.models, a.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
