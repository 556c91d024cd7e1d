"""Headless drives: a driver in a world, every control step written to a session.

Used by `ndst-app record` (scripted drivers) and `ndst-app drive` (policies). The session is
written as it goes, so an interrupted drive leaves a readable, incomplete session.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

from ndst_app.config import WorldConfig
from ndst_app.data.session import SessionWriter
from ndst_app.drivers.base import Driver
from ndst_app.drivers.noise import CorrelatedNoise
from ndst_app.limits import (
    MAX_DISTANCE_M,
    MAX_DURATION_S,
    MAX_LAPS,
    NO_PROGRESS_M,
    NO_PROGRESS_S,
    budget_problem,
)
from ndst_app.sim.targets import TargetProfile
from ndst_app.sim.track import Track
from ndst_app.sim.world import World
from ndst_app.types import Control, Observation


@dataclass(frozen=True)
class StopRule:
    """When a drive ends: the first limit reached (an open track also ends at its end)."""

    duration_s: float | None = None  # simulated time
    laps: int | None = None  # completed laps of a closed track
    distance_m: float | None = None  # distance along the track
    stop_off_road: bool = False  # end the drive when a wheel leaves the road
    # End the drive when the car has moved less than NO_PROGRESS_M along the track for this
    # much simulated time (a policy that never launches); None: never.
    no_progress_s: float | None = NO_PROGRESS_S

    def __post_init__(self) -> None:
        if self.duration_s is None and self.laps is None and self.distance_m is None:
            raise ValueError("a drive needs a limit: duration, laps or distance")
        for name, value, limit, unit in (
            ("duration", self.duration_s, MAX_DURATION_S, " s"),
            ("laps", self.laps, MAX_LAPS, ""),
            ("distance", self.distance_m, MAX_DISTANCE_M, " m"),
            ("no-progress time", self.no_progress_s, MAX_DURATION_S, " s"),
        ):
            problem = budget_problem(value, limit, unit)
            if problem is not None:
                raise ValueError(f"{name} {problem}")

    def done(self, world: World, obs: Observation) -> bool:
        return (
            (self.duration_s is not None and obs.t_s >= self.duration_s)
            or (self.laps is not None and obs.lap >= self.laps)
            or (self.distance_m is not None and obs.progress_m >= self.distance_m)
            or world.at_end()
            or (self.stop_off_road and obs.off_road)
        )

    def reason(self, world: World, obs: Observation) -> str:
        """Which limit ended the drive: the drive's `status` in its metrics."""
        if self.stop_off_road and obs.off_road:
            return "off_road"
        if world.at_end():
            return "end_of_track"
        return "limit"

    def fraction(self, world: World, obs: Observation) -> float:
        parts = []
        if self.duration_s is not None:
            parts.append(obs.t_s / self.duration_s)
        if self.laps is not None:
            parts.append(obs.progress_m / (self.laps * world.track.length_m))
        if self.distance_m is not None:
            parts.append(obs.progress_m / self.distance_m)
        if not world.track.closed:
            parts.append(obs.station_m / world.track.length_m)
        return max(0.0, min(1.0, max(parts)))


def telemetry_row(obs: Observation, label: Control, extra: Mapping[str, float] | None = None):
    """The session row for one step: the observation before acting and the driver's label."""
    row = {
        "t_s": obs.t_s,
        "steering": label.steering,
        "throttle": label.throttle,
        "brake": label.brake,
        "speed_mps": obs.speed_mps,
        "vx_mps": obs.vx_mps,
        "vy_mps": obs.vy_mps,
        "ax_mps2": obs.ax_mps2,
        "ay_mps2": obs.ay_mps2,
        "yaw_rate_rps": obs.yaw_rate_rps,
        "x_m": obs.x_m,
        "y_m": obs.y_m,
        "yaw_rad": obs.yaw_rad,
        "station_m": obs.station_m,
        "lateral_offset_m": obs.lateral_offset_m,
        "target_speed_mps": obs.target_speed_mps,
    }
    if extra:
        row.update(extra)
    return row


@dataclass
class DriveSummary:
    """What a finished headless drive reports."""

    path: Path | None  # the session folder, if recorded
    frames: int  # control steps driven
    duration_s: float  # simulated time
    distance_m: float  # distance along the track
    laps: int  # completed laps
    off_road_events: int  # times the car went from on-road to off-road
    # "limit" (duration, laps or distance reached), "end_of_track", "off_road", or
    # "no_progress" (the car moved less than NO_PROGRESS_M in the StopRule's no_progress_s)
    status: str = "limit"


