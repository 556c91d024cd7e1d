"""Record a scripted or persona driver headless as a session: the body of `ndst-app record`
and of scripts that record takes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ndst_app.recording import DriveSummary
from ndst_app.types import Observation
from ndst_app.workflows.route import Route, record_route

__all__ = ["RecordConfig", "RecordResult", "record"]


@dataclass(frozen=True)
class RecordConfig(Route):
    """One headless recording."""

    driver: str  # driver name (letters, digits, _ . -): the session's folder
    # PRESET or PRESET:key=value,... with PRESET standard|style-a|style-b and keys accel,
    # decel, jerk, curve_ay, noise, ... e.g. style-b:accel=1.4,decel=2.5; or a keyboard
    # persona persona:NAME[:key=value,...] with NAME calm|sporty, e.g.
    # persona:calm:throttle_duty=0.3 (docs/personas.md)
    autodrive: str
    sessions_dir: Path = Path("sessions")  # the session is written under sessions_dir/driver
    # DART: correlated steering disturbance (fraction of full lock, e.g. 0.05); the recorded
    # label stays the clean command
    dart_sigma: float = 0.0


@dataclass(frozen=True)
class RecordResult:
    """The recorded session."""

    path: Path  # the session folder
    summary: DriveSummary  # frames, time, distance, laps, off-road events
    notes: tuple[str, ...]  # what the target profile had to adapt (e.g. a guided take)


def record(
    cfg: RecordConfig, progress: Callable[[float, Observation], None] | None = None
) -> RecordResult:
    """Drive `cfg.autodrive` once and record it; ValueError for a bad name, track or option."""
    from ndst_app.data.names import validate_driver_name
    from ndst_app.drivers.autodrive import make_autodriver, validate_autodrive
    from ndst_app.sim.targets import parse_target_profile
    from ndst_app.sim.track import load_track

    driver_name = validate_driver_name(cfg.driver)
    validate_autodrive(cfg.autodrive)
    track = load_track(cfg.track)
    profile = parse_target_profile(
        cfg.target_profile, track, cfg.target_speed_mps, cfg.start_station_m
    )
    # A guided take names its seed, so that the session says which programme it followed.
    target = (
        getattr(profile, "spec", None)
        or cfg.target_profile
        or (f"constant:{cfg.target_speed_mps}" if cfg.target_speed_mps is not None else "track")
    )
    described: dict[str, Any] = {}

    def make(config):
        driver = make_autodriver(cfg.autodrive, track, config.vehicle, config.dt_s, cfg.seed)
        described.update(driver.describe())
        return driver, None

    extra = {"autodrive": cfg.autodrive, "driver_model": described, "dart_sigma": cfg.dart_sigma}
    summary = record_route(
        cfg,
        track,
        profile,
        target,
        make,
        Path(cfg.sessions_dir),
        driver_name,
        "scripted",
        extra,
        cfg.dart_sigma,
        progress,
    )
    return RecordResult(summary.path, summary, tuple(getattr(profile, "notes", ())))
