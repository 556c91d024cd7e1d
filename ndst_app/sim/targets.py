"""Target-speed profiles: what the set-speed knob says at each moment.

The target speed is an input of the Personalized Block, so a profile may depend on anything
the car can know (station, time, its own speed), never on hidden randomness at query time:
random profiles draw from their own seeded generator as the car advances.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ndst_app.sim.guided import GuidedTake
from ndst_app.sim.track import Track

__all__ = [
    "DEFAULT_TARGET_MPS",
    "ConstantTarget",
    "GuidedTake",
    "RandomZones",
    "TargetProfile",
    "TrackZones",
    "parse_target_profile",
]

DEFAULT_TARGET_MPS = 20.0


class TargetProfile(Protocol):
    def reset(self) -> None: ...

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        """Target speed (m/s) for a car `progress_m` along the track since its reset."""
        ...


@dataclass
class ConstantTarget:
    """One set speed everywhere."""

    speed_mps: float = DEFAULT_TARGET_MPS  # the set speed

    def reset(self) -> None:
        pass

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        return self.speed_mps


@dataclass
class TrackZones:
    """The track's speed zones, `default_mps` where it has none."""

    track: Track  # whose zones apply
    default_mps: float = DEFAULT_TARGET_MPS  # before the first zone, or without zones

    def reset(self) -> None:
        pass

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        return float(self.track.target_speed_at(station_m, self.default_mps))


@dataclass
class RandomZones:
    """Targets varying in zones of random length, with occasional stops and launches.

    Coverage is what a Personalized Block needs to learn a style: cruising near the top
    speed, launches from standstill, slowing and speeding up at many speeds. A stop holds a
    zero target until the car has stood still for `stop_hold_s`, then a new zone begins.
    Some zones are long open-road stretches at a high target: a gentle driver (0.5 m/s^2,
    fading near the target) needs about 2 km to reach 30 m/s, which 200-450 m zones never
    give, so without them its data never shows the acceleration it keeps up to 30 m/s.
    """

    seed: int = 0  # generator seed: the same seed gives the same sequence of zones
    min_mps: float = 12.0  # lowest non-zero target
    max_mps: float = 30.0  # highest target
    zone_min_m: float = 200.0  # shortest zone
    zone_max_m: float = 450.0  # longest zone
    stop_probability: float = 0.12  # chance that a zone is a stop instead of a speed
    stop_hold_s: float = 3.0  # standstill time before the car moves off again
    long_probability: float = 0.2  # chance that a speed zone is a long, fast one
    long_min_m: float = 2000.0  # shortest long zone
    long_max_m: float = 4000.0  # longest long zone
    long_min_mps: float = 28.0  # lowest target of a long zone
    # Above max_mps on purpose: a curve caps the speed at 0.75 x target, so at a 30 m/s target
    # a gentle driver leaves the training track's arcs at 22.5 m/s and never reaches 28.5
    # on its 2 km straights. Far below its target a style's acceleration depends on its speed
    # only, so these zones show the 27-30 m/s part of a launch to 30 m/s.
    long_max_mps: float = 34.0  # highest target of a long zone

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._speed = 0.0
        self._stopped_since_s: float | None = None
        self._stopping = False
        # The first zone is drawn now, so the target never depends on where progress starts.
        self._next_zone(0.0)

    def _next_zone(self, progress_m: float) -> None:
        if self._speed > 0 and self._rng.random() < self.stop_probability:
            self._stopping, self._speed = True, 0.0
            self._stopped_since_s = None
            return
        self._stopping = False
        if self._rng.random() < self.long_probability:
            self._speed = float(self._rng.uniform(self.long_min_mps, self.long_max_mps))
            length = self._rng.uniform(self.long_min_m, self.long_max_m)
        else:
            self._speed = float(self._rng.uniform(self.min_mps, self.max_mps))
            length = self._rng.uniform(self.zone_min_m, self.zone_max_m)
        self._zone_end_m = progress_m + float(length)

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        if self._stopping:
            if speed_mps < 0.1:
                if self._stopped_since_s is None:
                    self._stopped_since_s = t_s
                elif t_s - self._stopped_since_s >= self.stop_hold_s:
                    self._next_zone(progress_m)
        elif progress_m >= self._zone_end_m:
            self._next_zone(progress_m)
        return self._speed


def parse_target_profile(
    spec: str | None,
    track: Track,
    target_speed_mps: float | None,
    start_station_m: float = 0.0,
) -> TargetProfile:
    """`--target-speed V` / `--target-profile random[:SEED]|guided[:SEED]` / the track's
    zones / 20 m/s. A guided take is planned from `start_station_m` on."""
    if spec:
        kind, _, arg = spec.partition(":")
        if kind not in ("random", "guided"):
            raise ValueError(
                f"unknown target profile '{spec}' (expected random[:SEED] or guided[:SEED])"
            )
        try:
            seed = int(arg) if arg else 0
        except ValueError:
            raise ValueError(f"target profile seed must be an integer, got '{arg}'") from None
        if kind == "guided":
            return GuidedTake(track, seed=seed, start_station_m=start_station_m)
        return RandomZones(seed=seed)
    if target_speed_mps is not None:
        if not 0 <= target_speed_mps <= 60:
            raise ValueError(f"target speed must be within 0-60 m/s, got {target_speed_mps}")
        return ConstantTarget(target_speed_mps)
    return TrackZones(track)
