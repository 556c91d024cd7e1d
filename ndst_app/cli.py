"""`ndst-app` and its subcommands. One subcommand per step of the workflow.

Errors a user can cause (a bad name, a missing file, a bad option) end in one clear line on
stderr and exit code 2; nothing here prints a traceback for them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from ndst_app import __version__


class UserError(Exception):
    """A problem with the user's input, reported as one line."""


def _positive(kind: type):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return v

    return parse


def _finite(text: str) -> float:
    """A float option that must be a real number: `nan` or `inf` would run a drive of NaNs."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return v


def _dirs(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--sessions-dir", type=Path, default=Path("sessions"), help="recordings (./sessions)"
    )
    p.add_argument("--models-dir", type=Path, default=Path("models"), help="models (./models)")


# -- record and drive -------------------------------------------------------------------------
def _drive_setup(args: argparse.Namespace):
    """Track, target profile and stop rule shared by `record` and `drive`."""
    from ndst_app.recording import StopRule
    from ndst_app.sim.targets import parse_target_profile
    from ndst_app.sim.track import load_track

    track = load_track(args.track)
    if args.laps is not None and not track.closed:
        raise UserError(f"track '{track.name}' is open: use --duration or --distance, not --laps")
    profile = parse_target_profile(
        args.target_profile, track, args.target_speed, args.start_station
    )
    stop = StopRule(duration_s=args.duration, laps=args.laps, distance_m=args.distance)
    # A guided take names its seed, so that the session says which programme it followed.
    target = (
        getattr(profile, "spec", None)
        or args.target_profile
        or (f"constant:{args.target_speed}" if args.target_speed is not None else "track")
    )
    for note in getattr(profile, "notes", ()):
        print(f"note: {note}", file=sys.stderr)
    extra = {
        "seed": args.seed,
        "target_profile": target,
        "start_station_m": args.start_station,
        "start_speed_mps": args.start_speed,
    }
    return track, profile, stop, extra


def _run_headless(args, out_dir: Path, label: str, source: str, make, extra: dict, noise: float):
    from ndst_app.progress import ProgressBar
    from ndst_app.recording import record_headless

    track, profile, stop, common = _drive_setup(args)
    bar = ProgressBar(100, label=f"{args.command} {label}", unit="%")
    summary = record_headless(
        track,
        str(args.track),
        profile,
        stop,
        make,
        out_dir,
        label,
        source,
        common | extra,
        start_station_m=args.start_station,
        start_speed_mps=args.start_speed,
        noise_sigma=noise,
        noise_seed=args.seed + 7,
        progress=lambda f, obs: bar.update(f * 100, f"{obs.speed_mps:4.1f} m/s"),
    )
    bar.close(f"{summary.frames} frames, {summary.distance_m:.0f} m")
    if summary.off_road_events:
        print(f"warning: left the road {summary.off_road_events} time(s)", file=sys.stderr)
    return summary


def cmd_record(args: argparse.Namespace) -> int:
    from ndst_app.data.names import validate_driver_name
    from ndst_app.drivers.autodrive import make_autodriver, validate_autodrive
    from ndst_app.sim.track import load_track

    driver_name = validate_driver_name(args.driver)
    validate_autodrive(args.autodrive)
    track = load_track(args.track)
    described: dict = {}

    def make(config):
        driver = make_autodriver(args.autodrive, track, config.vehicle, config.dt_s, args.seed)
        described.update(driver.describe())
        return driver, None

    extra = {"autodrive": args.autodrive, "driver_model": described, "dart_sigma": args.dart}
    summary = _run_headless(
        args, args.sessions_dir, driver_name, "scripted", make, extra, args.dart
    )
    print(summary.path)
    return 0


def cmd_drive(args: argparse.Namespace) -> int:
    from ndst_app.progress import ProgressBar
    from ndst_app.workflows.drive import DriveConfig, drive

    cfg = DriveConfig(
        track=args.track,
        policy=args.policy,
        out_dir=args.out,
        models_dir=args.models_dir,
        duration_s=args.duration,
        laps=args.laps,
        distance_m=args.distance,
        target_speed_mps=args.target_speed,
        target_profile=args.target_profile,
        start_station_m=args.start_station,
        start_speed_mps=args.start_speed,
        pb=args.pb,
        noise_sigma=args.noise,
        seed=args.seed,
    )
    bar = ProgressBar(100, label=f"drive {args.policy}", unit="%")
    try:
        result = drive(cfg, lambda f, obs: bar.update(f * 100, f"{obs.speed_mps:4.1f} m/s"))
    except ValueError as e:
        bar.close()
        raise UserError(str(e)) from None
    bar.close(f"{result.summary.frames} frames, {result.summary.distance_m:.0f} m")
    if result.summary.off_road_events:
        print(f"warning: left the road {result.summary.off_road_events} time(s)", file=sys.stderr)
    metrics = result.metrics
    keys = (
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


# -- train-baseline ---------------------------------------------------------------------------
def cmd_train_baseline(args: argparse.Namespace) -> int:
    from ndst_app.baseline import BaselineRecipe, generate_baseline_data, train_baseline
    from ndst_app.nn.train import TrainConfig
    from ndst_app.progress import ProgressBar

    recipe = None
    if args.generate:
        recipe = BaselineRecipe(samples=args.generate, seed=args.seed)
        bar = ProgressBar(recipe.episodes, label="generate", unit=" episodes")
        results = generate_baseline_data(
            recipe, args.data, args.workers, lambda d, n: bar.update(d)
        )
        bar.close(f"{sum(r[1] for r in results)} frames in {args.data}")
    cfg = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        patience_epochs=args.patience,
        val_fraction=args.val_fraction,
        seed=args.seed,
        num_threads=args.threads,
    )
    bar = None

    def progress(p) -> None:
        nonlocal bar
        if p.stage != "train":
            return
        if bar is None or bar.label != f"epoch {p.epoch}/{p.epochs}":
            if bar is not None:
                bar.close()
            bar = ProgressBar(p.batches, label=f"epoch {p.epoch}/{p.epochs}", unit=" batches")
        val = "-" if p.val_loss is None else f"{p.val_loss:.4f}"
        loss = "-" if p.train_loss is None else f"{p.train_loss:.4f}"
        bar.update(p.batch, f"train {loss} val {val} {p.samples_per_s:.0f}/s")

    result = train_baseline(args.data, args.out, cfg, recipe, args.resume, progress, log=print)
    if bar is not None:
        bar.close()
    for i, h in enumerate(result["history"], 1):
        print(f"epoch {i}: train {h['train_loss']:.5f} val {h['val_loss']:.5f}")
    print(f"best val {result['best_val_loss']:.5f} at epoch {result['best_epoch']}")
    print(result["model_path"])
    return 0


# -- personalize ------------------------------------------------------------------------------
def cmd_personalize(args: argparse.Namespace) -> int:
    from ndst_app.personalize import PersonalizeConfig, personalize
    from ndst_app.progress import ProgressBar

    given = {
        "lookahead": args.lookahead,
        "retrain_all_rows": args.retrain_all_rows,
        "waits_target_zero": args.waits_target_zero,
        "envelope": args.envelope,
        "pedal_window_s": args.pedal_window,
    }
    make = PersonalizeConfig.paper if args.paper else PersonalizeConfig
    try:
        cfg = make(
            epochs=args.epochs,
            patience_epochs=args.patience,
            lr=args.lr,
            threads=args.threads,
            seed=args.seed,
            longitudinal_scale=args.longitudinal_scale,
            head_refit=not args.no_head_refit,
            **{k: v for k, v in given.items() if v is not None},
        )
    except ValueError as e:
        raise UserError(str(e)) from None
    bars: dict[str, ProgressBar] = {}

    def progress(p) -> None:
        key = "features" if p.stage == "features" else f"epoch {p.epoch}/{p.epochs}"
        if key not in bars:
            for b in bars.values():
                b.close()
            bars.clear()
            bars[key] = ProgressBar(p.batches, label=key, unit=" batches")
        note = "" if p.val_loss is None else f"val {p.val_loss:.4f}"
        bars[key].update(p.batch, note)

    result = personalize(
        args.driver, args.sessions_dir, args.models_dir, cfg, args.session or None, progress
    )
    for b in bars.values():
        b.close()
    for i, h in enumerate(result["history"], 1):
        print(f"epoch {i}: train {h['train_loss']:.5f} val {h['val_loss']:.5f}")
    if result.get("model_dir") is None:
        raise UserError("training stopped before the first validation: no model was saved")
    print(
        f"best val {result['best_val_loss']:.5f} at epoch {result['best_epoch']}, "
        f"{result['wall_s']:.0f} s"
    )
    refit = result.get("head_refit")
    if refit:
        print(
            f"head refit (dropout off): val {refit['val_loss_before']:.5f} -> "
            f"{refit['val_loss_after']:.5f}, " + ("kept" if refit["kept"] else "not kept")
        )
    print(result["model_dir"])
    return 0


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
    from ndst_app.bench import run_bench

    results = run_bench(args.track, quick=args.quick)
    if args.personalize:
        from ndst_app.bench import bench_personalize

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


def _limit_and_target_args(p: argparse.ArgumentParser) -> None:
    limit = p.add_mutually_exclusive_group(required=True)
    limit.add_argument("--duration", type=_positive(float), metavar="S", help="seconds to drive")
    limit.add_argument("--laps", type=_positive(int), metavar="N", help="laps of a closed track")
    limit.add_argument("--distance", type=_positive(float), metavar="M", help="metres to drive")
    target = p.add_mutually_exclusive_group()
    target.add_argument(
        "--target-speed",
        type=float,
        metavar="V",
        help="constant target speed, m/s (default: the track's speed zones, else 20)",
    )
    target.add_argument(
        "--target-profile",
        metavar="random[:SEED]|guided[:SEED]",
        help="random: targets of 12-30 m/s in 200-450 m zones (a fifth: 2-4 km at 28-34 m/s), "
        "with stops and launches; guided: the guided take's programme laid over the track "
        "(fast stretches before the long straights, stops on straights, zones of 12-25 m/s)",
    )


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
        type=_positive(float),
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
    _dirs(p)
    p.set_defaults(func=cmd_serve)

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
    _limit_and_target_args(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the driver's noise (0)")
    p.add_argument(
        "--dart",
        type=_finite,
        default=0.0,
        metavar="SIGMA",
        help="DART: correlated steering disturbance (fraction of full lock, e.g. 0.05); the "
        "recorded label stays the clean command",
    )
    p.add_argument("--start-station", type=_finite, default=0.0, metavar="M", help="start station")
    p.add_argument("--start-speed", type=_finite, default=0.0, metavar="V", help="start speed, m/s")
    _dirs(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "train-baseline",
        help="generate the baseline's data and train the BDM",
        description="Train the Baseline Driving Model on scripted sessions of the training "
        "tracks (ndst-train, circuit-train). With --generate N the data set is recorded first "
        "(episodes already complete are kept, so an interrupted generation resumes).",
    )
    p.add_argument(
        "--data",
        type=Path,
        default=Path("runs/baseline-data"),
        help="sessions to train on (runs/baseline-data)",
    )
    p.add_argument("--generate", type=_positive(int), metavar="N", help="first record N samples")
    p.add_argument("--out", type=Path, required=True, help="model folder to write")
    p.add_argument("--epochs", type=_positive(int), default=12, help="maximum epochs (12)")
    p.add_argument("--patience", type=_positive(int), default=4, help="early-stopping patience (4)")
    p.add_argument("--batch-size", type=_positive(int), default=64, help="batch size (64)")
    p.add_argument("--lr", type=_positive(float), default=1e-4, help="Adam learning rate (1e-4)")
    p.add_argument("--val-fraction", type=float, default=0.1, help="validation share (0.1)")
    p.add_argument("--threads", type=_positive(int), default=2, help="torch threads (2)")
    p.add_argument("--workers", type=_positive(int), default=2, help="generation processes (2)")
    p.add_argument("--seed", type=int, default=0, help="data and training seed (0)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.set_defaults(func=cmd_train_baseline)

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
    _limit_and_target_args(p)
    p.add_argument("--start-speed", type=float, default=0.0, metavar="V", help="m/s (0)")
    p.add_argument("--start-station", type=float, default=0.0, metavar="M", help="start station")
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="correlated steering noise injected while driving (fraction of full lock)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    p.add_argument("--out", type=Path, required=True, help="folder for the drive's session")
    _dirs(p)
    p.set_defaults(func=cmd_drive)

    p = sub.add_parser("metrics", help="the drive metrics of a session")
    p.add_argument("session", help="session folder, DRIVER/ID or a unique ID")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    _dirs(p)
    p.set_defaults(func=cmd_metrics)

    p = sub.add_parser(
        "personalize",
        help="train a driver's Personalized Block on the frozen baseline",
        description="Train a PB on the driver's complete sessions (human or scripted) on top of "
        "the frozen BDM in MODELS/baseline; save it in MODELS/personal/DRIVER/<id>/ (printed "
        "as the last line). Reports the data's coverage first and names the gaps.",
    )
    p.add_argument("--driver", required=True, help="driver name")
    p.add_argument(
        "--session", action="append", metavar="ID", help="only this session (repeatable)"
    )
    p.add_argument("--epochs", type=_positive(int), default=40, help="maximum epochs (40)")
    p.add_argument("--patience", type=_positive(int), default=6, help="early stopping (6)")
    p.add_argument("--lr", type=_positive(float), default=1e-4, help="learning rate (1e-4)")
    p.add_argument("--threads", type=_positive(int), default=2, help="torch threads (2)")
    p.add_argument("--seed", type=int, default=0, help="seed (0)")
    p.add_argument(
        "--longitudinal-scale",
        type=_positive(float),
        default=1.0,
        metavar="K",
        help="option: weigh the throttle and brake targets K times more in the PB's loss "
        "(1 = the authors' scaling; docs/results.md has its measured effect)",
    )
    p.add_argument(
        "--no-head-refit",
        action="store_true",
        help="keep the trained output layer as it is (default: refit it by least squares "
        "with dropout off, kept if the validation loss improves)",
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's method: four PB inputs, one training run, the recorded labels, no "
        "envelope (the flags below still change single parts)",
    )
    recipe = [
        ("lookahead", "the PB's fifth input, the road's curvature 400 m ahead (track map)"),
        (
            "retrain-all-rows",
            "once early stopping has chosen the epoch count, train again on "
            "every row, the validation chunks too",
        ),
        ("waits-target-zero", "the driver's own stops under a target > 0 train with target 0"),
        ("envelope", "measure the driver's envelope into the card; driving keeps the PB in it"),
    ]
    for flag, what in recipe:
        p.add_argument(
            f"--{flag}",
            action=argparse.BooleanOptionalAction,
            default=None,
            help=f"default recipe, not the paper's: {what}",
        )
    p.add_argument(
        "--pedal-window",
        type=float,
        default=None,
        metavar="S",
        help="default recipe, not the paper's: train on the pedal averaged over S seconds "
        "(the driver's intent, not a keyboard's flicker; 1; 0 = the recorded command)",
    )
    _dirs(p)
    p.set_defaults(func=cmd_personalize)

    p = sub.add_parser("sessions", help="list recorded sessions")
    p.add_argument("--driver", help="only this driver's sessions")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    _dirs(p)
    p.set_defaults(func=cmd_sessions)

    from ndst_app.cli_interop import add_parsers
    from ndst_app.cli_reproduce import add_parsers as add_reproduce_parsers

    add_parsers(sub, _dirs)
    add_reproduce_parsers(sub, _dirs)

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
    _dirs(p)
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
