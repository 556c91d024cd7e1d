"""`ndst-app record | drive | metrics`: headless drives, recorded as sessions, and their
metrics. Thin adapters over `ndst_app.workflows.record` and `ndst_app.workflows.drive`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from typing import Any

from ndst_app.cli_args import UserError, dirs
from ndst_app.cliflags import add_config_flags, bounded, given
from ndst_app.limits import MAX_DISTANCE_M, MAX_DURATION_S, MAX_LAPS, NO_PROGRESS_M, budget_arg

__all__ = ["NOT_FLAGS", "add_parsers", "cmd_drive", "cmd_metrics", "cmd_record", "route_flags"]

# The flags of `record` and `drive` are the fields of RecordConfig and DriveConfig (and of
# Route, which both extend); the tables below are all that is not the field itself.

# Flags whose names users and docs knew before they were fields.
FLAGS = {"out_dir": "--out", "dart_sigma": "--dart", "noise_sigma": "--noise"}
LIMITS = {
    "duration_s": budget_arg(float, MAX_DURATION_S, " s"),
    "laps": budget_arg(int, MAX_LAPS, ""),
    "distance_m": budget_arg(float, MAX_DISTANCE_M, " m"),
}
TARGETS = ("target_speed_mps", "target_profile")
# A budget must end in finite time (ndst_app/limits.py); a speed, a disturbance or a seed
# below zero means nothing (a seed < 0 fails deep in numpy, without naming the flag).
ARG_TYPES = LIMITS | {
    "start_speed_mps": bounded(float, low=0.0),
    "dart_sigma": bounded(float, low=0.0),
    "noise_sigma": bounded(float, low=0.0),
    "seed": bounded(int, low=0),
}
NOTES = {
    "duration_s": f"at most {MAX_DURATION_S:g} s",
    "laps": f"at most {MAX_LAPS}",
    "distance_m": f"at most {MAX_DISTANCE_M:g} m",
}
METAVARS = {"duration_s": "S", "laps": "N", "distance_m": "M", "target_speed_mps": "V"}
METAVARS |= {"target_profile": "random[:SEED]|guided[:SEED]", "autodrive": "SPEC"}
METAVARS |= {"start_station_m": "M", "start_speed_mps": "V", "label": "NAME"}
METAVARS |= {"dart_sigma": "SIGMA", "noise_sigma": "SIGMA"}
# sessions_dir and models_dir are the flags every subcommand shares (cli_args.dirs).
FOLDERS = {"sessions_dir", "models_dir"}
# Config fields that are deliberately not flags, and why.
NOT_FLAGS = {
    "no_progress_s": "a safety net, not a knob: a command-line drive that never gets going "
    "must end (status no_progress); only callers that bound the drive otherwise turn it off",
}


class _DriveBar:
    """A drive's progress bar, drawn from the first step on (a drive that fails while it is
    set up prints only its error line)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.bar: Any = None

    def __call__(self, fraction: float, obs: Any) -> None:
        if self.bar is None:
            from ndst_app.progress import ProgressBar

            self.bar = ProgressBar(100, label=self.label, unit="%")
        self.bar.update(fraction * 100, f"{obs.speed_mps:4.1f} m/s")

    def close(self, summary: Any = None) -> None:
        if self.bar is not None:
            note = "" if summary is None else f"{summary.frames} frames, {summary.distance_m:.0f} m"
            self.bar.close(note)
            self.bar = None
        if summary is not None and summary.status == "no_progress":
            print(
                f"warning: stopped early: the car moved less than {NO_PROGRESS_M:g} m along the "
                "track for too long (status no_progress)",
                file=sys.stderr,
            )
        if summary is not None and summary.status == "end_of_track":
            # An open track can end before the asked duration or distance: say so, or a
            # 300 s take that stopped at 270 s looks complete and short for no reason.
            print(
                f"note: the track ended after {summary.distance_m:.0f} m and "
                f"{summary.duration_s:.1f} s, before the asked limit (status end_of_track)",
                file=sys.stderr,
            )
        if summary is not None and summary.off_road_events:
            print(f"warning: left the road {summary.off_road_events} time(s)", file=sys.stderr)


def _with_bar(label: str, run: Callable[[_DriveBar], Any]) -> Any:
    """`run(bar)` with a progress bar that is closed whatever happens, the summary's line
    (and an off-road warning) after a finished drive."""
    bar = _DriveBar(label)
    try:
        result = run(bar)
    except BaseException:
        bar.close()
        raise
    bar.close(result.summary)
    return result


