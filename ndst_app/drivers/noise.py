"""Correlated (Ornstein-Uhlenbeck) noise, for DART-style disturbances and human variability.

DART (Laskey et al., 2017) disturbs the car while the recorded label stays the clean expert
action, so a network trained on it sees how to recover from states a perfect expert never
visits. The same process injected while a network drives tests that robustness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class CorrelatedNoise:
    """Stationary OU process with standard deviation `sigma` and correlation time `tau_s`."""

    sigma: float  # stationary standard deviation, in the units of what it disturbs
    tau_s: float = 1.0  # correlation time
    dt_s: float = 0.05  # sampling period (one control step)
    seed: int = 0  # generator seed

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self.value = float(self._rng.normal(0.0, self.sigma)) if self.sigma > 0 else 0.0

    def sample(self) -> float:
        """Advance one step and return the new value."""
        if self.sigma <= 0:
            return 0.0
        a = math.exp(-self.dt_s / self.tau_s)
        self.value = a * self.value + self.sigma * math.sqrt(1 - a * a) * self._rng.normal()
        return self.value
