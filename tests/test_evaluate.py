"""Evaluation: Table I against an independent NumPy forward pass, the plots, the width check."""

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from optislip.estimator.config import config_from_dict
from optislip.estimator.dataset import build_dataset
from optislip.estimator.evaluate import evaluate_model
from optislip.estimator.onnx_model import mlp_to_onnx
from optislip.estimator.paper import TABLE1

TINY_TOML = """
[dataset]
points = 200
window = 10
stride = 10
reference_stride = 10
n_diag = 10
n_hyp = 30
"""
TINY = {"dataset": {"points": 200, "window": 10, "stride": 10, "reference_stride": 10, "n_diag": 10, "n_hyp": 30}}


def _random_model(path, window, seed=0, hidden=(8,)):
    rng = np.random.default_rng(seed)
    sizes = [2 * window, *hidden, 1]
    ws = [rng.normal(0, 0.3, (o, i)).astype(np.float32) for i, o in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.1, o).astype(np.float32) for o in sizes[1:]]
    onnx.save(mlp_to_onnx(ws, bs, "relu", window), str(path))
    return ws, bs


def _numpy_forward(path, x):
    """Independent of onnxruntime: the Gemm/Relu chain of the file in NumPy (float64)."""
    m = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in m.graph.initializer}
    h = x.astype(np.float64)
    n = sum(1 for node in m.graph.node if node.op_type == "Gemm")
    for i in range(n):
        h = h @ init[f"W{i}"].T + init[f"b{i}"]
        if i < n - 1:
            h = np.maximum(h, 0.0)
    return h.reshape(-1)


def test_table1_matches_independent_rmse(tmp_path):
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(TINY_TOML)
    model = tmp_path / "rand.onnx"
    _random_model(model, 10)
    lines: list[str] = []
    res = evaluate_model(model, cfg_path, tmp_path / "out", log=lines.append)
    data = build_dataset(config_from_dict(TINY))
    for split in ("train", "validation", "test", "reference"):
        ws = data.splits[split]
        expected = np.sqrt(np.mean((_numpy_forward(model, ws.x) - ws.y.astype(np.float64)) ** 2))
        assert abs(res["rmse"][split] - expected) < 1e-6, split
    table = (tmp_path / "out" / "table1.md").read_text()
    for v in TABLE1.values():
        assert f"{v:.4f}" in table
    assert f"{res['rmse']['test']:.4f}" in table and "snow" in table
    assert any("Paper (Table I)" in s for s in lines)
    for name in ("friction_curves.png", "reference_predictions.png"):
        assert (tmp_path / "out" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_recorded_config_is_used_without_config_path(tmp_path):
    # a model trained elsewhere carries its config in the metadata JSON; evaluate uses it
    import json

    model = tmp_path / "rand.onnx"
    _random_model(model, 10)
    model.with_suffix(".json").write_text(json.dumps({"config": config_from_dict(TINY)}))
    res = evaluate_model(model, None, tmp_path / "out", log=lambda s: None)
    assert np.isfinite(res["rmse"]["reference"])


def test_wrong_input_width_is_a_clear_error(tmp_path):
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(TINY_TOML)
    model = tmp_path / "p7.onnx"
    _random_model(model, 7)
    with pytest.raises(ValueError, match=r"takes 14 inputs.*P = 10.*20 inputs \(2P\)"):
        evaluate_model(model, cfg_path, tmp_path / "out", log=lambda s: None)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a readable ONNX model"):
        evaluate_model(garbage, cfg_path, tmp_path / "out", log=lambda s: None)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate_model(tmp_path / "missing.onnx", cfg_path, tmp_path / "out", log=lambda s: None)
