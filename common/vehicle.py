"""The vehicle: quarter-car parameters shared by the plant FMU's start values, the NumPy reference, the
estimators and the scenarios (one definition, in the lowest layer)."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Vehicle"]


@dataclass(frozen=True)
class Vehicle:
    """Quarter-car parameters: mass carried by the braked wheel (kg), wheel inertia (kg m2), radius (m), g."""

    mass: float = 1600.0
    inertia: float = 0.45
    radius: float = 0.3
    g: float = 9.81

    def __post_init__(self) -> None:
        for name in ("mass", "inertia", "radius", "g"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"Vehicle.{name} must be a finite number > 0, got {value!r}")
