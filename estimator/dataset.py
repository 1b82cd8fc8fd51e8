"""The synthetic training set of the paper, Section III-A.

Curves: Burckhardt parameter triples drawn from the friction cube B1 x B2 x B3: ``n_diag`` evenly spaced on
the cube diagonal plus ``n_hyp`` by a real Latin hypercube (one sample per stratum per dimension), then an
optional plausibility filter. Each curve is discretised at ``points`` slips on [0, 1], AWGN of standard
deviation ``noise_std`` is added to mu (one noise draw per curve point, so overlapping windows of a curve
share their noise as real measurements would), and sliding windows of ``window`` = P pairs are cut with a
stride; each window ``x = (lam_1, mu_1, ..., lam_P, mu_P)`` is labelled with the curve's closed-form lambda*.

Generated curves are split train / validation / test **by curve**. The paper's three reference roads never
enter training; they form the ``reference`` set. All randomness comes from ``dataset.seed`` through
independent :class:`numpy.random.SeedSequence` children, so the same seed gives the same arrays bit for bit.

Windows are cut by :func:`windows_from_sequence`, which takes any (lambda, mu) sequence with its label: the
curve sweep here, or (later) closed-loop time series from :mod:`estimator.reference`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from optislip.common.friction import REFERENCE_ROADS, SURFACES, burckhardt_mu, burckhardt_peak

from .config import load_config

SPLITS = ("train", "validation", "test")
KIND_DIAGONAL, KIND_LHS = 0, 1


@dataclass
class WindowSet:
    """Windows ``x`` (N, 2P) float32 in the layout (lam_1, mu_1, ..., lam_P, mu_P), labels ``y`` (N,)
    float32 (lambda*), and ``curve`` (N,) int: the index of the source curve of each window."""

    x: np.ndarray
    y: np.ndarray
    curve: np.ndarray

    def __len__(self) -> int:
        return int(self.y.shape[0])

    @staticmethod
    def concat(parts: list["WindowSet"], width: int) -> "WindowSet":
        """Concatenate window sets (an empty list gives an empty set of the given input width)."""
        if not parts:
            return WindowSet(np.zeros((0, width), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))
        return WindowSet(
            np.concatenate([p.x for p in parts]),
            np.concatenate([p.y for p in parts]),
            np.concatenate([p.curve for p in parts]),
        )


@dataclass
class Dataset:
    """Everything :func:`build_dataset` produces."""

    config: dict[str, Any]
    window: int
    lam_grid: np.ndarray            # (points,) the slip discretisation
    curves: np.ndarray              # (C, 3) Burckhardt (c1, c2, c3) of the generated curves kept
    curve_kind: np.ndarray          # (C,) KIND_DIAGONAL or KIND_LHS
    curve_split: np.ndarray         # (C,) index into SPLITS
    lambda_star: np.ndarray         # (C,) label of each generated curve
    reference_names: tuple[str, ...]
    reference_curves: np.ndarray    # (R, 3)
    splits: dict[str, WindowSet] = field(default_factory=dict)  # train, validation, test, reference
    n_rejected: int = 0             # generated curves dropped by the plausibility filter


def latin_hypercube(n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    """A real Latin hypercube on [0, 1)^d: in every dimension each of the n strata [i/n, (i+1)/n) holds
    exactly one of the n samples (a random permutation of strata, a uniform position inside each)."""
    if n < 0 or d < 1:
        raise ValueError(f"latin_hypercube needs n >= 0 and d >= 1, got n={n!r}, d={d!r}")
    out = np.empty((n, d))
    for j in range(d):
        out[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return out


def cube_bounds(cfg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners of the friction cube, each shape (3,) in the order c1, c2, c3."""
    cube = cfg["dataset"]["cube"]
    lo = np.array([cube["c1"][0], cube["c2"][0], cube["c3"][0]], dtype=float)
    hi = np.array([cube["c1"][1], cube["c2"][1], cube["c3"][1]], dtype=float)
    return lo, hi


