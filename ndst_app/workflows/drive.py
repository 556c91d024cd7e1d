"""Drive a policy headless on a track, record it as a session, and score it (`metrics.json`).

The body of `ndst-app drive`, and what scripts and benches call to "drive, record, score".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ndst_app.limits import NO_PROGRESS_S
from ndst_app.recording import DriveSummary
from ndst_app.sim.targets import parse_target_profile
from ndst_app.sim.track import load_track
from ndst_app.types import Observation
from ndst_app.workflows.route import Route, record_route


@dataclass(frozen=True)
class DriveConfig(Route):
    """One closed-loop drive."""

    # baseline | personal:NAME[/ID] | scripted:SPEC (a style or persona:NAME[:k=v,...])
    policy: str
    out_dir: Path  # folder for the drive's session
    models_dir: Path = Path("models")  # baseline/ and personal/<driver>/<id>/
    pb: Literal["on", "off"] | None = None  # personal policies: PB on (default) or off
    # correlated steering noise injected while driving (fraction of full lock)
    noise_sigma: float = 0.0
    # the session's driver name (letters, digits, _ . -); default: the policy's (baseline,
    # the personal driver's name, ...)
    label: str | None = None
    # End the drive, status "no_progress", when the car has moved less than NO_PROGRESS_M
    # (ndst_app/limits.py) along the track for this much simulated time (a PB that never
    # launches); None: never.
    no_progress_s: float | None = NO_PROGRESS_S


@dataclass(frozen=True)
class DriveResult:
    """What the drive did: its session and metrics."""

    path: Path  # the session folder (metrics.json inside)
    metrics: dict[str, Any]  # analysis.metrics.session_metrics, world-exact laps and off-road
    summary: DriveSummary  # frames, time, distance, laps, off-road events


def drive(
    cfg: DriveConfig, progress: Callable[[float, Observation], None] | None = None
) -> DriveResult:
    """Drive `cfg.policy` once; ValueError for a bad policy, track or option."""
    from ndst_app.data.names import validate_driver_name
    from ndst_app.policies import make_driver, parse_policy

    spec = parse_policy(cfg.policy)
    if cfg.pb is not None and spec.kind != "personal":
        raise ValueError("pb on/off applies to personal policies only")
    track = load_track(cfg.track)
    profile = parse_target_profile(cfg.target_profile, track, cfg.target_speed_mps)
    described: dict[str, Any] = {}

    def make(config):
        driver, describe = make_driver(spec, cfg.models_dir, track, config, cfg.seed)
        described.update(describe)
        if spec.kind == "scripted":
            return driver, None
        if cfg.pb == "off":
            driver.set_pb(False)
        return driver, lambda: driver.last

    target = cfg.target_profile or (
        f"constant:{cfg.target_speed_mps}" if cfg.target_speed_mps is not None else "track"
    )
    extra = {
        "policy": cfg.policy,
        "pb": cfg.pb or ("on" if spec.kind == "personal" else "none"),
        "driver_model": described,
        "noise_sigma": cfg.noise_sigma,
    }
    summary = record_route(
        cfg,
        track,
        profile,
        target,
        make,
        Path(cfg.out_dir),
        validate_driver_name(cfg.label) if cfg.label is not None else spec.label,
        "scripted" if spec.kind == "scripted" else "policy",
        extra,
        cfg.noise_sigma,
        progress,
        no_progress_s=cfg.no_progress_s,
    )
    return DriveResult(summary.path, score(summary), summary)


def score(summary: DriveSummary, **extra: Any) -> dict[str, Any]:
    """A recorded drive's metrics (and `extra` entries), written as metrics.json in its
    session folder."""
    from ndst_app.analysis.metrics import session_metrics, write_metrics_json

    assert summary.path is not None
    metrics = session_metrics(summary.path)
    # The world knows laps and off-road events exactly; the session only estimates them.
    metrics["laps_completed"] = summary.laps
    metrics["off_road_events"] = summary.off_road_events
    # Why the drive ended: a distance never reached because the car stood still says so here.
    metrics["status"] = summary.status
    metrics |= extra
    write_metrics_json(summary.path / "metrics.json", metrics)
    return metrics
