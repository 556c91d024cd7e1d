"""Where and how long a headless drive goes: the fields `record` and `drive` share."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ndst_app.recording import DriveSummary, StopRule, record_headless
from ndst_app.sim.track import Track
from ndst_app.types import Observation

__all__ = ["Route", "record_route"]


# kw_only: a config's own required fields (policy, driver, ...) stay its first positional ones.
@dataclass(frozen=True, kw_only=True)
class Route:
    """The track, the stop rule, the target speeds and the start of one headless drive."""

    track: str  # bundled track name or path to a track file
    duration_s: float | None = None  # stop after this much simulated time
    laps: int | None = None  # stop after this many laps (closed tracks)
    distance_m: float | None = None  # stop after this distance along the track
    target_speed_mps: float | None = None  # one set speed; None: the profile or the track's
    target_profile: str | None = None  # random[:SEED] or guided[:SEED]
    start_station_m: float = 0.0  # where the car starts
    start_speed_mps: float = 0.0  # its speed there
    seed: int = 0  # the driver's noise seed (the injected noise's too)


def record_route(
    route: Route,
    track: Track,
    profile: Any,
    target: str,
    make: Callable[[Any], Any],
    out_dir: Path,
    label: str,
    source: str,
    extra: dict[str, Any],
    noise_sigma: float,
    progress: Callable[[float, Observation], None] | None,
    no_progress_s: float | None = None,
) -> DriveSummary:
    """Drive `route` on `track` with the driver `make` builds and record it under
    `out_dir/label`; meta.extra holds the route (seed, target, start) and then `extra`.
    ValueError for laps on an open track. `no_progress_s`: end the drive (status
    "no_progress") when the car has made no progress for that long; None: never."""
    if route.laps is not None and not track.closed:
        raise ValueError(f"track '{track.name}' is open: use a duration or distance, not laps")
    stop = StopRule(
        duration_s=route.duration_s,
        laps=route.laps,
        distance_m=route.distance_m,
        no_progress_s=no_progress_s,
    )
    common = {
        "seed": route.seed,
        "target_profile": target,
        "start_station_m": route.start_station_m,
        "start_speed_mps": route.start_speed_mps,
    }
    return record_headless(
        track,
        route.track,
        profile,
        stop,
        make,
        Path(out_dir),
        label,
        source,
        common | extra,
        start_station_m=route.start_station_m,
        start_speed_mps=route.start_speed_mps,
        noise_sigma=noise_sigma,
        noise_seed=route.seed + 7,
        progress=progress,
    )
