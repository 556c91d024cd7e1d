"""The Personalize tab: starts the background job, shows its progress, loss curve and ETA.

Polled once per control step by the loop; the job's queue is read without blocking, so a
busy trainer never holds up the car. Whatever goes wrong is shown, never raised.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from ndst_app.app.jobs import JobState, PersonalizeJob
from ndst_app.app.settings import AppConfig
from ndst_app.app.texts import IDLE_TEXT, envelope_note, excursion_note


def loss_plot_data(s: JobState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(epoch, train loss, validation loss) on one shared x axis, NaN where a curve has none."""
    xs = [x for x, _ in s.train_loss] + [x for x, _ in s.val_loss]
    if not xs:
        return np.zeros(1), np.full(1, np.nan), np.full(1, np.nan)
    order = np.argsort(xs, kind="stable")
    n_train = len(s.train_loss)
    train = np.full(len(xs), np.nan)
    val = np.full(len(xs), np.nan)
    train[:n_train] = [v for _, v in s.train_loss]
    val[n_train:] = [v for _, v in s.val_loss]
    return np.asarray(xs, float)[order], train[order], val[order]


def nice_ceiling(v: float) -> float:
    """The smallest 1, 2 or 5 times a power of ten at or above v (an axis top)."""
    if not math.isfinite(v) or v <= 0:
        return 1.0
    base = 10.0 ** math.floor(math.log10(v))
    return next(m * base for m in (1.0, 2.0, 5.0, 10.0) if m * base >= v * (1 - 1e-9))


def loss_scales(s: JobState) -> dict[str, Any]:
    # A fixed y range: uPlot cannot auto-range series holding NaN (the curves share one x).
    values = [v for _, v in s.train_loss] + [v for _, v in s.val_loss]
    return {"x": {"time": False}, "y": {"range": (0.0, nice_ceiling(max(values, default=1.0)))}}


STAGE_TEXT = {
    "starting": "Starting the training process",
    "decode": "Reading the frames",
    "features": "Caching the baseline's features",
}


def status_text(s: JobState) -> str:
    if s.stage in STAGE_TEXT:
        what = STAGE_TEXT[s.stage]
    else:
        what = f"Epoch {s.epoch} of {s.epochs}"
        if s.runs_done >= 1:
            what += " (again on all rows)"
    eta = f", ETA {s.eta_s:.0f} s for the whole job" if s.eta_s is not None else ""
    loss = f", loss {s.train_loss[-1][1]:.4f}" if s.train_loss else ""
    val = f", validation {s.val_loss[-1][1]:.4f}" if s.val_loss else ""
    return f"{what}: {100 * s.fraction:.0f} %{eta}{loss}{val}."


CANCELLING_TEXT = "**Cancelling...** (waiting for the training process to stop)"


class Training:
    """At most one Personalize job, and its widgets."""

    def __init__(self, cfg: AppConfig, handles: Any, notify: Any) -> None:
        self.cfg = cfg
        self.h = handles
        self.notify = notify
        self.job: PersonalizeJob | None = None
        self._reaped = False
        self._scales: dict[str, Any] | None = None  # the loss plot's, as last sent

    @property
    def busy(self) -> bool:
        return self.job is not None and not self.job.state.finished

    def start(
        self, driver: str, epochs: int, lookahead: bool = True, retrain_all_rows: bool = True
    ) -> None:
        config = dataclasses.replace(
            self.cfg.personalize,
            epochs=max(1, int(epochs)),
            lookahead=bool(lookahead),
            retrain_all_rows=bool(retrain_all_rows),
        )
        self._reaped = False
        self.job = PersonalizeJob(driver, self.cfg.sessions_dir, self.cfg.models_dir, config)
        self.job.start()
        self.h.progress.value = 0.0
        self.h.progress.animated = True
        self.h.job_status.content = f"Training **{driver}**'s PB ({config.epochs} epochs max)..."
        self.h.loss_plot.data = loss_plot_data(self.job.state)

    def cancel(self) -> None:
        if self.busy:
            self.job.cancel()
            self.h.job_status.content = CANCELLING_TEXT

    def clear(self) -> None:
        """Forget the last job's results in the tab (another driver is shown); a job still
        running keeps its progress, which names its driver."""
        if self.busy:
            return
        self.h.progress.value = 0.0
        self.h.progress.animated = False
        self.h.job_status.content = IDLE_TEXT
        self.h.loss_plot.data = loss_plot_data(JobState())

    def poll(self) -> tuple[bool, str | None]:
        """(the job just ended, the new model's key or None)."""
        job = self.job
        if job is None or self._reaped:
            return False, None
        if job.reported:
            # The process may take a while to exit after its last word: never wait for it.
            self._reaped = job.reap()
            return False, None
        if not job.poll():
            return False, None
        s = job.state
        self.h.progress.value = round(100.0 * s.fraction, 1)
        if s.train_loss:
            scales = loss_scales(s)
            if scales != self._scales:  # rarely: the first losses set the top
                self.h.loss_plot.scales = self._scales = scales
            self.h.loss_plot.data = loss_plot_data(s)
        if not s.finished:
            # Progress still arrives while the process stops: the click must not look ignored.
            self.h.job_status.content = CANCELLING_TEXT if job.cancelling else status_text(s)
            return False, None
        self.h.progress.animated = False
        key = None
        if s.error:
            self.h.job_status.content = f"**Personalize failed**: {s.error}"
            self.notify(None, "Personalize failed", s.error)
        elif s.cancelled:
            self.h.job_status.content = "Cancelled: no model saved."
        else:
            r = s.result or {}
            name = Path(r["model_dir"]).name
            best = r.get("best_val_loss")
            refit = r.get("head_refit") or {}
            self.h.job_status.content = (
                f"**Done**: model `{name}`, best validation loss "
                f"{best if best is None else round(best, 4)} after {r.get('epochs_done')} "
                f"epoch(s)"
                + (
                    f" ({refit['val_loss_after']:.4f} after the output-layer refit)"
                    if refit.get("kept")
                    else ""
                )
                + f", {r.get('n_train')} training samples."
                + ("" if r.get("coverage_ok") else " Coverage had gaps (see Coverage).")
                + envelope_note(r.get("envelope"))
                + excursion_note(r.get("excursion_s_left_out"))
            )
            self.notify(None, "Personal model ready", f"{job.driver}/{name}", "green")
            key = f"personal:{job.driver}/{name}"
        job.reported = True
        return True, key

    def shutdown(self) -> None:
        if self.job is None or self._reaped:
            return
        if self.busy:
            self.job.cancel()
        self.job.join(10.0)
