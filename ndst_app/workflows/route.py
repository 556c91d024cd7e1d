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

    # The comments are `ndst-app record` and `drive`'s help (ndst_app/cliflags.py).
    track: str  # bundled track name or path to a track file
    # The drive ends at the first limit it reaches; the CLI asks for exactly one.
    duration_s: float | None = None  # seconds of simulated time to drive
    laps: int | None = None  # laps to drive (closed tracks only)
    distance_m: float | None = None  # metres to drive along the track
    # one constant target speed, m/s (default: the track's speed zones, else 20)
    target_speed_mps: float | None = None
    # random[:SEED]: targets of 12-30 m/s in 200-450 m zones (a fifth: 2-4 km at 28-34 m/s),
    # with stops and launches; guided[:SEED]: the guided take's programme laid over the track
    # (fast stretches before the long straights, stops on straights, zones of 12-25 m/s)
    target_profile: str | None = None
    # where the car starts, metres along the track (a closed track's stations wrap: -50 is
    # 50 m before the line; an open track's are clipped to it)
    start_station_m: float = 0.0
    start_speed_mps: float = 0.0  # the car's speed at the start, m/s
    seed: int = 0  # seed of the driver's noise (and of the injected steering noise)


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