def cmd_record(args: argparse.Namespace) -> int:
    from ndst_app.workflows.record import RecordConfig, record

    cfg = RecordConfig(**given(args, RecordConfig))
    result = _with_bar(f"record {cfg.driver}", lambda bar: record(cfg, bar))
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    print(result.path)
    return 0


def cmd_drive(args: argparse.Namespace) -> int:
    from ndst_app.workflows.drive import DriveConfig, drive

    cfg = DriveConfig(**given(args, DriveConfig))
    try:
        result = _with_bar(f"drive {cfg.policy}", lambda bar: drive(cfg, bar))
    except ValueError as e:
        raise UserError(str(e)) from None
    metrics = result.metrics
    keys = (
        "status",
        "distance_m",
        "off_road_events",
        "mean_abs_lateral_offset_m",
        "mean_speed_mps",
        "ay_p95_abs_mps2",
        "dist_to_target_from_standstill_m",
        "curve_exit_dist_to_target_m",
        "guard_interventions",
    )
    for key in keys:
        print(f"{key:<36} {metrics.get(key)}")
    print(result.path)
    return 0


def cmd_metrics(args: argparse.Namespace) -> int:
    from ndst_app.analysis.metrics import session_metrics
    from ndst_app.data.session import Session, SessionError, resolve_session

    path = resolve_session(args.sessions_dir, args.session)
    session = Session.open(path)
    if session.impossible_values:
        # Metrics of impossible numbers would be numbers too (a duration of -29.95 s).
        raise UserError(session.impossible_values[0])
    try:
        metrics = session_metrics(session)
    except SessionError:
        raise
    except (ValueError, ArithmeticError) as e:
        # Damaged values surface deep in the analysis ("math domain error"): name the session.
        raise UserError(f"{path}: {e}") from None
    if args.json:
        print(json.dumps(metrics, indent=1))
    else:
        for key, value in metrics.items():
            if not isinstance(value, dict):
                print(f"{key:<36} {value}")
    return 0


def route_flags(p: argparse.ArgumentParser, cls: type) -> None:
    """Every flag of `cls`, a Route config (RecordConfig, DriveConfig): the track, the
    config's own fields, one limit, at most one target, the start, the seed and the folders.
    `cls(**given(args, cls))` is then the config the user asked for."""
    from ndst_app.workflows.route import Route

    style: dict[str, Any] = {"flags": FLAGS, "arg_types": ARG_TYPES, "metavars": METAVARS}
    style["notes"] = NOTES
    route = {f.name for f in dataclasses.fields(Route)}
    add_config_flags(p, Route, only=("track",), **style)
    add_config_flags(p, cls, skip=route | FOLDERS | NOT_FLAGS.keys(), **style)
    add_config_flags(p.add_mutually_exclusive_group(required=True), Route, only=LIMITS, **style)
    add_config_flags(p.add_mutually_exclusive_group(), Route, only=TARGETS, **style)
    add_config_flags(p, Route, skip={"track", *LIMITS, *TARGETS, *NOT_FLAGS}, **style)
    # Both folders on both commands, so that one `--sessions-dir X --models-dir Y` fits all.
    dirs(p)


def add_parsers(sub: Any) -> None:
    """Add `record`, `drive` and `metrics` to the `ndst-app` subparsers `sub`."""
    from ndst_app.workflows.drive import DriveConfig
    from ndst_app.workflows.record import RecordConfig

    p = sub.add_parser(
        "record",
        help="drive headless with a scripted driver and record a session",
        description="Drive a scripted driver headless (faster than real time) and record a "
        "session. Prints the session folder as the last line. The options are RecordConfig's "
        "fields (ndst_app/workflows/record.py, route.py).",
    )
    route_flags(p, RecordConfig)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "drive",
        help="a headless closed-loop drive of a policy, recorded, with metrics.json",
        description="Drive a policy headless on a track, record it as a session under OUT and "
        "write metrics.json in the session folder (printed as the last line). The options are "
        "DriveConfig's fields (ndst_app/workflows/drive.py, route.py).",
    )
    route_flags(p, DriveConfig)
    p.set_defaults(func=cmd_drive)

    p = sub.add_parser("metrics", help="the drive metrics of a session")
    p.add_argument("session", help="session folder, DRIVER/ID or a unique ID")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    dirs(p)
    p.set_defaults(func=cmd_metrics)
