"""`ndst-app reproduce | compare`: the paper's experiment as a report, and the same report
for any set of drives.

Wired into `ndst_app.cli.build_parser` by `add_parsers(sub, dirs)`. Errors a user can cause
raise ValueError subclasses (SessionError, TrackError, InvalidNameError) with one clear line,
which `cli.main` prints before exiting with code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ndst_app.cli_train import personalize_flags
from ndst_app.cliflags import given
from ndst_app.helptext import fill_paragraphs as _text
from ndst_app.personalize_config import PersonalizeConfig

__all__ = ["add_parsers", "cmd_compare", "cmd_reproduce"]


def _jobs(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of drives, got '{text}'") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return v


def _command(argv: list[str] | None = None) -> str:
    return "ndst-app " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from ndst_app.data.names import validate_driver_name
    from ndst_app.reproduce import BUDGETS, ExperimentConfig, reproduce

    budget = BUDGETS["tiny" if args.tiny else "quick" if args.quick else "full"]
    driver = validate_driver_name(args.driver) if args.driver else None
    out = Path(args.out)
    models = Path(args.models_dir)
    if out.resolve() == models.resolve() or models.resolve() in out.resolve().parents:
        raise ValueError(f"--out {out} lies inside --models-dir {models}: pick another folder")
    cfg = ExperimentConfig(
        out_dir=out,
        budget=budget,
        models_dir=models,
        sessions_dir=Path(args.sessions_dir),
        driver=driver,
        retrain_baseline=args.retrain_baseline,
        jobs=args.jobs,
        seed=args.seed,
        pb_options=tuple(given(args, PersonalizeConfig).items()),
    )
    cfg.pb_config()  # a bad option fails now, not after step 1's recordings
    results = reproduce(cfg, _stderr, _command())
    print(results["paths"]["report"])
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from ndst_app.data.session import resolve_session
    from ndst_app.reproduce import compare_drives

    paths = [resolve_session(args.sessions_dir, s) for s in args.session]
    ref = resolve_session(args.sessions_dir, args.reference) if args.reference else None
    if ref is not None and ref in paths:
        paths.remove(ref)  # it is the first column already
    if not paths:
        raise ValueError("compare needs at least one drive besides the reference")
    results = compare_drives(paths, Path(args.out), ref, _stderr, _command())
    print(results["paths"]["report"])
    return 0


def add_parsers(sub: Any, dirs: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add `reproduce` and `compare` to the `ndst-app` subparsers `sub`; `dirs` adds
    --sessions-dir/--models-dir to a parser."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser(
        "reproduce",
        help="run the paper's whole experiment and write a report with a style-fidelity table",
        formatter_class=fmt,
        description=_text(
            "Run the NDST experiment end to end and write a self-contained report into DIR.",
            "  step 0  the shipped BDM (MODELS/baseline, copied to DIR/models/baseline), or\n"
            "          a new one with --retrain-baseline\n"
            "  step 1  drivers A and B record: scripted style-a and style-b on the training\n"
            "          tracks (ndst-train and circuit-train, alternating) with random target\n"
            "          zones; with --driver NAME, that person's sessions take B's place\n"
            "  step 2  PB1 (A) and PB2 (B) are trained on the frozen BDM\n"
            "  test    on ndst-test at a 20 m/s target (from 20 m/s) and on straight-10km at\n"
            "          30 m/s from standstill: A, B, the BDM alone, BDM + PB1, BDM + PB2",
            "Output in DIR: report.html (opens from disk; figures embedded), table.md, "
            "results.json (every number; null where a distance was never reached), "
            "figures/*.png, and the run's models/, sessions/ (recordings), drives/ (test "
            "sessions with metrics.json) and reproduce.log. Nothing is written outside DIR.",
            "Full budget: 7 x 300 s recordings per style (about 42k samples, the paper's "
            "scale), PBs up to 40 epochs, 6 km of ndst-test and 4 km of straight: an "
            "estimated 35-45 minutes on 2 idle cores. --quick: 2 x 150 s, 10 epochs, 3 km "
            "drives, about ten minutes; the report says it is a quick run and states the "
            "duration of every stage. A rerun into the same DIR reuses the recordings, PBs "
            "and drives already complete (an interrupted run resumes).",
            "With --driver NAME, PB2 learns from NAME's complete sessions in --sessions-dir on "
            "training tracks; NAME's newest own drive on ndst-test and on straight-10km (if "
            "any) is the reference the table compares PB2 with.",
        ),
        epilog="examples:\n"
        "  ndst-app reproduce --out runs/ndst --quick\n"
        "  ndst-app reproduce --out runs/ndst-full\n"
        "  ndst-app reproduce --out runs/ndst-alice --driver alice --sessions-dir sessions",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="report folder")
    size = p.add_mutually_exclusive_group()
    size.add_argument(
        "--quick", action="store_true", help="smaller budgets, about ten minutes on 2 cores"
    )
    size.add_argument(
        "--tiny",
        action="store_true",
        help="a smoke test of the pipeline in about a minute (meaningless numbers)",
    )
    p.add_argument(
        "--driver", metavar="NAME", help="a person whose recorded sessions take B's place"
    )
    p.add_argument(
        "--retrain-baseline",
        action="store_true",
        help="generate data and train a new BDM in DIR/models/baseline (full: 90k samples, "
        "about 40 min; --quick: 12k samples, 3 epochs) instead of copying the shipped one",
    )
    p.add_argument(
        "--jobs",
        type=_jobs,
        default=2,
        metavar="N",
        help="drives run in parallel, one process each (2)",
    )
    p.add_argument("--seed", type=int, default=0, help="PB training seed (0)")
    # Every personalize option, over the paper's method (which reproduce runs by default).
    paper = dataclasses.asdict(PersonalizeConfig.paper(threads=2))
    budgeted = {
        "epochs": "the budget's",
        "patience_epochs": "the budget's",
        "chunk_s": "the budget's",
    }
    personalize_flags(
        p.add_argument_group("PB options (`ndst-app personalize`), over the paper's method"),
        ("seed",),
        paper | budgeted,
    )
    dirs(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "compare",
        help="the style-fidelity table and plots for any set of drives",
        formatter_class=fmt,
        description=_text(
            "Compare recorded drives (yours, a policy's from `ndst-app drive`, a scripted "
            "one): the same table and plots as `reproduce`, one column per drive. With "
            "--reference, every other drive gets its relative error against it, metric by "
            "metric (style fidelity), and the mean.",
            "Output in DIR: report.html, table.md, results.json and figures/*.png (G-G per "
            "road type, speed and controls against distance, accelerations along the track; "
            "curve exits and speed along the track when all drives share a track).",
        ),
        epilog="examples:\n"
        "  ndst-app compare alice/ID1 runs/drive/personal-alice/ID2 --reference alice/ID1 "
        "--out runs/cmp\n"
        "  ndst-app compare ID1 ID2 ID3 --out runs/cmp",
    )
    p.add_argument(
        "session", nargs="+", metavar="SESSION", help="session folder, DRIVER/ID or a unique ID"
    )
    p.add_argument(
        "--reference",
        metavar="SESSION",
        help="the drive to compare with (the driver's own); shown first",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="report folder")
    dirs(p)
    p.set_defaults(func=cmd_compare)
