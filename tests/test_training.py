"""Training: loss goes down, determinism, ONNX export parity with torch, metadata."""

import json

import numpy as np
import onnx
import pytest

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.train

from optislip.estimator.config import config_from_dict  # noqa: E402
from optislip.estimator.dataset import build_dataset  # noqa: E402
from optislip.estimator.mlp import build_mlp  # noqa: E402
from optislip.estimator.onnx_model import OnnxSlipModel, sha256_file  # noqa: E402
from optislip.estimator.train import train_from_config, train_model  # noqa: E402

TINY_TOML = """
[dataset]
points = 200
window = 10
stride = 10
reference_stride = 10
n_diag = 10
n_hyp = 30
[model]
hidden = [16, 16]
[training]
epochs = 6
batch_size = 32
patience = 0
lr = 0.02
"""
TINY = {"dataset": {"points": 200, "window": 10, "stride": 10, "reference_stride": 10, "n_diag": 10, "n_hyp": 30},
        "model": {"hidden": [16, 16]}, "training": {"epochs": 6, "batch_size": 32, "patience": 0, "lr": 0.02}}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    (d / "tiny.toml").write_text(TINY_TOML)
    lines: list[str] = []
    path = train_from_config(d / "tiny.toml", d / "m.onnx", log=lines.append)
    return path, lines


def test_training_reduces_validation_loss():
    cfg = config_from_dict(TINY)
    data = build_dataset(cfg)
    torch.manual_seed(cfg["training"]["seed"])
    untrained = build_mlp(10, [16, 16], "relu")
    xv = torch.from_numpy(data.splits["validation"].x)
    yv = torch.from_numpy(data.splits["validation"].y).reshape(-1, 1)
    with torch.no_grad():
        before = float(((untrained(xv) - yv) ** 2).mean())
    net, info = train_model(data, cfg, log=lambda s: None)
    with torch.no_grad():
        after = float(((net(xv) - yv) ** 2).mean())
    assert after < 0.5 * before
    assert info["history"][-1]["train_mse"] < info["history"][0]["train_mse"]
    assert info["epochs_run"] == 6 and len(info["history"]) == 6


def test_same_seed_same_weights_other_seed_differs():
    cfg = config_from_dict(TINY)
    data = build_dataset(cfg)
    nets = [train_model(data, c, log=lambda s: None)[0]
            for c in (cfg, cfg, config_from_dict({**TINY, "training": {**TINY["training"], "seed": 5}}))]
    sd = [n.state_dict() for n in nets]
    assert all(torch.equal(sd[0][k], sd[1][k]) for k in sd[0])
    assert not all(torch.equal(sd[0][k], sd[2][k]) for k in sd[0])


def test_early_stopping_stops():
    cfg = config_from_dict({**TINY, "training": {**TINY["training"], "epochs": 40, "patience": 1, "lr": 0.5,
                                                 "momentum": 0.0}})
    lines: list[str] = []
    _, info = train_model(build_dataset(cfg), cfg, log=lines.append)
    assert info["epochs_run"] < 40 and any("early stop" in s for s in lines)
    assert info["best_epoch"] == min(range(len(info["history"])),
                                     key=lambda i: info["history"][i]["validation_mse"]) + 1


def test_onnx_parity_and_dynamic_batch(trained):
    path, _ = trained
    cfg = config_from_dict(TINY)
    data = build_dataset(cfg)
    net, _ = train_model(data, cfg, log=lambda s: None)   # same seed: the same network as in the file
    x = data.splits["validation"].x
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy().reshape(-1)
    model = OnnxSlipModel(path)
    got = model.predict(x)
    assert np.max(np.abs(got - ref)) <= 1e-5
    for n in (1, 7):
        assert model.predict(x[:n]).shape == (n,)
    m = onnx.load(str(path))
    assert m.graph.input[0].name == "x" and m.graph.output[0].name == "slip_opt"
    assert m.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "N"
    assert m.graph.input[0].type.tensor_type.shape.dim[1].dim_value == 20


def test_metadata_beside_model(trained):
    path, lines = trained
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["onnx_sha256"] == sha256_file(path)
    assert path.stat().st_mode & 0o044 == 0o044          # readable by others (package data)
    assert not list(path.parent.glob("*.tmp")) and sorted(p.suffix for p in path.parent.iterdir()) == [".json", ".onnx", ".toml"]
    assert meta["input"]["window_pairs"] == 10 and meta["input"]["order"] == ["lambda", "mu"]
    assert meta["input"]["shape"] == ["N", 20] and meta["output"]["name"] == "slip_opt"
    assert meta["onnx_parity"]["max_abs_diff"] <= 1e-5
    assert meta["config"]["model"]["hidden"] == [16, 16] and meta["dataset_seed"] == 2020
    for k in ("torch", "onnx", "onnxruntime", "numpy", "python"):
        assert k in meta["versions"]
    lam_lo, lam_hi = meta["training_input_ranges"]["lambda"]
    mu_lo, mu_hi = meta["training_input_ranges"]["mu"]
    assert 0.0 <= lam_lo < lam_hi <= 1.0 and mu_lo < 0.1 < mu_hi
    assert set(meta["metrics"]["rmse"]) == {"train", "validation", "test", "reference"}
    assert sum(1 for s in lines if s.startswith("epoch")) == 6     # progress per epoch
    assert any("onnx parity" in s for s in lines)


def test_bad_output_path(tmp_path):
    with pytest.raises(ValueError, match=r"\.onnx"):
        train_from_config(None, tmp_path / "model.pt", log=lambda s: None)


def test_lr_schedules():
    for schedule in ("constant", "cosine"):
        cfg = config_from_dict({**TINY, "training": {**TINY["training"], "epochs": 4, "lr_schedule": schedule}})
        _, info = train_model(build_dataset(cfg), cfg, log=lambda s: None)
        lrs = [h["lr"] for h in info["history"]]
        if schedule == "constant":
            assert lrs == [0.02] * 4
        else:
            expected = [0.01 * (1 + np.cos(np.pi * e / 4)) for e in range(4)]  # 0.02 -> 0 over 4 epochs
            np.testing.assert_allclose(lrs, expected, rtol=1e-9)
