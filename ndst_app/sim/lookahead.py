"""The road's curvature ahead of the car: an optional fifth input of the Personalized Block.

A gentle driver brakes for an arc 150-300 m before it, farther than the camera resolves the
bend. Without this input the PB sees two answers to the same picture on a straight (keep
accelerating, or already slow down) and learns their mean, which on style A was 0.01-0.02 of
throttle short of its real acceleration. A driver who knows the road, or a navigation map,
has this information; the paper's PB does not, so the input is an option (`personalize
--lookahead`), off by default.

One function serves training (from a session's recorded stations) and driving (from the
car's station), so both see the same numbers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ndst_app.sim.track import Track


@dataclass(frozen=True)
class LookaheadConfig:
    """Bins of road ahead, each summarised by its sharpest curvature."""

    horizon_m: float = 400.0  # how far ahead (style A brakes from 29 to 22.5 m/s in ~200 m)
    bin_m: float = 50.0  # one input value per bin of this length
    step_m: float = 5.0  # the curvature is sampled this often inside a bin
    # |curvature| x this is the input: R 550 m -> 0.36, R 60 m -> 3.3 (order 1 for the net).
    curvature_scale_m: float = 200.0

    def __post_init__(self) -> None:
        vals = (self.horizon_m, self.bin_m, self.step_m, self.curvature_scale_m)
        if not all(np.isfinite(v) and v > 0 for v in vals):
            raise ValueError(f"LookaheadConfig: every field must be finite and > 0, got {self}")
        if self.bin_m > self.horizon_m or self.step_m > self.bin_m:
            raise ValueError(f"LookaheadConfig: need step_m <= bin_m <= horizon_m, got {self}")

    @property
    def size(self) -> int:
        """The number of input values (bins)."""
        return int(round(self.horizon_m / self.bin_m))

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LookaheadConfig:
        try:
            return cls(**{k: float(d[k]) for k in asdict(cls())})
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"bad look-ahead config {d!r}: {e}") from None


def curvature_lookahead(
    track: Track, station_m: np.ndarray | float, cfg: LookaheadConfig
) -> np.ndarray:
    """(N, cfg.size) float32: per bin ahead of each station, max |curvature| x scale.

    Forward is increasing station. A closed track wraps; beyond an open track's end the road
    counts as straight.
    """
    s = np.atleast_1d(np.asarray(station_m, dtype=float))
    per_bin = max(1, int(round(cfg.bin_m / cfg.step_m)))
    offsets = (np.arange(cfg.size * per_bin) + 0.5) * (cfg.bin_m / per_bin)
    k = np.abs(track.curvature_at(s[:, None] + offsets[None, :]))
    return (k.reshape(len(s), cfg.size, per_bin).max(axis=2) * cfg.curvature_scale_m).astype(
        np.float32
    )
