"""A user's domain (:mod:`optislip.common.domain`) as the closed-loop window generator's input.

:func:`load_training_domain` reads a domain file once and gives a :class:`TrainingDomain`: the file's SHA-256,
a one-line summary (names are whitelisted by the loader; CSV paths are left out), the surface sampler and
the mapping of the domain's vehicle and speed ranges, sensor noise and controllers onto a
:class:`~estimator.closed_loop_data.ClosedLoopConfig` (which stays flat: the surfaces are not config keys but
a :class:`SurfaceSampler` that ``random_runway`` draws from instead of the random Burckhardt/MF families).

The mapping (:meth:`TrainingDomain.closed_loop`):

* surfaces: each runway segment is one of the domain's curves (a measured one through its fit) picked
  uniformly, every parameter scaled by ``U(1 - s, 1 + s)`` (``sampling.relative_spread``), redrawn when the
  scaled set gives negative friction;
* vehicles: ``mass``, ``inertia``, ``radius`` = the domain's ranges, no nominal or aircraft batches;
* initial speeds ``v0`` = the domain's speed range;
* sensors: every run noisy, the domain's standard deviations (``speed_noise``, ``omega_noise``);
* controllers: equal shares of the domain's controllers.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Union

import numpy as np

from optislip.common.domain import Domain, load_domain
from optislip.common.friction import Burckhardt, MagicFormula
from optislip.common.friction_check import negative_friction_problems

from .closed_loop_data import ClosedLoopConfig
from .dataset import WindowSet, windows_from_sequence

Curve = Union[Burckhardt, MagicFormula]
_CONTROLLER_ORDER = ("none", "pi", "smc")   # the order of ClosedLoopConfig.controller_shares
MAX_REDRAWS = 100
SWEEP_POINTS, SWEEP_NOISE, SWEEP_STRIDE = 1000, 0.005, 8   # the paper's discretisation (configs/paper.toml)


def _params(curve: Curve) -> list[float]:
    return [float(v) for v in vars(curve).values()]


def _family(curve: Curve) -> str:
    return "burckhardt" if isinstance(curve, Burckhardt) else "magic_formula"


@dataclass(frozen=True)
class SurfaceSampler:
    """Surfaces drawn around given curves: one picked uniformly, each parameter scaled by a factor uniform in
    ``1 +- relative_spread`` (redrawn while the set gives negative friction; the curve itself after
    ``MAX_REDRAWS`` tries). ``source`` (e.g. the domain file's SHA-256) enters :meth:`digest`."""

    curves: tuple[Curve, ...]
    relative_spread: float
    source: str = ""

    def draw(self, rng: np.random.Generator) -> Curve:
        """One random curve (all randomness from ``rng``)."""
        base = self.curves[int(rng.integers(len(self.curves)))]
        p0 = np.array(_params(base))
        kind = type(base)
        if self.relative_spread == 0:
            return base
        for _ in range(MAX_REDRAWS):
            p = p0 * rng.uniform(1 - self.relative_spread, 1 + self.relative_spread, p0.size)
            if not negative_friction_problems(_family(base), p.tolist()):
                return kind(*map(float, p))
        return base

    def digest(self) -> str:
        """SHA-256 of the curves' families and parameters, the spread and ``source``: the windows' cache key."""
        doc = {"curves": [[_family(c), _params(c)] for c in self.curves], "spread": self.relative_spread,
               "source": self.source}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class TrainingDomain:
    """A loaded domain with what training needs from it: file SHA-256, summary, sampler, config mapping."""

    domain: Domain
    path: str
    sha256: str

    @property
    def sampler(self) -> SurfaceSampler:
        """The domain's surfaces (measured ones through their fit) with its sampling spread."""
        return SurfaceSampler(tuple(s.curve for s in self.domain.surfaces), self.domain.relative_spread, self.sha256)

    @property
    def digest(self) -> str:
        """SHA-256 of everything of the domain that reaches the windows (the file, its fitted curves)."""
        return hashlib.sha256((self.sha256 + self.sampler.digest()).encode()).hexdigest()

    def closed_loop(self, cfg: ClosedLoopConfig) -> ClosedLoopConfig:
        """``cfg`` with the domain's vehicles, speeds, sensor noise and controllers (the surfaces come from
        :attr:`sampler`)."""
        d = self.domain
        shares = tuple(1.0 / len(d.controllers) if c in d.controllers else 0.0 for c in _CONTROLLER_ORDER)
        return replace(cfg, mass=d.mass, inertia=d.inertia, radius=d.radius, nominal_vehicle_share=0.0,
                       aircraft_vehicle_share=0.0, v0=d.speed, controller_shares=shares, noise_share=1.0,
                       speed_noise_std=(d.speed_noise, d.speed_noise),
                       wheel_speed_noise_std=(d.omega_noise, d.omega_noise))

    def summary(self) -> str:
        """One line: name, surfaces (family, lambda*, mu*), spread, ranges, noise, controllers. Only loader-
        whitelisted names and numbers; still escape it for its target."""
        d = self.domain
        surfaces = []
        for s in d.surfaces:
            lam, mu = s.curve.peak()
            kind = f"csv {_family(s.curve)} fit" if s.measured is not None else _family(s.curve)
            surfaces.append(f"{s.name} ({kind}, lambda* {lam:.3f}, mu* {mu:.3f})")
        return (f"domain {d.name}: {len(d.surfaces)} surfaces: {', '.join(surfaces)}; "
                f"sampling {d.samples_per_surface} per surface, spread {d.relative_spread:g}; "
                f"mass {d.mass[0]:g}-{d.mass[1]:g} kg, inertia {d.inertia[0]:g}-{d.inertia[1]:g} kg m2, "
                f"radius {d.radius[0]:g}-{d.radius[1]:g} m, speed {d.speed[0]:g}-{d.speed[1]:g} m/s; "
                f"noise v {d.speed_noise:g} m/s, omega {d.omega_noise:g} rad/s; controllers {', '.join(d.controllers)}")

    def metadata(self) -> dict[str, str]:
        """The ONNX metadata properties of a model trained on this domain."""
        return {"domain_sha256": self.sha256, "domain_summary": self.summary()}


def sweep_windows(td: TrainingDomain, window: int, seed: int,
                  per_surface: int) -> dict[str, WindowSet]:
    """Table I-style windows of curves drawn with the domain's own sampling (at most ``per_surface`` per
    surface, seeded by ``seed``), discretised as the paper's (1000 slips, AWGN 0.005 on mu, stride 8), each
    labelled with its curve's lambda*; by surface name."""
    rng = np.random.default_rng([seed, 1])
    dom = replace(td.domain, samples_per_surface=min(td.domain.samples_per_surface, per_surface))
    grid = np.linspace(0.0, 1.0, SWEEP_POINTS)
    parts: dict[str, list[WindowSet]] = {}
    for i, (name, curve) in enumerate(dom.sample_surfaces(rng)):
        mu = np.asarray(curve.mu(grid), float) + SWEEP_NOISE * rng.standard_normal(grid.size)
        parts.setdefault(name, []).append(windows_from_sequence(grid, mu, float(curve.peak()[0]), window,
                                                                SWEEP_STRIDE, i))
    return {name: WindowSet.concat(p, 2 * window) for name, p in parts.items()}


def load_training_domain(path: str | Path) -> TrainingDomain:
    """Load and validate the domain file ``path`` (``DomainError`` listing every problem otherwise)."""
    path = Path(path)
    domain = load_domain(path)
    return TrainingDomain(domain, str(path), hashlib.sha256(path.read_bytes()).hexdigest())
