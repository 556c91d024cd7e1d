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
    # > 0: a bin that begins beyond where braking at this deceleration from the car's speed
    # (plus `braking_margin_m`) would have to start reads as straight road; 0: every bin is read.
    # A curve the driver need not brake for yet does not change what they do, and on a compact
    # circuit some curve is always within 400 m: read whole, a take never shows the input a long
    # straight or a launch gives, and the PB guessed there (docs/results.md).
    braking_decel_mps2: float = 0.0
    braking_margin_m: float = 50.0  # bins this far beyond the braking distance are still read

    def __post_init__(self) -> None:
        vals = (self.horizon_m, self.bin_m, self.step_m, self.curvature_scale_m)
        if not all(np.isfinite(v) and v > 0 for v in vals):
            raise ValueError(f"LookaheadConfig: every field must be finite and > 0, got {self}")
        rest = (self.braking_decel_mps2, self.braking_margin_m)
        if not all(np.isfinite(v) and v >= 0 for v in rest):
            raise ValueError(f"LookaheadConfig: braking fields must be finite and >= 0, got {self}")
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
        # Cards written before the braking fields existed read every bin, as they were trained:
        # those fields may be missing and take their defaults.
        defaults = asdict(cls())
        try:
            return cls(
                **{
                    k: float(d[k] if k in d or not k.startswith("braking") else default)
                    for k, default in defaults.items()
                }
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"bad look-ahead config {d!r}: {e}") from None


def curvature_lookahead(
    track: Track,
    station_m: np.ndarray | float,
    cfg: LookaheadConfig,
    speed_mps: np.ndarray | float | None = None,
) -> np.ndarray:
    """(N, cfg.size) float32: per bin ahead of each station, max |curvature| x scale.

    Forward is increasing station. A closed track wraps; beyond an open track's end the road
    counts as straight. With `cfg.braking_decel_mps2` > 0 the car's speed at each station is
    needed, and bins beyond its braking distance read 0.
    """
    s = np.atleast_1d(np.asarray(station_m, dtype=float))
    per_bin = max(1, int(round(cfg.bin_m / cfg.step_m)))
    offsets = (np.arange(cfg.size * per_bin) + 0.5) * (cfg.bin_m / per_bin)
    k = np.abs(track.curvature_at(s[:, None] + offsets[None, :]))
    out = k.reshape(len(s), cfg.size, per_bin).max(axis=2) * cfg.curvature_scale_m
    if cfg.braking_decel_mps2 > 0:
        if speed_mps is None:
            raise ValueError("this look-ahead reads only the road within braking: give the speed")
        v = np.broadcast_to(np.asarray(speed_mps, dtype=float), s.shape)
        reach = np.nan_to_num(v) ** 2 / (2.0 * cfg.braking_decel_mps2) + cfg.braking_margin_m
        starts = np.arange(cfg.size) * cfg.bin_m
        out = np.where(starts[None, :] <= reach[:, None], out, 0.0)
    return out.astype(np.float32)
