"""`ndst-app` and its subcommands. One subcommand per step of the workflow; the steps'
parsers live in cli_drive (record, drive, metrics), cli_train (train-baseline, personalize),
cli_interop (view, export, import, exclude) and cli_reproduce (reproduce, compare).

Errors a user can cause (a bad name, a missing file, a bad option) end in one clear line on
stderr and exit code 2; nothing here prints a traceback for them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from ndst_app import __version__
from ndst_app.cli_args import UserError, dirs, positive

_dirs = dirs  # the name tests and older callers use


# -- listings ---------------------------------------------------------------------------------
def _session_row(s) -> dict:
    m = s.meta
    return {
        "driver": m.driver,
        "session": m.session_id,
        "track": m.track,
        "source": m.source,
        "duration_s": round(m.duration_s, 1),
        "frames": m.frame_count,
        "complete": m.complete,
        "path": str(s.path),
        # Missing or symlinked frames are damage, not crash debris: the user must see them.
        "problems": [p for p in (s.frames_problem,) if p is not None],
    }


def _damaged_row(b) -> dict:
    return {
        "driver": b.path.parent.name,
        "session": b.path.name,
        "path": str(b.path),
        "damaged": b.error,
    }


def cmd_sessions(args: argparse.Namespace) -> int:
    from ndst_app.data.session import scan_sessions

    # One damaged folder is listed as such; it never hides the others.
    sessions, broken = scan_sessions(args.sessions_dir, args.driver)
    rows = [_session_row(s) for s in sessions]
    damaged = [_damaged_row(b) for b in broken]
    if args.json:
        print(json.dumps(rows + damaged, indent=1))
        return 0
    if not rows and not damaged:
        print(f"no sessions in {args.sessions_dir}")
        return 0
    print(
        f"{'driver':<16} {'session':<22} {'track':<14} {'source':<9} {'dur_s':>7} "
        f"{'frames':>7} complete"
    )
    for r in rows:
        print(
            f"{r['driver']:<16} {r['session']:<22} {r['track'][:14]:<14} {r['source']:<9} "
            f"{r['duration_s']:>7.1f} {r['frames']:>7} {'yes' if r['complete'] else 'NO'}"
        )
        for problem in r["problems"]:
            print(f"  damaged: {problem}")
    for d in damaged:
        print(f"{d['driver']:<16} {d['session']:<22} DAMAGED: {d['damaged']}")
    return 0


def cmd_tracks(args: argparse.Namespace) -> int:
    from ndst_app.sim.track import bundled_track_names, load_track

    rows = [load_track(n).summary() for n in bundled_track_names()]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'name':<15} {'length_m':>9} {'closed':>6} {'curves':>6} {'min_radius_m':>12}")
    for r in rows:
        radius = "-" if r["min_radius_m"] is None else f"{r['min_radius_m']:.0f}"
        print(
            f"{r['name']:<15} {r['length_m']:>9.0f} {str(r['closed']).lower():>6} "
            f"{r['curves']:>6} {radius:>12}"
        )
    return 0


# -- bench ------------------------------------------------------------------------------------
def cmd_bench(args: argparse.Namespace) -> int:
    from ndst_app.benches import run_bench

    results = run_bench(args.track, quick=args.quick)
    if args.personalize:
        from ndst_app.benches import bench_personalize

        results |= bench_personalize(args.models_dir, args.take)
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for key, value in results.items():
            print(f"{key:<40} {value:>10.3f}" if isinstance(value, float) else f"{key:<40} {value}")
    return 0


# -- serve ------------------------------------------------------------------------------------
def cmd_serve(args: argparse.Namespace) -> int:
    from ndst_app.app.address import bind_problem

    # Before importing viser and the simulator: a bad --host fails in a fraction of a second.
    problem = bind_problem(args.host, args.port)
    if problem is not None:
        raise UserError(problem)
    from ndst_app.app.server import serve

    return serve(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ndst-app",
        description="Neural Driving Style Transfer: record your driving, personalize a "
        "vision-based driving model, watch it drive like you. Without a subcommand: serve.",
    )
    parser.add_argument("--version", action="version", version=f"ndst-app {__version__}")
    sub = parser.add_subparsers(dest="command")
    from ndst_app.cli_interop import port_type

    p = sub.add_parser("serve", help="the browser GUI (the default command)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=port_type(0), default=8080, help="port (8080; 0: any free)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    p.add_argument(
        "--input-timeout",
        type=positive(float),
        default=0.35,
        metavar="SECONDS",
        help="dead-man stop: the car brakes when the driving tab sends nothing for this long "
        "(0.35; it waits longer, up to 3 s, for a tab whose messages come late)",
    )
    p.add_argument(
        "--rerun",
        choices=("web", "spawn", "save"),
        default="web",
        help="where the 'Log to Rerun' switch sends a live drive: Rerun's web viewer on "
        "--rerun-port (default), the native viewer (spawn), or an .rrd file in runs/rerun (save)",
    )
    p.add_argument(
        "--rerun-port", type=port_type(1), default=9090, help="Rerun web viewer port (9090)"
    )
    dirs(p)
    p.set_defaults(func=cmd_serve)
    from ndst_app.cli_drive import add_parsers as add_drive_parsers
    from ndst_app.cli_train import add_parsers as add_train_parsers

    add_drive_parsers(sub)
    add_train_parsers(sub)

    p = sub.add_parser("sessions", help="list recorded sessions")
    p.add_argument("--driver", help="only this driver's sessions")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    dirs(p)
    p.set_defaults(func=cmd_sessions)

    from ndst_app.cli_interop import add_parsers
    from ndst_app.cli_reproduce import add_parsers as add_reproduce_parsers

    add_parsers(sub, dirs)
    add_reproduce_parsers(sub, dirs)

    p = sub.add_parser("tracks", help="list the bundled tracks")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_tracks)

    p = sub.add_parser(
        "bench", help="speed figures: physics, render, control steps per second (no pass/fail)"
    )
    p.add_argument("--track", default="circuit-train", help="track to bench on")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.add_argument(
        "--personalize",
        action="store_true",
        help="also time personalize end to end on a 5-minute take, 1 and 2 threads, the "
        "look-ahead + retrain-all-rows recipe (needs MODELS/baseline; 2-6 min)",
    )
    p.add_argument(
        "--take",
        type=Path,
        metavar="SESSION",
        help="with --personalize: this session folder (SESSIONS/DRIVER/ID) instead of recording "
        "a 5-minute take in a temporary folder first (~2 min more)",
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")
    dirs(p)
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        args = parser.parse_args(["serve", *(argv or sys.argv[1:])])
    from ndst_app.data.names import InvalidNameError
    from ndst_app.data.session import SessionError
    from ndst_app.sim.track import TrackError

    try:
        code = args.func(args)
        # Inside the try: with `| head`, the broken pipe shows on this flush, not on print.
        sys.stdout.flush()
        return code
    except (UserError, InvalidNameError, SessionError, TrackError, ValueError) as e:
        print(f"ndst-app {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FileExistsError as e:
        print(f"ndst-app {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ndst-app {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return _broken_pipe()
    except OSError as e:
        # A full disk or an unwritable folder: one line naming the file, not a traceback.
        where = f"{e.filename}: " if e.filename else ""
        print(f"ndst-app {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2


def _broken_pipe() -> int:
    """`ndst-app sessions | head`: the reader left, which is not an error of ours.

    The recipe of the Python docs (signal module, "Note on SIGPIPE"): point stdout at
    devnull so the interpreter's final flush does not raise again, and exit as a process
    killed by SIGPIPE would (128 + 13).
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 141


if __name__ == "__main__":
    sys.exit(main())
