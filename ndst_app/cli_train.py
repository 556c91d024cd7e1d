"""`ndst-app train-baseline | personalize`: thin adapters over
`ndst_app.workflows.train_baseline` and `ndst_app.workflows.personalize`.

The personalize flags are built from `PersonalizeConfig`'s fields (ndst_app/cliflags.py), so
an option added there is a flag here with no other code.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from ndst_app.cli_args import UserError, dirs, positive
from ndst_app.cliflags import add_config_flags, given
from ndst_app.personalize_config import PersonalizeConfig

__all__ = ["add_parsers", "cmd_personalize", "cmd_train_baseline", "personalize_flags"]

CLI_THREADS = 2  # the CLI trains with both cores; the app keeps one for its driving loop


def cmd_train_baseline(args: argparse.Namespace) -> int:
    from ndst_app.progress import EpochBars, ProgressBar
    from ndst_app.workflows.train_baseline import TrainBaselineConfig, train_baseline

    try:
        cfg = TrainBaselineConfig(**given(args, TrainBaselineConfig))
    except ValueError as e:
        raise UserError(str(e)) from None
    generation: list[ProgressBar] = []

    def generated(done: int, total: int) -> None:
        if not generation:
            generation.append(ProgressBar(total, label="generate", unit=" episodes"))
        generation[0].update(done)

    bars = EpochBars(losses=True)
    result = train_baseline(cfg, bars, generated, log=print)
    if generation:
        generation[0].close(f"{result.generated_frames} frames in {args.data}")
    bars.close()
    for i, h in enumerate(result.history, 1):
        print(f"epoch {i}: train {h['train_loss']:.5f} val {h['val_loss']:.5f}")
    print(f"best val {result.best_val_loss:.5f} at epoch {result.best_epoch}")
    print(result.model_path)
    return 0


def personalize_flags(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    skip: tuple[str, ...] = (),
    shown: dict[str, Any] | None = None,
) -> None:
    """Every `PersonalizeConfig` field as a flag (`--epochs`, `--lookahead/--no-lookahead`,
    ...); `personalize_config(args, base)` lays what was given over a base config. `shown`:
    the defaults the help names, where the caller's base config is not PersonalizeConfig()."""
    add_config_flags(
        p,
        PersonalizeConfig,
        skip=skip,
        arg_types={"epochs": positive(int), "patience_epochs": positive(int)}
        | {"batch_size": positive(int), "threads": positive(int)}
        | {"lr": positive(float), "chunk_s": positive(float)}
        | {"longitudinal_scale": positive(float)},
        metavars={"longitudinal_scale": "K", "pedal_window_s": "S", "chunk_s": "S"},
        helps={"threads": "torch threads while training"},
        shown_defaults=shown if shown is not None else {"threads": CLI_THREADS},
    )


def personalize_config(args: argparse.Namespace, base: PersonalizeConfig) -> PersonalizeConfig:
    """`base` with the PersonalizeConfig flags the user gave; UserError for a bad value."""
    try:
        return dataclasses.replace(base, **given(args, PersonalizeConfig))
    except ValueError as e:
        raise UserError(str(e)) from None


def cmd_personalize(args: argparse.Namespace) -> int:
    from ndst_app.progress import EpochBars
    from ndst_app.workflows.personalize import PersonalizeJob, personalize

    base = PersonalizeConfig.paper() if args.paper else PersonalizeConfig()
    cfg = personalize_config(args, dataclasses.replace(base, threads=CLI_THREADS))
    job = PersonalizeJob(
        driver=args.driver,
        sessions_dir=args.sessions_dir,
        models_dir=args.models_dir,
        session_ids=tuple(args.session) if args.session else None,
        config=cfg,
    )
    bars = EpochBars()
    try:
        result = personalize(job, bars)
    finally:
        bars.close()
    for i, h in enumerate(result.history, 1):
        print(f"epoch {i}: train {h['train_loss']:.5f} val {h['val_loss']:.5f}")
    if result.model_dir is None:
        raise UserError("training stopped before the first validation: no model was saved")
    print(
        f"best val {result.best_val_loss:.5f} at epoch {result.best_epoch}, {result.wall_s:.0f} s"
    )
    refit = result.head_refit
    if refit:
        print(
            f"head refit (dropout off): val {refit['val_loss_before']:.5f} -> "
            f"{refit['val_loss_after']:.5f}, " + ("kept" if refit["kept"] else "not kept")
        )
    print(result.model_dir)
    return 0


def add_parsers(sub: Any) -> None:
    """Add `train-baseline` and `personalize` to the `ndst-app` subparsers `sub`."""
    p = sub.add_parser(
        "train-baseline",
        help="generate the baseline's data and train the BDM",
        description="Train the Baseline Driving Model on scripted sessions of the training "
        "tracks (ndst-train, circuit-train). With --generate N the data set is recorded first "
        "(episodes already complete are kept, so an interrupted generation resumes).",
    )
    from ndst_app.workflows.train_baseline import TrainBaselineConfig

    add_config_flags(
        p,
        TrainBaselineConfig,
        arg_types={name: positive(int) for name in ("generate", "epochs", "patience_epochs")}
        | {name: positive(int) for name in ("batch_size", "threads", "workers")}
        | {"lr": positive(float)},
        metavars={"generate": "N"},
    )
    p.set_defaults(func=cmd_train_baseline)

    p = sub.add_parser(
        "personalize",
        help="train a driver's Personalized Block on the frozen baseline",
        description="Train a PB on the driver's complete sessions (human or scripted) on top of "
        "the frozen BDM in MODELS/baseline; save it in MODELS/personal/DRIVER/<id>/ (printed "
        "as the last line). Reports the data's coverage first and names the gaps. The options "
        "are PersonalizeConfig's fields (ndst_app/personalize_config.py); the defaults are the "
        "default recipe, --paper starts from the paper's method instead.",
    )
    p.add_argument("--driver", required=True, help="driver name")
    p.add_argument(
        "--session", action="append", metavar="ID", help="only this session (repeatable)"
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's method: four PB inputs, one training run, the recorded labels, no "
        "envelope (the flags below still change single parts)",
    )
    personalize_flags(p)
    dirs(p)
    p.set_defaults(func=cmd_personalize)
