"""The window-slope front-end (estimator/features.py): what it computes, and its ONNX graph against torch."""

from __future__ import annotations

import numpy as np
import pytest

from optislip.estimator.features import SLOPE_EPS, feature_constants, window_slope

P = 50


def windows(lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
    x = np.empty((lam.shape[0], 2 * P), np.float32)
    x[:, 0::2], x[:, 1::2] = lam, mu
    return x


def front_end_float32(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The graph's slope and denominator, computed with its constant matrices in float32."""
    c = feature_constants(P)
    d = x.astype(np.float32) @ c["A1"]
    dl, dm = d @ c["A2l"], d @ c["A2m"]
    den = (dl * dl) @ c["ones"]
    return ((dl * dm) @ c["ones"] / (den + c["eps"])).ravel(), den.ravel()


def random_slope_model(path, hidden: list[int], seed: int, metadata: dict | None = None):
    """A slope-feature net with random weights and its ONNX file at ``path``: (net, path)."""
    import onnx
    import torch

    from optislip.estimator.features import build_slope_net, slope_net_onnx

    torch.manual_seed(seed)
    mean = np.tile(np.array([0.15, 0.6], np.float32), P)
    std = np.tile(np.array([0.2, 0.3], np.float32), P)
    net = build_slope_net(P, hidden, "relu", mean, std).eval()
    onnx.save(slope_net_onnx(net, P, "relu", metadata=metadata), str(path))
    return net, path


def test_slope_of_windows_on_a_line_is_the_line_slope_even_for_tiny_slip_moves():
    rng = np.random.default_rng(3)
    slope = rng.uniform(-0.05, 0.4, 200)
    spread = 10.0 ** rng.uniform(-4, -2, 200)        # slip moving by 1e-4 .. 1e-2 across the window
    lam = 0.13 + spread[:, None] * np.cumsum(rng.standard_normal((200, P)), axis=1) / np.sqrt(P)
    mu = 0.8 + slope[:, None] * (lam - 0.13)
    s64, den = window_slope(windows(lam, mu))
    s32, den32 = front_end_float32(windows(lam, mu))
    ok = den > 1e3 * SLOPE_EPS
    assert ok.sum() > 150
    np.testing.assert_allclose(s64[ok], slope[ok], atol=2e-3 * np.abs(slope[ok]).max())
    np.testing.assert_allclose(s32[ok], s64[ok], atol=2e-3 * np.abs(slope[ok]).max())


def test_constant_window_gives_zero_slope_and_zero_excitation():
    x = windows(np.full((3, P), 1.0), np.full((3, P), 1.173))
    s, den = front_end_float32(x)
    assert np.all(s == 0.0) and np.all(den == 0.0)


def test_differences_to_the_newest_pair_are_exact_in_float32():
    """The first MatMul only subtracts two numbers (the rest are exact zeros): no rounding of 0.1-sized slips."""
    rng = np.random.default_rng(5)
    lam = (0.1 + 1e-6 * rng.standard_normal((10, P))).astype(np.float32)
    mu = (0.5 + 1e-6 * rng.standard_normal((10, P))).astype(np.float32)
    d = windows(lam, mu) @ feature_constants(P)["A1"]
    np.testing.assert_array_equal(d[:, :P], lam - lam[:, -1:])
    np.testing.assert_array_equal(d[:, P:], mu - mu[:, -1:])


def test_onnx_graph_equals_the_torch_module(tmp_path):
    torch = pytest.importorskip("torch")
    import onnx

    from optislip.estimator.onnx_model import OnnxSlipModel

    net, path = random_slope_model(tmp_path / "slope.onnx", [48, 24], seed=0, metadata={"min_window_pairs": "10"})
    model = OnnxSlipModel(path)
    rng = np.random.default_rng(1)
    lam = 0.13 + np.cumsum(rng.normal(0, 1e-5, (500, P)), axis=1)
    cases = [rng.uniform(0, 1, (500, 2 * P)).astype(np.float32), windows(lam, 0.8 + 0.02 * (lam - 0.13)),
             windows(np.full((4, P), 1.0), np.full((4, P), 0.8))]
    for x in cases:
        with torch.no_grad():
            ref = net(torch.from_numpy(x)).numpy().ravel()
        assert np.abs(model.predict(x) - ref).max() <= 1e-5
    assert {p.key: p.value for p in onnx.load(str(path)).metadata_props}["min_window_pairs"] == "10"


def test_config_names_an_unknown_front_end(tmp_path):
    from optislip.estimator.improved import load_improved_config

    cfg = tmp_path / "bad.toml"
    cfg.write_text('[model]\nfeatures = "curvature"\n')
    with pytest.raises(ValueError, match=r"model.features = 'curvature': expected 'none' or 'slope'"):
        load_improved_config(cfg)


def test_warm_start_reproduces_the_starting_mlp_exactly(tmp_path):
    """training.init: the slope net starts as the given plain MLP (front-end weights zero)."""
    torch = pytest.importorskip("torch")
    import onnx

    from optislip.estimator.features import build_slope_net
    from optislip.estimator.improved import _warm_start
    from optislip.estimator.mlp import normalised_mlp_onnx, read_normalised_mlp
    from optislip.estimator.onnx_model import OnnxSlipModel

    rng = np.random.default_rng(4)
    shapes = [(32, 2 * P), (16, 32), (1, 16)]
    ws = [rng.normal(scale=1 / np.sqrt(s[1]), size=s).astype(np.float32) for s in shapes]
    bs = [rng.normal(scale=0.1, size=s[0]).astype(np.float32) for s in shapes]
    mean = np.tile(np.array([0.2, 0.5], np.float32), P)
    std = np.tile(np.array([0.25, 0.35], np.float32), P)
    path = tmp_path / "start.onnx"
    onnx.save(normalised_mlp_onnx(ws, bs, "relu", P, mean, std), str(path))
    init = read_normalised_mlp(path)
    net = build_slope_net(P, [32, 16], "relu", init[2], init[3]).eval()
    _warm_start(net, init, {"hidden": [32, 16], "activation": "relu"}, True, str(path))
    x = rng.uniform(0, 1, (300, 2 * P)).astype(np.float32)
    with torch.no_grad():
        got = net(torch.from_numpy(x)).numpy().ravel()
    assert np.abs(got - OnnxSlipModel(path).predict(x)).max() <= 1e-5
    with pytest.raises(ValueError, match=r"hidden \[32, 16\] / relu differ"):
        _warm_start(net, init, {"hidden": [64, 16], "activation": "relu"}, True, str(path))


def test_warm_start_from_a_slope_feature_model_continues_it_exactly(tmp_path):
    torch = pytest.importorskip("torch")
    import onnx

    from optislip.estimator.features import build_slope_net, read_slope_net
    from optislip.estimator.improved import _warm_start
    from optislip.estimator.onnx_model import OnnxSlipModel

    _, path = random_slope_model(tmp_path / "start_slope.onnx", [24, 12], seed=5)
    init = read_slope_net(path)
    net = build_slope_net(P, [24, 12], "relu", init["mean"], init["std"]).eval()
    _warm_start(net, init, {"hidden": [24, 12], "activation": "relu"}, True, str(path))
    rng = np.random.default_rng(6)
    lam = 0.1 + np.cumsum(rng.normal(0, 1e-4, (200, P)), axis=1)
    x = windows(lam, 0.7 + 0.1 * (lam - 0.1))
    with torch.no_grad():
        got = net(torch.from_numpy(x)).numpy().ravel()
    assert np.abs(got - OnnxSlipModel(path).predict(x)).max() <= 1e-6
    with pytest.raises(ValueError, match="needs features"):
        _warm_start(net, init, {"hidden": [24, 12], "activation": "relu"}, False, str(path))
    from optislip.estimator.mlp import normalised_mlp_onnx

    plain = tmp_path / "plain.onnx"
    onnx.save(normalised_mlp_onnx([np.zeros((4, 2 * P), np.float32), np.zeros((1, 4), np.float32)],
                                  [np.zeros(4, np.float32), np.zeros(1, np.float32)], "relu", P, init["mean"], init["std"]),
              str(plain))
    assert read_slope_net(plain) is None


@pytest.mark.parametrize("model, message", [
    ('features = "slope"\nslope_eps = 0.0', r"model\.slope_eps = 0\.0: expected a finite number > 0"),
    ('features = "slope"\nslope_eps = "tiny"', r"model\.slope_eps = 'tiny': expected a finite number > 0"),
    ('features = "slope"\nexcitation_scales = []', r"model\.excitation_scales = \[\]: expected a list of numbers > 0"),
    ('features = "slope"\nexcitation_scales = [1e-3, -1e-5]',
     r"model\.excitation_scales = \[0\.001, -1e-05\]: expected a list of numbers > 0"),
    ('slope_eps = 1e-20', r"model\.slope_eps: only for features = \"slope\""),
])
def test_config_front_end_constants_are_checked(tmp_path, model, message):
    from optislip.estimator.improved import load_improved_config

    cfg = tmp_path / "bad.toml"
    cfg.write_text(f"[model]\n{model}\n")
    with pytest.raises(ValueError, match=message):
        load_improved_config(cfg)


def test_front_end_constants_reach_the_onnx_graph_and_the_torch_module(tmp_path):
    """A model trained with other front-end constants (slope_v1 of the default recipe) keeps them: the torch
    module and its ONNX graph compute the same features with them."""
    torch = pytest.importorskip("torch")
    import onnx
    from onnx import numpy_helper

    from optislip.estimator.features import build_slope_net, slope_net_onnx

    P, scales = 10, [1e-1, 1e-3, 1e-5, 1e-7, 1e-9, 1e-11]
    torch.manual_seed(0)
    net = build_slope_net(P, [8], "relu", np.zeros(2 * P), np.ones(2 * P), eps=1e-20, excitation_scales=scales)
    path = tmp_path / "m.onnx"
    onnx.save(slope_net_onnx(net, P, "relu"), str(path))
    init = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}
    assert init["eps"].item() == np.float32(1e-20)
    assert np.array_equal(init["ke"], (1.0 / np.array(scales, np.float32)).reshape(1, -1))
    assert net.first_excite.weight.shape == (8, len(scales))
    # a creeping window (slips moving by 1e-7): the floor 1e-20 still trusts its slope, 1e-10 would not
    lam = 0.1 + 1e-7 * np.arange(P)
    x = np.stack([lam, 0.5 + 0.2 * (lam - 0.1)], axis=1).reshape(1, -1).astype(np.float32)
    from optislip.estimator.onnx_model import OnnxSlipModel

    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy().ravel()
        fs, _ = net.features(torch.from_numpy(x))
    assert abs(OnnxSlipModel(path).predict(x)[0] - ref[0]) <= 1e-5
    assert float(fs[0, -1]) > 0.01   # tanh(slope / 10): slope ~ 0.2 is seen
