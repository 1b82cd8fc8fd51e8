"""Make the example's "measured" curves: samples of published-style tyre curves with sensor-like noise.

Not measured data: each CSV is a Magic Formula or Burckhardt curve (coefficients in the range of the
published tyre families: Pacejka's textbook dry/wet sets, Burckhardt's wet asphalt) sampled at uneven
slips, with Gaussian noise on mu, rounded like a logger would. Seeded, so the files are reproducible:

    python examples/domain/make_curves.py            # rewrites examples/domain/curves/*.csv
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from optislip.common.friction import Burckhardt, MagicFormula

#: name -> (curve, slip range, points, noise standard deviation of mu)
CURVES = {
    "dry_mf": (MagicFormula(B=10.0, C=1.9, D=1.0, E=0.97), (0.005, 0.6), 60, 0.01),
    "wet_mf": (MagicFormula(B=12.0, C=2.3, D=0.82, E=1.0), (0.005, 0.5), 50, 0.012),
    "wet_burckhardt": (Burckhardt(0.857, 33.822, 0.347), (0.005, 0.7), 45, 0.008),
}


def make(folder: Path, seed: int = 17) -> list[Path]:
    """Write one CSV per entry of :data:`CURVES` into ``folder``; the paths written."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (curve, (lo, hi), n, noise) in CURVES.items():
        # uneven spacing, denser at low slip where a braking test spends its time
        slip = np.sort(lo + (hi - lo) * rng.uniform(0, 1, n) ** 1.5)
        slip = np.unique(np.round(slip, 4))
        mu = np.clip(curve.mu(slip) + rng.normal(0.0, noise, slip.size), 0.0, None)
        lines = [f"# {name}: synthetic, {type(curve).__name__} {curve.params} + N(0, {noise}) noise", "slip,mu"]
        lines += [f"{s:.4f},{m:.4f}" for s, m in zip(slip, mu)]
        path = folder / f"{name}.csv"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "curves"
    for p in make(out):
        print(p)
