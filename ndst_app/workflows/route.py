"""Where and how long a headless drive goes: the fields `record` and `drive` share."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Route"]


# kw_only: a config's own required fields (track, policy, ...) stay its first positional ones.
@dataclass(frozen=True, kw_only=True)
class Route:
    """The stop rule, the target speeds and the start of one headless drive."""

    duration_s: float | None = None  # stop after this much simulated time
    laps: int | None = None  # stop after this many laps (closed tracks)
    distance_m: float | None = None  # stop after this distance along the track
    target_speed_mps: float | None = None  # one set speed; None: the profile or the track's
    target_profile: str | None = None  # random[:SEED] or guided[:SEED]
    start_station_m: float = 0.0  # where the car starts
    start_speed_mps: float = 0.0  # its speed there
    seed: int = 0  # the driver's noise seed (the injected noise's too)
