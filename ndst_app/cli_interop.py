"""`ndst-app view | export | import | exclude`: inspection, interchange and cleaning.

Wired into `ndst_app.cli.build_parser` by `add_parsers(sub, dirs)`. Errors a user can cause
raise ValueError subclasses (InteropError, SessionError, TrackError) with one clear line,
which `cli.main` prints before exiting with code 2.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ndst_app.cliflags import finite_float
from ndst_app.helptext import fill_paragraphs as _text
from ndst_app.interop import EXPORT_FORMATS, IMPORT_FORMATS, InteropError, check_format

__all__ = ["add_parsers", "port_type"]


def port_type(lowest: int = 1) -> Callable[[str], int]:
    """An argparse type for a TCP port in lowest..65535 (0 lets the server pick one).

    Checked while parsing: a port out of range used to reach viser's thread, which died
    with OverflowError while the process waited forever.
    """

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a port number, got '{text}'") from None
        if not lowest <= v <= 65535:
            raise argparse.ArgumentTypeError(f"a port is {lowest}-65535, got {text}")
        return v

    return parse


_port = port_type(1)


_seconds = finite_float  # a time in seconds: any finite number (t_s may start below 0)


# Unix seconds up to the year 2286: there a float still resolves microseconds, so the rows'
# times stay apart and `import` reads the export back (1e308 + t_s is 1e308 for every row).
MAX_EPOCH_S = 1e10


def _epoch(text: str) -> float:
    v = _seconds(text)
    if not 0 <= v <= MAX_EPOCH_S:
        raise argparse.ArgumentTypeError(f"must be Unix seconds in 0..{MAX_EPOCH_S:g}, got {text}")
    return v


def _bar(label: str) -> tuple[Callable[[int, int], None], Callable[[], None]]:
    from ndst_app.progress import ProgressBar

    state: dict[str, Any] = {}

    def update(done: int, total: int) -> None:
        if "bar" not in state:
            state["bar"] = ProgressBar(total, label=label, unit=" rows")
        state["bar"].done = done
        if done < total:  # close() draws the final state, once
            state["bar"].update(done)

    def close() -> None:
        if "bar" in state:
            state["bar"].close()

    return update, close


# -- view ---------------------------------------------------------------------------------------
def cmd_view(args: argparse.Namespace) -> int:
    from ndst_app.data.session import resolve_session
    from ndst_app.interop.rerun_view import view_session

    path = resolve_session(args.sessions_dir, args.session)
    counts = view_session(
        path,
        save=args.save,
        web_port=args.port if args.web else None,
        images=not args.no_images,
        open_browser=not args.no_browser,
    )
    if args.save is not None:
        print(f"{sum(counts.values())} values on {len(counts)} series and streams")
        print(args.save)
    return 0


# -- export -------------------------------------------------------------------------------------
def cmd_export(args: argparse.Namespace) -> int:
    from ndst_app.data.session import resolve_session

    fmt = check_format(args.format, EXPORT_FORMATS, "export")
    paths = [resolve_session(args.sessions_dir, ref) for ref in args.session]
    if fmt == "oscar":
        from ndst_app.interop.oscar import export_oscar

        if len(paths) != 1:
            raise InteropError(
                "--format oscar takes one session (its CSV and frames share one folder): "
                "run it once per session"
            )
        if args.task is not None or args.images is not None or args.include_excluded:
            raise InteropError("--task, --images and --include-excluded are for --format lerobot")
        result = export_oscar(paths[0], args.out, args.start_epoch)
        print(f"wrote {result.rows} rows and {result.images} frames (authors' 15-column CSV)")
        print(result.csv_path)
        return 0
    from ndst_app.interop.lerobot import export_lerobot

    if args.start_epoch is not None:
        raise InteropError("--start-epoch is for --format oscar")
    update, close = _bar("export")
    try:
        result = export_lerobot(
            paths,
            args.out,
            task=args.task,
            include_excluded=args.include_excluded,
            images=args.images or "both",
            progress=update,
        )
    finally:
        close()
    for line in result.report():
        print(line)
    print(result.out_dir)
    return 0


# -- import -------------------------------------------------------------------------------------
def cmd_import(args: argparse.Namespace) -> int:
    check_format(args.format, IMPORT_FORMATS, "import")
    from ndst_app.interop.oscar import import_oscar

    update, close = _bar("import")
    try:
        result = import_oscar(
            args.csv,
            args.sessions_dir,
            args.driver,
            images_dir=args.images,
            track=args.track,
            session_id=args.session_id,
            allow_truncated=args.allow_truncated,
            progress=update,
        )
    finally:
        close()
    for line in result.report():
        print(line)
    print(result.path)
    return 0


# -- exclude ------------------------------------------------------------------------------------
def cmd_exclude(args: argparse.Namespace) -> int:
    from ndst_app.data.session import Session, resolve_session
    from ndst_app.interop import cleaning

    has_range = args.from_s is not None or args.to_s is not None
    if has_range and (args.from_s is None or args.to_s is None):
        raise InteropError("--from and --to go together")
    if has_range and args.all:
        raise InteropError("use either --from/--to or --all")
    paths = [resolve_session(args.sessions_dir, ref) for ref in args.session]
    for path in paths:
        if has_range and args.clear:
            state = cleaning.include_range(path, args.from_s, args.to_s)
        elif has_range:
            state = cleaning.exclude_range(path, args.from_s, args.to_s)
        elif args.all:
            state = cleaning.exclude_session(path, not args.clear)
        elif args.clear:
            state = cleaning.clear_exclusions(path)
        else:
            state = cleaning.exclusion_state(Session.open(path))
        print(state.describe())
    return 0


# -- wiring -------------------------------------------------------------------------------------
_SESSION_HELP = "session folder, DRIVER/ID or a unique ID"


def add_parsers(sub: Any, dirs: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add `view`, `export`, `import` and `exclude` to the `ndst-app` subparsers `sub`;
    `dirs` adds --sessions-dir/--models-dir to a parser."""
    fmt = argparse.RawDescriptionHelpFormatter

    p = sub.add_parser(
        "view",
        help="show a session in Rerun (or save it as an .rrd)",
        formatter_class=fmt,
        description=_text(
            "Show a session in the Rerun viewer: the camera frames; steering, throttle and "
            "brake as separate series for the driver, the BDM and the PB; speed and target; "
            "ax and ay and a G-G scatter; the car's path on a top-down map of the track.",
            "Without --save or --web it spawns the native viewer (needs a display).",
        ),
        epilog="examples:\n"
        "  ndst-app view alice/20250101-120000-ab12\n"
        "  ndst-app view 20250101-120000-ab12 --save drive.rrd   # then: rerun drive.rrd\n"
        "  ndst-app view alice/20250101-120000-ab12 --web --port 9090",
    )
    p.add_argument("session", metavar="SESSION", help=_SESSION_HELP)
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--save", type=Path, metavar="FILE.rrd", help="write a Rerun recording instead of viewing"
    )
    where.add_argument(
        "--web",
        action="store_true",
        help="serve Rerun's web viewer (for machines without a display); Ctrl-C stops it",
    )
    p.add_argument("--port", type=_port, default=9090, help="web viewer port with --web (9090)")
    p.add_argument("--no-browser", action="store_true", help="with --web: do not open a browser")
    p.add_argument(
        "--no-images", action="store_true", help="leave the camera frames out (a smaller .rrd)"
    )
    dirs(p)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser(
        "export",
        help="export sessions as the authors' CSV (oscar) or a LeRobot-style dataset",
        formatter_class=fmt,
        description=_text(
            "Export sessions to a format other tools read.",
            "--format oscar (one session): OUT/<session-id>.csv in the NDST authors' 15-column "
            "format (image_fname, steering_angle, throttle, brake, linux_time, vel, vel_x, "
            "vel_y, vel_z, accel_x, accel_y, pos_x, pos_y, pos_z, goal_vel; no header) with the "
            "JPEG frames copied beside it. Velocities and positions are world-frame, vel_z and "
            "pos_z 0, accel_x the longitudinal acceleration and accel_y the yaw rate (as in the "
            "authors' collector), goal_vel the target speed, linux_time the start epoch plus "
            "t_s.",
            "--format lerobot (one or more sessions): a LeRobotDataset v2.1-style folder: "
            "meta/info.json (fps, features), meta/episodes.jsonl, tasks.jsonl, stats, and "
            "data/chunk-000/episode_NNNNNN.parquet with observation.state, action (steering, "
            "throttle, brake), timestamp and indices, and the frames as "
            "observation.images.front (dtype image, JPEG; not MP4 video). Each unbroken "
            "stretch of rows used for training is an episode: excluded ranges split sessions, "
            "excluded sessions are left out.",
        ),
        epilog="examples:\n"
        "  ndst-app export alice/20250101-120000-ab12 --format oscar --out exports/oscar\n"
        "  ndst-app export ID1 ID2 --format lerobot --out exports/alice-lerobot",
    )
    p.add_argument("session", nargs="+", metavar="SESSION", help=_SESSION_HELP)
    p.add_argument(
        "--format", required=True, metavar="FORMAT", help=f"{' or '.join(EXPORT_FORMATS)}"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--start-epoch",
        type=_epoch,
        metavar="S",
        help="oscar: linux_time of the first row, Unix seconds (default: the session's "
        "creation time)",
    )
    p.add_argument(
        "--task",
        metavar="TEXT",
        help="lerobot: the task text of every episode (default: 'drive in the style of "
        "DRIVER', one task per driver)",
    )
    p.add_argument(
        "--images",
        choices=("both", "embedded", "files"),
        help="lerobot: frames embedded in the parquet files, as JPEG files under images/, "
        "or both (default)",
    )
    p.add_argument(
        "--include-excluded",
        action="store_true",
        help="lerobot: keep rows and sessions excluded from training",
    )
    dirs(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser(
        "import",
        help="import the authors' CSV (oscar) as a session",
        formatter_class=fmt,
        description=_text(
            "Import a recording in the NDST authors' 15-column CSV format as a session of "
            "DRIVER (source human). Tolerated: no header (or one), repeated image names, "
            "throttle or brake above 1 (clipped to [0, 1], steering to [-1, 1]; the clipped "
            "rows are counted in the output).",
            "Recovered: t_s from linux_time, the rate from the median time step, speed from "
            "vel, heading from the velocity direction, body-frame vx/vy by rotating the world "
            "velocity into it (sideslip is not in the format: vy is about 0), yaw rate from "
            "accel_y (the authors' quirk) or from the heading, ax from accel_x or from the "
            "speed, ay = speed x yaw rate, station and lateral offset by projection onto "
            "--track (NaN without one).",
            "Without --images, or when no image file is found, the session is telemetry-only: "
            "it can be viewed and exported, and personalize refuses it. Prints the session "
            "folder as the last line.",
        ),
        epilog="example:\n"
        "  ndst-app import --format oscar run.csv --images run/ --driver authors-a "
        "--track ndst-train",
    )
    p.add_argument("csv", type=Path, metavar="CSV", help="the authors' CSV file")
    p.add_argument("--format", required=True, metavar="FORMAT", help=" or ".join(IMPORT_FORMATS))
    p.add_argument("--driver", required=True, help="driver name for the new session")
    p.add_argument(
        "--images", type=Path, metavar="DIR", help="folder holding the files named in the CSV"
    )
    p.add_argument(
        "--track", help="bundled track name or track file: fills station and lateral offset"
    )
    p.add_argument("--session-id", metavar="ID", help="id of the new session (default: new)")
    p.add_argument(
        "--allow-truncated",
        action="store_true",
        help="drop a truncated last line instead of failing",
    )
    dirs(p)
    p.set_defaults(func=cmd_import)

    p = sub.add_parser(
        "exclude",
        help="leave a time range or whole sessions out of training (nothing is deleted)",
        formatter_class=fmt,
        description=_text(
            "Mark what personalize must not learn from, without deleting anything. The marks "
            "live in the session's meta.json; personalize skips excluded sessions and reports "
            "the rows it left out; `export --format lerobot` leaves them out too.",
            "  --from A --to B           exclude the rows with A <= t_s <= B (merged)\n"
            "  --all                     exclude the whole session\n"
            "  --clear                   remove every mark\n"
            "  --clear --from A --to B   take that range back in\n"
            "  --clear --all             un-exclude the session (its ranges stay)\n"
            "  (no option)               show the marks",
        ),
        epilog="examples:\n"
        "  ndst-app exclude alice/20250101-120000-ab12 --from 42.5 --to 51\n"
        "  ndst-app exclude ID1 ID2 --all\n"
        "  ndst-app exclude ID1 --clear",
    )
    p.add_argument("session", nargs="+", metavar="SESSION", help=_SESSION_HELP)
    p.add_argument("--from", dest="from_s", type=_seconds, metavar="S", help="start, t_s seconds")
    p.add_argument("--to", dest="to_s", type=_seconds, metavar="S", help="end, t_s seconds")
    p.add_argument("--all", action="store_true", help="the whole session")
    p.add_argument("--clear", action="store_true", help="remove marks instead of adding them")
    dirs(p)
    p.set_defaults(func=cmd_exclude)
