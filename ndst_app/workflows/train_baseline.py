"""Generate the baseline's data set (optionally) and train the BDM on it: the body of
`ndst-app train-baseline` and of `reproduce --retrain-baseline`'s step 0."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["TrainBaselineConfig", "TrainBaselineResult", "train_baseline"]


@dataclass(frozen=True)
class TrainBaselineConfig:
    """One BDM training run (the CLI's defaults; nn.fit.TrainConfig has the rest)."""

    out: Path  # model folder to write (model.pt, card.json, last.pt)
    data: Path = Path("runs/baseline-data")  # sessions to train on
    generate: int | None = None  # first record this many samples into `data`
    epochs: int = 12  # maximum epochs
    patience_epochs: int = 4  # early-stopping patience
    batch_size: int = 64  # batch size
    lr: float = 1e-4  # Adam learning rate
    val_fraction: float = 0.1  # validation share
    threads: int = 2  # torch threads
    workers: int = 2  # generation processes
    seed: int = 0  # data and training seed
    resume: bool = False  # continue from OUT/last.pt


@dataclass(frozen=True)
class TrainBaselineResult:
    """The trained BDM and how training went."""

    model_path: Path | None  # OUT/model.pt; None if stopped before the first validation
    history: tuple[dict[str, Any], ...]  # per epoch: train_loss, val_loss, ...
    best_val_loss: float | None  # validation MSE of the saved model
    best_epoch: int | None  # the epoch it came from
    generated_frames: int  # frames recorded by `generate` (0 without it)
    raw: dict[str, Any]  # nn.train.train_bdm's whole result


def train_baseline(
    cfg: TrainBaselineConfig,
    progress: Callable[[Any], None] | None = None,
    generation_progress: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] = print,
) -> TrainBaselineResult:
    """Generate (if asked), then train; `progress` gets nn.fit.Progress reports and
    `generation_progress` (episodes done, episodes) the recording's."""
    from ndst_app.baseline import BaselineRecipe, generate_baseline_data
    from ndst_app.baseline import train_baseline as run
    from ndst_app.nn.fit import budget_train_config

    recipe = None
    frames = 0
    if cfg.generate:
        recipe = BaselineRecipe(samples=cfg.generate, seed=cfg.seed)
        episodes = generate_baseline_data(recipe, cfg.data, cfg.workers, generation_progress)
        frames = sum(e[1] for e in episodes)
    train_cfg = budget_train_config(cfg)
    r = run(cfg.data, cfg.out, train_cfg, recipe, cfg.resume, progress, log=log)
    return TrainBaselineResult(
        model_path=Path(r["model_path"]) if r.get("model_path") else None,
        history=tuple(r.get("history", ())),
        best_val_loss=r.get("best_val_loss"),
        best_epoch=r.get("best_epoch"),
        generated_frames=frames,
        raw=r,
    )