class ProgressWatch:
    """Says when the car has moved less than NO_PROGRESS_M along the track for `limit_s`."""

    def __init__(self, limit_s: float | None) -> None:
        self.limit_s = limit_s
        self._since_t_s = 0.0
        self._at_m = 0.0

    def stalled(self, obs: Observation) -> bool:
        if self.limit_s is None:
            return False
        if abs(obs.progress_m - self._at_m) >= NO_PROGRESS_M:
            self._since_t_s, self._at_m = obs.t_s, obs.progress_m
        return obs.t_s - self._since_t_s >= self.limit_s


def run_drive(
    world: World,
    driver: Driver,
    stop: StopRule,
    writer: SessionWriter | None = None,
    steering_noise: CorrelatedNoise | None = None,
    info: Callable[[], Mapping[str, float]] | None = None,
    progress: Callable[[float, Observation], None] | None = None,
) -> DriveSummary:
    """Drive car 0 until `stop` says so, recording each step through `writer`.

    `steering_noise` disturbs the applied steering only: the recorded label stays the clean
    driver command (DART), and the same hook injects noise into a policy under test.
    `info` supplies extra columns (a policy's BDM and PB outputs) after each `act`.
    A car that makes no progress for `stop.no_progress_s` ends the drive with that status.
    """
    driver.reset()
    obs = world.observe(0)
    off_road_events = 0
    was_off = obs.off_road
    watch = ProgressWatch(stop.no_progress_s)
    while True:
        if stop.done(world, obs):
            status = stop.reason(world, obs)
            break
        if watch.stalled(obs):
            status = "no_progress"
            break
        label = driver.act(obs)
        if writer is not None:
            try:
                writer.append(telemetry_row(obs, label, info() if info else None), obs.image)
            except OSError as e:
                # A full disk: one line naming the session; what is on disk stays readable.
                raise OSError(
                    e.errno,
                    f"cannot write the session ({e.strerror or e}); the rows written so far "
                    "are kept and it reads back incomplete",
                    str(writer.path),
                ) from e
        applied = label
        if steering_noise is not None:
            applied = Control(label.steering + steering_noise.sample(), label.throttle, label.brake)
        obs = world.step([applied])[0]
        if obs.off_road and not was_off:
            off_road_events += 1
        was_off = obs.off_road
        if progress is not None:
            progress(stop.fraction(world, obs), obs)
    path = writer.close(complete=True) if writer is not None else None
    return DriveSummary(path, obs.frame, obs.t_s, obs.progress_m, obs.lap, off_road_events, status)


def describe_world(world: World) -> dict:
    """Camera and vehicle settings for a session's meta.json."""
    return {"camera": asdict(world.config.camera), "vehicle": asdict(world.config.vehicle)}


def record_headless(
    track: Track,
    track_ref: str,
    profile: TargetProfile,
    stop: StopRule,
    make: Callable[[WorldConfig], tuple[Driver, Callable[[], Mapping[str, float]] | None]],
    sessions_dir: Path,
    driver_name: str,
    source: str,
    extra: dict,
    start_station_m: float = 0.0,
    start_speed_mps: float = 0.0,
    noise_sigma: float = 0.0,
    noise_seed: int = 0,
    progress: Callable[[float, Observation], None] | None = None,
    config: WorldConfig | None = None,
) -> DriveSummary:
    """One car, one driver, one session: the body of `record` and `drive`.

    `track_ref` is what the session names as its track: a bundled name or a path.
    `make(config)` builds the driver and, for a policy, the callback giving its extra columns.
    """
    config = config or WorldConfig()
    driver, info = make(config)
    with World(track, config, profiles=[profile]) as world:
        world.reset(0, station_m=start_station_m, speed_mps=start_speed_mps)
        noise = None
        if noise_sigma > 0:
            noise = CorrelatedNoise(noise_sigma, 1.0, config.dt_s, noise_seed)
        writer = SessionWriter(
            sessions_dir,
            driver_name,
            track_ref,
            source,
            config.control_hz,
            extra=extra,
            policy_columns=info is not None,
            **describe_world(world),
        )
        with writer:
            return run_drive(world, driver, stop, writer, noise, info, progress)
