"""`ndst-app record | drive | metrics`: headless drives, recorded as sessions, and their
metrics. Thin adapters over `ndst_app.workflows.record` and `ndst_app.workflows.drive`."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ndst_app.cli_args import UserError, dirs, finite, limit_and_target_args
from ndst_app.limits import NO_PROGRESS_M

__all__ = ["add_parsers", "cmd_drive", "cmd_metrics", "cmd_record"]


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


def _route(args: argparse.Namespace) -> dict[str, Any]:
    """What `record` and `drive` share: the track, the limit, the target, the start, the seed
    (RecordConfig's and DriveConfig's field names)."""
    return {
        "track": args.track,
        "duration_s": args.duration,
        "laps": args.laps,
        "distance_m": args.distance,
        "target_speed_mps": args.target_speed,
        "target_profile": args.target_profile,
        "start_station_m": args.start_station,
        "start_speed_mps": args.start_speed,
        "seed": args.seed,
    }


def cmd_record(args: argparse.Namespace) -> int:
    from ndst_app.workflows.record import RecordConfig, record

    cfg = RecordConfig(
        driver=args.driver,
        autodrive=args.autodrive,
        sessions_dir=args.sessions_dir,
        dart_sigma=args.dart,
        **_route(args),
    )
    result = _with_bar(f"record {args.driver}", lambda bar: record(cfg, bar))
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    print(result.path)
    return 0


def cmd_drive(args: argparse.Namespace) -> int:
    from ndst_app.workflows.drive import DriveConfig, drive

    cfg = DriveConfig(
        policy=args.policy,
        out_dir=args.out,
        models_dir=args.models_dir,
        pb=args.pb,
        noise_sigma=args.noise,
        **_route(args),
    )
    try:
        result = _with_bar(f"drive {args.policy}", lambda bar: drive(cfg, bar))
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


def add_parsers(sub: Any) -> None:
    """Add `record`, `drive` and `metrics` to the `ndst-app` subparsers `sub`."""
    p = sub.add_parser(
        "record",
        help="drive headless with a scripted driver and record a session",
        description="Drive a scripted driver headless (faster than real time) and record a "
        "session. Prints the session folder as the last line.",
    )
    p.add_argument("--driver", required=True, help="driver name (letters, digits, _ . -)")
    p.add_argument("--track", required=True, help="bundled track name or path to a track file")
    p.add_argument(
        "--autodrive",
        required=True,
        metavar="SPEC",
        help="PRESET or PRESET:key=value,... with PRESET standard|style-a|style-b and keys "
        "accel, decel, jerk, curve_ay, noise, ... e.g. style-b:accel=1.4,decel=2.5; or a "
        "keyboard persona persona:NAME[:key=value,...] with NAME calm|sporty, e.g. "
        "persona:calm:throttle_duty=0.3 (docs/personas.md)",
    )
    limit_and_target_args(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the driver's noise (0)")
    p.add_argument(
        "--dart",
        type=finite,
        default=0.0,
        metavar="SIGMA",
        help="DART: correlated steering disturbance (fraction of full lock, e.g. 0.05); the "
        "recorded label stays the clean command",
    )
    p.add_argument("--start-station", type=finite, default=0.0, metavar="M", help="start station")
    p.add_argument("--start-speed", type=finite, default=0.0, metavar="V", help="start speed, m/s")
    dirs(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "drive",
        help="a headless closed-loop drive of a policy, recorded, with metrics.json",
        description="Drive a policy headless on a track, record it as a session under OUT and "
        "write metrics.json in the session folder (printed as the last line).",
    )
    p.add_argument("--track", required=True, help="bundled track name or path to a track file")
    p.add_argument(
        "--policy",
        required=True,
        help="baseline | personal:NAME[/ID] | scripted:SPEC (a style or persona:NAME[:k=v,...])",
    )
    p.add_argument("--pb", choices=("on", "off"), help="personal policies: PB on (default) or off")
    limit_and_target_args(p)
    p.add_argument("--start-speed", type=finite, default=0.0, metavar="V", help="m/s (0)")
    p.add_argument("--start-station", type=finite, default=0.0, metavar="M", help="start station")
    p.add_argument(
        "--noise",
        type=finite,
        default=0.0,
        metavar="SIGMA",
        help="correlated steering noise injected while driving (fraction of full lock)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    p.add_argument("--out", type=Path, required=True, help="folder for the drive's session")
    dirs(p)
    p.set_defaults(func=cmd_drive)

    p = sub.add_parser("metrics", help="the drive metrics of a session")
    p.add_argument("session", help="session folder, DRIVER/ID or a unique ID")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    dirs(p)
    p.set_defaults(func=cmd_metrics)
