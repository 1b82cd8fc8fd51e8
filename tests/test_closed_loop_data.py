"""Closed-loop training windows (estimator/closed_loop_data.py) and the improved estimator's glue
(estimator/improved.py): inversion parity with the FMU reference, labels, determinism, config errors, the
normalised ONNX graph (exportable, equal to its NumPy forward), and the batched in-loop estimator against the
streaming reference estimator."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from optislip.common.vehicle import Vehicle
from optislip.estimator.closed_loop_data import (ClosedLoopConfig, build_closed_loop_windows, invert_batch, random_runway,
                                        simulate_runs, windows_from_runs)
from optislip.estimator.inversion import invert_signals

pytestmark = pytest.mark.slow  # > 10 s (pytest --durations)

SMALL = ClosedLoopConfig(runs=8, batch=8, t_max=0.6, window=10, dense_span=20, stride=5)


@pytest.fixture(scope="module")
def noisy_runs():
    """Open-loop and SMC runs with strong sensor noise (locked wheels then give omega_meas < 0)."""
    cfg = replace(SMALL, noise_share=1.0, speed_noise_std=(0.05, 0.2), wheel_speed_noise_std=(0.005, 0.05),
                  v0=(4.0, 30.0), open_loop_torque=(1.5, 2.5), open_loop_exact_share=0.0)
    rng = np.random.default_rng(3)
    veh = Vehicle(mass=1200.0, inertia=0.8, radius=0.35)
    return cfg, veh, [simulate_runs(rng, cfg, c, 8, veh) for c in ("none", "smc")]


def test_invert_batch_equals_the_fmu_reference_inversion(noisy_runs):
    cfg, veh, outs = noisy_runs
    logging.disable(logging.WARNING)
    try:
        n_invalid_seen = 0
        for out in outs:
            inv = invert_batch(out["v_meas"], out["omega_meas"], out["brake_torque"], out["n_rows"], vehicle=veh,
                               step=cfg.step, min_speed=cfg.min_speed)
            for b in range(out["v"].shape[1]):
                n = int(out["n_rows"][b])
                ref = invert_signals(out["t"][:n - 1], out["v_meas"][:n - 1, b], out["omega_meas"][:n - 1, b],
                                     out["brake_torque"][:n - 1, b], vehicle=veh, sample_period=cfg.step,
                                     min_speed=cfg.min_speed)
                slow = np.flatnonzero(out["v_meas"][:n - 1, b] < cfg.min_speed)
                t_cut = out["t"][slow[0]] if slow.size else np.inf   # documented: nothing after the first slow sample
                keep = ref["t"] < t_cut - 1e-12
                rows = np.flatnonzero(inv["pair"][:, b])
                np.testing.assert_array_equal(rows, np.round(ref["t"][keep] / cfg.step).astype(int))
                np.testing.assert_allclose(inv["lam"][rows, b], ref["lam"][keep], rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(inv["mu"][rows, b], ref["mu"][keep], rtol=1e-12, atol=1e-12)
                n_invalid_seen += int(np.sum(out["omega_meas"][:n - 1, b] < 0))
        assert n_invalid_seen > 0, "the fixture should exercise invalid samples (restart of the inversion)"
    finally:
        logging.disable(logging.NOTSET)


def test_window_labels_are_the_surface_in_force_at_the_newest_pair(noisy_runs):
    cfg, veh, outs = noisy_runs
    for out in outs:
        ws = windows_from_runs(out, cfg, veh, np.random.default_rng(0))
        assert len(ws) > 0 and ws.x.shape[1] == 2 * cfg.window
        assert np.all(np.isfinite(ws.x))
        inv = invert_batch(out["v_meas"], out["omega_meas"], out["brake_torque"], out["n_rows"], vehicle=veh,
                           step=cfg.step, min_speed=cfg.min_speed)
        for b in np.unique(ws.curve):
            rows = np.flatnonzero(inv["pair"][:, b])
            lam_star = np.array([c.peak()[0] for c in out["runways"][b].curves])
            newest = ws.x[ws.curve == b][:, -2]
            labels = ws.y[ws.curve == b]
            # every window ends on a pair of this run; its label is lambda* of the segment in force there
            for lam_new, y in zip(newest, labels):
                k = rows[np.flatnonzero(np.isclose(inv["lam"][rows, b], lam_new, atol=0, rtol=1e-6))]
                assert k.size >= 1
                segs = out["segment"][k, b]
                assert np.any(np.isclose(lam_star[segs], y, rtol=1e-6))


def test_same_seed_same_windows_and_other_seed_other_windows():
    a = build_closed_loop_windows(SMALL)
    b = build_closed_loop_windows(SMALL)
    c = build_closed_loop_windows(replace(SMALL, seed=SMALL.seed + 1))
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y, b.y)
    assert a.x.shape != c.x.shape or not np.array_equal(a.x, c.x)


def test_runways_respect_the_config():
    cfg = replace(SMALL, max_segments=6, lambda_star_range=(0.05, 0.3), mf_share=0.5)
    rng = np.random.default_rng(11)
    kinds = set()
    for _ in range(60):
        rw = random_runway(rng, cfg)
        assert 1 <= len(rw.curves) <= 6
        assert len({c.model for c in rw.curves}) == 1           # one friction family per runway
        assert np.all((rw.lam_star >= 0.05 - 1e-9) & (rw.lam_star <= 0.3 + 1e-9))
        assert rw.end_kind[-1] == 0
        kinds.update(rw.end_kind[:-1])
        for kind in (1, 2):                                     # ends increase within each kind
            e = [x for k, x in zip(rw.end_kind, rw.end) if k == kind]
            assert e == sorted(e)
    assert kinds == {1, 2}


def test_config_errors_name_every_bad_key():
    with pytest.raises(ValueError) as exc:
        ClosedLoopConfig.from_dict({"runz": 3, "t_max": -1.0, "c1": [2.0, 1.0], "controller_shares": [0.5, 0.5, 0.5]})
    msg = str(exc.value)
    for key in ("runz", "t_max", "c1"):
        assert key in msg
    with pytest.raises(ValueError, match="controller_shares"):
        ClosedLoopConfig.from_dict({"controller_shares": [0.5, 0.5, 0.5]})
    assert ClosedLoopConfig.from_dict({"runs": 5}).runs == 5


def _random_normalised_model(tmp_path, P=6, hidden=(16, 8), seed=0, min_window_pairs=None):
    from optislip.estimator.mlp import normalised_mlp_onnx

    rng = np.random.default_rng(seed)
    widths = [2 * P, *hidden, 1]
    W = [rng.normal(0, 0.3, (widths[i + 1], widths[i])).astype(np.float32) for i in range(len(widths) - 1)]
    b = [rng.normal(0, 0.1, widths[i + 1]).astype(np.float32) for i in range(len(widths) - 1)]
    mean = rng.normal(0.1, 0.05, 2 * P).astype(np.float32)
    std = rng.uniform(0.05, 0.5, 2 * P).astype(np.float32)
    import onnx

    path = tmp_path / "norm.onnx"
    onnx.save(normalised_mlp_onnx(W, b, "relu", P, mean, std, min_window_pairs=min_window_pairs), str(path))
    return path, W, b, mean, std


def test_normalised_onnx_matches_numpy_and_is_exportable(tmp_path):
    import onnx

    from optislip.estimator.codegen import validate_model
    from optislip.estimator.onnx_model import OnnxSlipModel

    path, W, b, mean, std = _random_normalised_model(tmp_path)
    x = np.random.default_rng(1).uniform(0, 1, (500, W[0].shape[1])).astype(np.float32)
    h = (x - mean) / std
    for i in range(len(W)):
        h = h @ W[i].T + b[i]
        if i < len(W) - 1:
            h = np.maximum(h, 0)
    got = OnnxSlipModel(path).predict(x)
    np.testing.assert_allclose(got, h.reshape(-1), rtol=1e-5, atol=1e-5)
    model = onnx.load(str(path))
    assert [n.op_type for n in model.graph.node][:2] == ["Sub", "Div"]
    assert validate_model(model) == []


@pytest.mark.parametrize("min_pairs", [None, 2])
def test_batch_estimator_equals_the_streaming_estimator(tmp_path, min_pairs):
    """The in-loop estimator of the fast check (improved.BatchEstimator) gives the outputs of the streaming
    reference (estimator.streaming.MLPEstimator) on the same signals, also for a model that estimates from
    a partial window (min_window_pairs)."""
    from optislip.estimator.closed_loop_data import BatchEstimator
    from optislip.estimator.streaming import MLPEstimator

    P = 6
    path, *_ = _random_normalised_model(tmp_path, P=P, min_window_pairs=min_pairs)
    cfg = replace(SMALL, window=P, noise_share=0.0, min_mu_at_1_ratio=0.3, v0=(20.0, 40.0))
    veh = Vehicle()
    out = simulate_runs(np.random.default_rng(5), cfg, "smc", 4, veh)
    T = out["v"].shape[0]
    be = BatchEstimator(path, 4, veh, cfg.step)
    batch_hat = np.stack([be.sample(out["v_meas"][k], out["omega_meas"][k],
                                    out["brake_torque"][k - 1] if k else np.zeros(4), np.ones(4, bool))
                          for k in range(T)])
    for b in range(4):
        n = int(out["n_rows"][b]) - 1
        # the batch mirror runs a model's declared low-pass/hold only (none here): so does the reference
        ref = MLPEstimator(path, veh, output_tau=0.0, hold_slip_spread=0.0).run_signals(out["t"][:n], out["v_meas"][:n, b], out["omega_meas"][:n, b],
                                                 out["brake_torque"][:n, b])
        np.testing.assert_allclose(batch_hat[:n, b], ref["slip_opt_hat"], rtol=0, atol=1e-6)
        assert np.any(ref["slip_opt_hat"] != 0.1)   # the model's own output was reached, not only the fallback
        first = int(np.flatnonzero(ref["window_fill"] >= (min_pairs or P))[0])
        assert ref["window_fill"][first] == (min_pairs or P) and ref["slip_opt_hat"][first] != 0.1


def test_partial_onset_windows_are_padded_with_the_oldest_pair(noisy_runs):
    """min_window_pairs = k adds, per run, the windows of its first k .. P-1 pairs, the missing old positions
    holding pair 0 (what the FMU feeds its network), labelled like any window; full windows are unchanged."""
    cfg, veh, outs = noisy_runs
    k = 3
    P = cfg.window
    part = replace(cfg, min_window_pairs=k)
    full = windows_from_runs(outs[1], cfg, veh, np.random.default_rng(0))
    with_partial = windows_from_runs(outs[1], part, veh, np.random.default_rng(0))
    runs = np.unique(full.curve)
    assert len(with_partial) == len(full) + (P - k) * runs.size
    for c in runs:
        mine = with_partial.x[with_partial.curve == c]
        onset = mine[: P - k].reshape(P - k, P, 2)
        first_full = mine[P - k].reshape(P, 2)
        for j, w in enumerate(onset):     # j + k pairs: pairs 0 .. j+k-1 at the end, pair 0 repeated before
            n_real = j + k
            np.testing.assert_array_equal(w[P - n_real:], first_full[:n_real])
            np.testing.assert_array_equal(w[:P - n_real], np.repeat(first_full[:1], P - n_real, axis=0))
        np.testing.assert_array_equal(mine[P - k:], full.x[full.curve == c])


def test_min_window_pairs_must_fit_the_window():
    with pytest.raises(ValueError, match="min_window_pairs = 60 exceeds window = 50"):
        ClosedLoopConfig.from_dict({"min_window_pairs": 60})
    assert ClosedLoopConfig.from_dict({"min_window_pairs": 0}).first_estimate_pairs == 50
    assert ClosedLoopConfig.from_dict({"min_window_pairs": 10}).first_estimate_pairs == 10


def test_on_policy_runs_use_the_estimator_in_the_loop(tmp_path):
    """With a policy model, the chosen runs take their set-point from the batched estimator FMU (the mirrored
    controller torque is checked against the simulator inside simulate_runs); the other runs are unchanged."""
    P = 6
    path, *_ = _random_normalised_model(tmp_path, P=P)
    cfg = replace(SMALL, window=P, noise_share=0.0, v0=(20.0, 40.0))
    veh = Vehicle()
    plain = simulate_runs(np.random.default_rng(9), cfg, "pi", 6, veh)
    mixed = simulate_runs(np.random.default_rng(9), cfg, "pi", 6, veh, policy=path, policy_share=0.5,
                          policy_rng=np.random.default_rng(1))
    on = mixed["on_policy"]
    assert on.any() and (~on).any()
    np.testing.assert_array_equal(plain["slip_ref"][:, ~on], mixed["slip_ref"][:, ~on])
    assert not np.allclose(plain["slip_ref"][:, on], mixed["slip_ref"][:, on])
    # an on-policy run's set-point is the estimator's output: fallback first, then the model's clipped values
    k = int(np.flatnonzero(on)[0])
    ref = mixed["slip_ref"][:, k]
    assert np.all(ref[:P] == cfg.fallback_slip_opt)   # t = 0 only initialises; P pairs fill the window by row P
    assert np.all((ref >= 0.02) & (ref <= 0.4))


def test_improved_configs_in_the_repository_load():
    from optislip.estimator.config import CONFIG_DIR
    from optislip.estimator.improved import load_improved_config

    names = sorted(p.name for p in CONFIG_DIR.glob("improved*.toml"))
    assert "improved.toml" in names
    for name in names:
        cfg = load_improved_config(CONFIG_DIR / name)
        assert cfg["closed_loop"].window == cfg["paper"]["dataset"]["window"]


def test_improved_config_errors_name_every_bad_key(tmp_path):
    from optislip.estimator.improved import load_improved_config

    bad = tmp_path / "bad.toml"
    bad.write_text('[closed_loop]\nrunz = 3\n[training]\nlr = -1.0\nfoo = 1\ninit = "no/such/start.onnx"\n[model]\nactivation = "gelu"\n'
                   '[dagger]\npolicy = "no/such/model.onnx"\n[extra]\nx = 1\n[fmu]\nmin_speed = "fast"\n')
    with pytest.raises(ValueError) as exc:
        load_improved_config(bad)
    msg = str(exc.value)
    for key in ("runz", "training.lr", "training.foo", "model.activation", "dagger.policy", "extra",
                "fmu.min_speed", "training.init"):
        assert key in msg, key


@pytest.mark.parametrize("t_max, ok", [("8.0", True), ("[3.0, 8.0]", True), ("[3.0]", False), ("-1.0", False),
                                       ("[3.0, true]", False)])
def test_dagger_horizon_is_one_time_or_one_per_policy(tmp_path, t_max, ok):
    from optislip.estimator.improved import load_improved_config

    cfg = tmp_path / "c.toml"
    for name in ("a.onnx", "b.onnx"):
        (tmp_path / name).write_bytes(b"")   # the check is on the horizon: the files only need to exist
    cfg.write_text(f'[dagger]\npolicy = ["a.onnx", "b.onnx"]\nt_max = {t_max}\n')
    if ok:
        assert load_improved_config(cfg)["dagger"]["t_max"] is not None
    else:
        with pytest.raises(ValueError, match=r"dagger\.t_max"):
            load_improved_config(cfg)


def test_numpy_closed_loop_check_runs_the_estimator_in_the_loop(tmp_path):
    """improved.closed_loop_eval: the set-point is the estimator's output (fallback during the fill), the
    mirrored controller torque equals the simulator's (checked inside), the oracle run scores 0 RMSE."""
    from types import SimpleNamespace

    from optislip.common.friction import get_surface
    from optislip.estimator.closed_loop_check import closed_loop_eval

    path, *_ = _random_normalised_model(tmp_path, P=6)

    def scenario(name, surfaces):
        segs = [SimpleNamespace(friction=get_surface(s), until_time=0.3 if i < len(surfaces) - 1 else None,
                                until_distance=None) for i, s in enumerate(surfaces)]
        return SimpleNamespace(name=name, segments=segs, v0=8.0, vehicle=Vehicle(), step=1e-3, stop_speed=1.0,
                               t_max=5.0, brake_torque_request=lambda c: 11000.0 if c != "none" else 3000.0)

    scs = [scenario("D-S", ["dry_asphalt", "snow"]), scenario("W", ["wet_asphalt"])]
    for c in ("pi", "smc"):
        ours = closed_loop_eval(path, scs, c)
        oracle = closed_loop_eval(path, scs, c, oracle=True)
        for r, o in zip(ours, oracle):
            assert np.isfinite(r["stopping_distance_m"]) and r["rmse_slip_opt"] > 0
            assert o["rmse_slip_opt"] == 0.0


def test_self_rounds_are_refused_with_the_recipe_named(tmp_path):
    """DAgger rounds are recipe stages now: "self" in dagger.policy is refused, naming where rounds went."""
    from optislip.estimator.improved import load_improved_config

    cfg = tmp_path / "c.toml"
    cfg.write_text('[dagger]\npolicy = ["self", "self"]\n')
    with pytest.raises(ValueError, match=r"dagger\.policy = 'self': on-policy rounds are the stages of a recipe "
                                         r"now \(estimator/configs/recipes, docs/estimator\.md\)"):
        load_improved_config(cfg)
    cfg.write_text('[dagger]\nruns = 4\n')
    with pytest.raises(ValueError, match=r"dagger\.policy = \[\]: expected an ONNX path or a list of paths"):
        load_improved_config(cfg)
