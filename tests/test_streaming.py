"""Streaming MLP estimator on onnxruntime: window filling, sliding, fallback, clipping, FMU-exact driving."""

import numpy as np
import onnx
import pytest

from optislip.estimator.inversion import STATUS_ESTIMATING, STATUS_FILLING, STATUS_INPUT_NOT_USABLE
from optislip.common.friction import SURFACES
from optislip.estimator.onnx_model import mlp_to_onnx
from optislip.estimator.reference import simulate_reference
from optislip.estimator.streaming import MLPEstimator

P = 5


def _model(path, window=P, seed=0, out_bias=0.0):
    rng = np.random.default_rng(seed)
    ws = [rng.normal(0, 0.3, (6, 2 * window)).astype(np.float32), rng.normal(0, 0.3, (1, 6)).astype(np.float32)]
    bs = [rng.normal(0, 0.1, 6).astype(np.float32), np.array([0.15 + out_bias], np.float32)]
    onnx.save(mlp_to_onnx(ws, bs, "relu", window), str(path))
    return ws, bs


def _forward(ws, bs, pairs):
    """Independent NumPy forward pass of the interleaved window (oldest pair first)."""
    x = np.asarray(pairs, dtype=np.float32).reshape(1, -1).astype(np.float64)
    h = np.maximum(x @ ws[0].T.astype(np.float64) + bs[0], 0.0)
    return float((h @ ws[1].T.astype(np.float64) + bs[1])[0, 0])


def test_window_fills_then_slides(tmp_path):
    ws, bs = _model(tmp_path / "m.onnx")
    est = MLPEstimator(tmp_path / "m.onnx", fallback_slip_opt=0.11, slip_opt_min=0.0, slip_opt_max=1.0, output_tau=0.0)
    rng = np.random.default_rng(1)
    pairs = [(float(a), float(b)) for a, b in zip(rng.uniform(0, 0.3, 12), rng.uniform(0, 1.2, 12))]
    for i, (lam, mu) in enumerate(pairs):
        out = est.push_pair(lam, mu)
        assert est.window_fill == min(i + 1, P)
        assert est.window_full == (i + 1 >= P)
        if i + 1 < P:
            assert out == 0.11
        else:
            assert abs(out - _forward(ws, bs, pairs[i + 1 - P:i + 1])) < 1e-5
        assert est.slip_meas == lam and est.mu_meas == mu
    est.reset()
    assert est.window_fill == 0 and est.slip_opt_hat == 0.11


def test_output_clipped_and_bad_pair(tmp_path):
    _model(tmp_path / "hi.onnx", out_bias=5.0)
    est = MLPEstimator(tmp_path / "hi.onnx", slip_opt_min=0.02, slip_opt_max=0.4)
    for _ in range(P):
        est.push_pair(0.1, 0.5)
    assert est.slip_opt_hat == 0.4
    with pytest.raises(ValueError, match="finite"):
        est.push_pair(float("nan"), 0.5)
    with pytest.raises(ValueError, match="slip_opt_min"):
        MLPEstimator(tmp_path / "hi.onnx", slip_opt_min=0.5, slip_opt_max=0.4)


def test_invalid_sample_gives_fallback_and_recovers(tmp_path):
    _model(tmp_path / "m.onnx")
    est = MLPEstimator(tmp_path / "m.onnx", min_speed=0.0)
    for k in range(P + 1):
        est.push(k * 1e-3, 20.0, 60.0 - 0.01 * k, 3000.0)
    assert est.window_full and est.valid
    good = est.slip_opt_hat
    est.push((P + 1) * 1e-3, float("nan"), 60.0, 3000.0)
    assert not est.valid and est.slip_opt_hat == est.fallback_slip_opt
    est.push((P + 2) * 1e-3, 20.0, 59.9, 3000.0)   # first sample after a restart: no pair yet, valid held (FMU)
    assert not est.valid and est.slip_opt_hat == est.fallback_slip_opt and est.status == STATUS_INPUT_NOT_USABLE
    est.push((P + 3) * 1e-3, 20.0, 59.89, 3000.0)
    assert est.window_full and est.slip_opt_hat != est.fallback_slip_opt and np.isfinite(good)
    assert est.valid and est.status == STATUS_ESTIMATING


def test_fmu_exact_driving_equals_push_loop(tmp_path):
    _model(tmp_path / "m.onnx")
    o = simulate_reference(SURFACES["wet_asphalt"], controller="none", brake_request=3000.0, v0=20.0, t_max=0.05)
    a = MLPEstimator(tmp_path / "m.onnx", hold_slip_spread=0.0)
    out = a.run_signals(o["t"], o["v"], o["omega"], o["brake_torque"])
    b = MLPEstimator(tmp_path / "m.onnx", hold_slip_spread=0.0)
    manual = [b.push(o["t"][0], o["v"][0], o["omega"][0], 0.0)]
    for k in range(1, len(o["t"])):
        manual.append(b.push(o["t"][k], o["v"][k], o["omega"][k], o["brake_torque"][k - 1]))
    np.testing.assert_array_equal(out["slip_opt_hat"], manual)
    assert out["window_fill"][0] == 0 and out["window_fill"][P] == P and out["window_fill"].dtype == np.int32
    # valid as the FMU: false while the window fills (status 1), then true (status 0)
    m = a.model.min_window_pairs  # the k-th point holds k pairs
    assert not out["valid"][:m].any() and np.all(out["status"][:m] == STATUS_FILLING)
    assert np.all(out["valid"][m:]) and np.all(out["status"][m:] == STATUS_ESTIMATING)
    np.testing.assert_allclose(out["slip_meas"], o["slip"], atol=1e-12)


def test_speed_floor_holds_outputs(tmp_path):
    _model(tmp_path / "m.onnx")
    est = MLPEstimator(tmp_path / "m.onnx", min_speed=3.0)
    for k in range(P + 1):
        est.push(k * 1e-3, 10.0, 30.0 - 0.01 * k, 2000.0)
    held = (est.slip_opt_hat, est.slip_meas, est.mu_meas, est.window_fill)
    est.push(0.1, 2.0, 6.0, 2000.0)
    assert (est.slip_opt_hat, est.slip_meas, est.mu_meas, est.window_fill) == held


def test_odd_width_model_rejected(tmp_path):
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("ReduceSum", ["x"], ["slip_opt"], keepdims=1)], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 7])],
                          [helper.make_tensor_value_info("slip_opt", TensorProto.FLOAT, ["N", 1])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 8
    onnx.save(m, str(tmp_path / "odd.onnx"))
    with pytest.raises(ValueError, match="odd input width 7"):
        MLPEstimator(tmp_path / "odd.onnx")