def sample_curves(cfg: dict[str, Any], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Burckhardt triples: ``n_diag`` evenly spaced on the diagonal (ends included), then ``n_hyp`` LHS."""
    ds = cfg["dataset"]
    lo, hi = cube_bounds(cfg)
    direction = np.asarray(ds["cube"]["diagonal"], dtype=float)
    n_diag, n_hyp = ds["n_diag"], ds["n_hyp"]
    t = np.linspace(0.0, 1.0, n_diag) if n_diag > 1 else np.full(n_diag, 0.5)
    # Position along each axis: t for a rising parameter, 1 - t for a falling one.
    frac = np.where(direction > 0, t[:, None], 1.0 - t[:, None])
    diag = lo + frac * (hi - lo)
    hyp = lo + latin_hypercube(n_hyp, 3, rng) * (hi - lo)
    params = np.concatenate([diag.reshape(-1, 3), hyp.reshape(-1, 3)])
    kind = np.concatenate([np.full(n_diag, KIND_DIAGONAL), np.full(n_hyp, KIND_LHS)])
    return params, kind


def plausible(params: np.ndarray, cfg: dict[str, Any]) -> np.ndarray:
    """Boolean mask of curves passing ``[dataset.filter]`` (mu(1) above a floor, interior lambda*)."""
    flt = cfg["dataset"]["filter"]
    c1, c2, c3 = params[:, 0], params[:, 1], params[:, 2]
    lam_star, _ = burckhardt_peak(c1, c2, c3)
    lo, hi = flt["lambda_star_range"]
    return (burckhardt_mu(1.0, c1, c2, c3) > flt["min_mu_at_1"]) & (lam_star > lo) & (lam_star < hi)


def windows_from_sequence(lam: np.ndarray, mu: np.ndarray, label: float, window: int, stride: int,
                          curve: int = 0) -> WindowSet:
    """Cut sliding windows of ``window`` consecutive (lam, mu) pairs (starts 0, stride, 2 stride, ...;
    only complete windows) from one sequence and label every window with ``label``."""
    lam = np.asarray(lam, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    if lam.shape != mu.shape or lam.ndim != 1:
        raise ValueError(f"lam and mu must be 1-D of equal length, got shapes {lam.shape} and {mu.shape}")
    if window < 1 or stride < 1:
        raise ValueError(f"window and stride must be >= 1, got window={window!r}, stride={stride!r}")
    if lam.size < window:
        return WindowSet.concat([], 2 * window)
    starts = np.arange(0, lam.size - window + 1, stride)
    idx = starts[:, None] + np.arange(window)[None, :]
    x = np.empty((starts.size, 2 * window), dtype=np.float32)
    x[:, 0::2] = lam[idx]
    x[:, 1::2] = mu[idx]
    return WindowSet(x, np.full(starts.size, label, dtype=np.float32), np.full(starts.size, curve, dtype=np.int64))


def _split_curves(n: int, fractions: list[float], rng: np.random.Generator) -> np.ndarray:
    """Assign each of n curves to a split (shuffled; sizes from the fractions, largest remainder)."""
    raw = np.asarray(fractions) * n
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    # A split with a positive fraction gets at least one curve when there are enough curves.
    for i in range(3):
        if fractions[i] > 0 and counts[i] == 0 and n >= 3:
            counts[int(np.argmax(counts))] -= 1
            counts[i] += 1
    labels = np.repeat(np.arange(3), counts)
    return labels[rng.permutation(n)]


def build_dataset(cfg: dict[str, Any] | None = None, *, log=None) -> Dataset:
    """Build the whole dataset from a validated config (None: the paper's config)."""
    cfg = load_config(None) if cfg is None else cfg
    ds = cfg["dataset"]
    P, stride, sigma = ds["window"], ds["stride"], ds["noise_std"]
    seq_curves, seq_split, seq_noise, seq_ref = np.random.SeedSequence(ds["seed"]).spawn(4)

    params, kind = sample_curves(cfg, np.random.default_rng(seq_curves))
    keep = plausible(params, cfg)
    n_rejected = int((~keep).sum())
    params, kind = params[keep], kind[keep]
    if params.shape[0] == 0:
        raise ValueError(
            "the plausibility filter [dataset.filter] rejected every generated curve "
            f"({n_rejected} of {n_rejected}); widen the cube or relax the filter"
        )
    lam_star, _ = burckhardt_peak(params[:, 0], params[:, 1], params[:, 2])
    split = _split_curves(params.shape[0], ds["split"], np.random.default_rng(seq_split))

    lam_grid = np.linspace(0.0, 1.0, ds["points"])
    clean = burckhardt_mu(lam_grid[None, :], params[:, 0:1], params[:, 1:2], params[:, 2:3])
    noisy = clean + sigma * np.random.default_rng(seq_noise).standard_normal(clean.shape)

    parts: dict[str, list[WindowSet]] = {s: [] for s in SPLITS}
    for i in range(params.shape[0]):
        parts[SPLITS[split[i]]].append(windows_from_sequence(lam_grid, noisy[i], lam_star[i], P, stride, i))
    splits = {s: WindowSet.concat(parts[s], 2 * P) for s in SPLITS}

    ref_params = np.array([[SURFACES[n].c1, SURFACES[n].c2, SURFACES[n].c3] for n in REFERENCE_ROADS])
    ref_star, _ = burckhardt_peak(ref_params[:, 0], ref_params[:, 1], ref_params[:, 2])
    ref_clean = burckhardt_mu(lam_grid[None, :], ref_params[:, 0:1], ref_params[:, 1:2], ref_params[:, 2:3])
    ref_noisy = ref_clean + sigma * np.random.default_rng(seq_ref).standard_normal(ref_clean.shape)
    splits["reference"] = WindowSet.concat(
        [windows_from_sequence(lam_grid, ref_noisy[i], ref_star[i], P, ds["reference_stride"], i)
         for i in range(len(REFERENCE_ROADS))],
        2 * P,
    )
    if log is not None:
        log(
            f"dataset: {params.shape[0]} curves ({int((kind == KIND_DIAGONAL).sum())} diagonal, "
            f"{int((kind == KIND_LHS).sum())} LHS, {n_rejected} rejected by the filter); windows "
            + ", ".join(f"{s} {len(w)}" for s, w in splits.items())
        )
    return Dataset(
        config=cfg, window=P, lam_grid=lam_grid, curves=params, curve_kind=kind, curve_split=split,
        lambda_star=np.asarray(lam_star), reference_names=REFERENCE_ROADS, reference_curves=ref_params,
        splits=splits, n_rejected=n_rejected,
    )
