"""Dataset: LHS stratification, window labels and layout, split by curve, determinism, strict config."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from optislip.estimator.config import ConfigError, config_from_dict, load_config
from optislip.estimator.dataset import KIND_DIAGONAL, SPLITS, build_dataset, cube_bounds, latin_hypercube, windows_from_sequence
from optislip.common.friction import REFERENCE_ROADS, SURFACES, burckhardt_mu, burckhardt_peak

SMALL = {"dataset": {"points": 300, "window": 12, "stride": 7, "reference_stride": 5, "n_diag": 12, "n_hyp": 40}}


@pytest.fixture(scope="module")
def small():
    return build_dataset(config_from_dict(SMALL))


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 200), d=st.integers(1, 5), seed=st.integers(0, 2**32 - 1))
def test_lhs_one_sample_per_stratum(n, d, seed):
    x = latin_hypercube(n, d, np.random.default_rng(seed))
    assert x.shape == (n, d) and np.all((x >= 0) & (x < 1))
    for j in range(d):
        assert sorted(np.floor(x[:, j] * n).astype(int)) == list(range(n))


def test_lhs_is_random_not_a_lattice():
    a = latin_hypercube(50, 3, np.random.default_rng(1))
    b = latin_hypercube(50, 3, np.random.default_rng(2))
    assert not np.allclose(a, b)
    # positions inside the strata are spread, not all at the centre
    frac = a * 50 - np.floor(a * 50)
    assert frac.std() > 0.2


def test_windows_layout_and_labels(small):
    ds = small
    P, stride = 12, 7
    lam_grid = ds.lam_grid
    starts = np.arange(0, 300 - P + 1, stride)
    for split in SPLITS:
        ws = ds.splits[split]
        # every window is labelled with the closed-form lambda* of its own curve
        c = ds.curves[ws.curve]
        np.testing.assert_allclose(ws.y, burckhardt_peak(c[:, 0], c[:, 1], c[:, 2])[0].astype(np.float32))
        for cid in np.unique(ws.curve)[:5]:
            sel = np.flatnonzero(ws.curve == cid)
            assert sel.size == starts.size
            for w, s in zip(sel, starts):
                np.testing.assert_array_equal(ws.x[w, 0::2], lam_grid[s:s + P].astype(np.float32))
            # mu entries = the clean curve + noise of the configured size
            noise = ws.x[sel, 1::2] - burckhardt_mu(ws.x[sel, 0::2], *ds.curves[cid])
            assert 0.002 < noise.std() < 0.008


def test_windows_from_sequence_interleaves():
    ws = windows_from_sequence(np.arange(10.0), 100 + np.arange(10.0), 0.25, window=3, stride=4, curve=7)
    np.testing.assert_array_equal(ws.x, [[0, 100, 1, 101, 2, 102], [4, 104, 5, 105, 6, 106]])
    assert ws.y.tolist() == [0.25, 0.25] and ws.curve.tolist() == [7, 7]
    assert len(windows_from_sequence(np.arange(2.0), np.arange(2.0), 0.1, 3, 1)) == 0


def test_split_by_curve_and_reference_never_in_training(small):
    ds = small
    seen = [set(np.unique(ds.splits[s].curve)) for s in SPLITS]
    assert all(seen) and not (seen[0] & seen[1]) and not (seen[0] & seen[2]) and not (seen[1] & seen[2])
    assert set().union(*seen) == set(range(ds.curves.shape[0]))
    ref = np.array([SURFACES[n].params[:3] for n in REFERENCE_ROADS])
    # no generated curve is a reference road, and no training window equals a reference window
    assert np.min(np.abs(ds.curves[:, None, :] - ref[None, :, :]).sum(axis=2)) > 1e-6
    train, refw = ds.splits["train"].x, ds.splits["reference"].x
    dist = np.min(np.abs(train[:, None, 1::2] - refw[None, ::10, 1::2]).max(axis=2))
    assert dist > 0
    assert set(ds.splits["reference"].curve) == {0, 1, 2}
    np.testing.assert_allclose(sorted(set(ds.splits["reference"].y)),
                               sorted(np.float32(SURFACES[n].peak()[0]) for n in REFERENCE_ROADS))


def test_diagonal_runs_snow_to_dry_corner(small):
    lo, hi = cube_bounds(small.config)
    diag = small.curves[small.curve_kind == KIND_DIAGONAL]
    # on the segment from (lo, hi, lo) to (hi, lo, hi): the same fraction t on every axis
    t = (diag - np.array([lo[0], hi[1], lo[2]])) / (np.array([hi[0], lo[1], hi[2]]) - np.array([lo[0], hi[1], lo[2]]))
    np.testing.assert_allclose(t, np.repeat(t[:, :1], 3, axis=1), atol=1e-12)


def test_same_seed_bit_identical_other_seed_differs():
    a = build_dataset(config_from_dict(SMALL))
    b = build_dataset(config_from_dict(SMALL))
    c = build_dataset(config_from_dict({"dataset": {**SMALL["dataset"], "seed": 7}}))
    for s in (*SPLITS, "reference"):
        assert a.splits[s].x.tobytes() == b.splits[s].x.tobytes()
        assert a.splits[s].y.tobytes() == b.splits[s].y.tobytes()
    assert a.splits["train"].x.shape != c.splits["train"].x.shape or not np.array_equal(a.splits["train"].x,
                                                                                          c.splits["train"].x)


def test_filter_drops_implausible_curves():
    ds = build_dataset(config_from_dict(SMALL))
    assert np.all(burckhardt_mu(1.0, ds.curves[:, 0], ds.curves[:, 1], ds.curves[:, 2]) > 0.0)
    keep_all = build_dataset(config_from_dict({"dataset": {**SMALL["dataset"], "filter": {"min_mu_at_1": float("-inf")}}}))
    assert keep_all.n_rejected == 0 and ds.n_rejected > 0
    assert keep_all.curves.shape[0] == 52 == ds.curves.shape[0] + ds.n_rejected
    # filtering only drops curves: the kept ones are the same draws
    assert {tuple(c) for c in ds.curves} <= {tuple(c) for c in keep_all.curves}


def test_paper_config_values_and_cube_covers_reference_roads():
    cfg = load_config(None)
    ds, model, tr = cfg["dataset"], cfg["model"], cfg["training"]
    assert (ds["window"], ds["noise_std"], ds["points"]) == (50, 0.005, 1000)
    assert (model["hidden"], model["activation"]) == ([250, 250], "relu")
    assert (tr["optimizer"], tr["lr"], tr["loss"]) == ("sgd", 0.01, "mse")
    lo, hi = cube_bounds(cfg)
    for n in REFERENCE_ROADS:
        p = np.array(SURFACES[n].params[:3])
        assert np.all((lo <= p) & (p <= hi)), n


def test_bad_config_lists_every_problem(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[dataset]\nwindow = 0\nnoise_std = -0.1\nwindoww = 3\n[dataset.cube]\nc1 = [1.0, 0.5]\n"
                    "[training]\nlr = 0.0\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    for needle in ("dataset.window = 0", "dataset.noise_std = -0.1", "dataset.windoww: unknown key",
                   "dataset.cube.c1 = [1.0, 0.5]", "empty", "training.lr = 0.0", str(path)):
        assert needle in msg, needle
    wrong_types = tmp_path / "types.toml"
    wrong_types.write_text("dataset = 3\n[model]\nhidden = [0]\n")
    with pytest.raises(ConfigError, match=r"(?s)dataset: expected a table, got 3.*model.hidden = \[0\]"):
        load_config(wrong_types)
    with pytest.raises(ConfigError, match="at least one generated curve"):
        config_from_dict({"dataset": {"n_diag": 0, "n_hyp": 0}})
    with pytest.raises(ConfigError, match="not valid TOML"):
        bad = tmp_path / "garbage.toml"
        bad.write_text("[dataset\n")
        load_config(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="dataset.window = 400"):
        config_from_dict({"dataset": {"points": 300, "window": 400}})
