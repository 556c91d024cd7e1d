"""Train a driver's Personalized Block on the frozen baseline and publish it in the model store.

The body of `ndst-app personalize`, of the app's Personalize job, of `reproduce`'s step 2 and
of the benches and scripts that personalize. The recipe and budget are one
`PersonalizeConfig` (ndst_app/personalize_config.py); a new option is a field there, and the CLI's
flags and `reproduce`'s follow from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ndst_app.personalize import PersonalizeConfig

__all__ = ["PersonalizeJob", "PersonalizeResult", "personalize"]


@dataclass(frozen=True)
class PersonalizeJob:
    """One personalization: whose sessions, which folders, and the recipe."""

    driver: str  # driver name: their complete, usable sessions train the PB
    sessions_dir: Path = Path("sessions")  # recordings, one folder per driver
    models_dir: Path = Path("models")  # baseline/ and personal/<driver>/<id>/
    session_ids: tuple[str, ...] | None = None  # only these sessions; None: every usable one
    config: PersonalizeConfig = field(default_factory=PersonalizeConfig)  # recipe and budget
    model_id: str | None = None  # publish under this (already claimed) id; None: a new id


@dataclass(frozen=True)
class PersonalizeResult:
    """What the run did; `model_dir` is None when it stopped before a model was saved."""

    model_dir: Path | None  # the published model (card.json and model.pt)
    history: tuple[dict[str, Any], ...]  # per epoch: train_loss, val_loss, ...
    best_val_loss: float | None  # validation MSE of the saved model (scaled targets)
    best_epoch: int | None  # the epoch it came from
    epochs_done: int  # epochs of the (last) training run
    stopped: bool  # the stop event ended it
    early_stopped: bool  # early stopping ended it
    n_train: int  # training rows
    n_val: int  # validation rows
    samples_per_s: float  # training throughput
    wall_s: float  # seconds of training (train_pb's own figure)
    stages: dict[str, float]  # wall seconds of each stage of the whole call
    coverage: dict[str, Any]  # the data's coverage report (analysis.coverage)
    head_refit: dict[str, Any] | None = None  # the least-squares refit of the output layer
    retrain_all_rows: dict[str, Any] | None = None  # the first run's figures, when retrained
    envelope: dict[str, Any] | None = None  # the driver's envelope in the card (None: no guard)

    @classmethod
    def from_dict(cls, r: dict[str, Any]) -> PersonalizeResult:
        """From `ndst_app.personalize.personalize`'s result dict."""
        return cls(
            model_dir=Path(r["model_dir"]) if r.get("model_dir") else None,
            history=tuple(r.get("history", ())),
            best_val_loss=r.get("best_val_loss"),
            best_epoch=r.get("best_epoch"),
            epochs_done=int(r.get("epochs_done", 0)),
            stopped=bool(r.get("stopped")),
            early_stopped=bool(r.get("early_stopped")),
            n_train=int(r.get("n_train", 0)),
            n_val=int(r.get("n_val", 0)),
            samples_per_s=float(r.get("samples_per_s", 0.0)),
            wall_s=float(r.get("wall_s", 0.0)),
            stages=dict(r.get("stages", {})),
            coverage=dict(r.get("coverage") or {}),
            head_refit=r.get("head_refit"),
            retrain_all_rows=r.get("retrain_all_rows"),
            envelope=r.get("envelope"),
        )


def personalize(
    job: PersonalizeJob,
    progress: Callable[[Any], None] | None = None,
    stop: Any = None,
    log: Callable[[str], None] = print,
) -> PersonalizeResult:
    """Train and publish `<models>/personal/<driver>/<id>/`. `progress` gets
    `nn.fit.Progress` reports, `stop` (an Event) ends the run between batches."""
    from ndst_app.personalize import personalize as run

    result = run(
        job.driver,
        Path(job.sessions_dir),
        Path(job.models_dir),
        job.config,
        list(job.session_ids) if job.session_ids is not None else None,
        progress,
        stop,
        log,
        job.model_id,
    )
    return PersonalizeResult.from_dict(result)
