"""Personalize in the background: a spawned process, progress through a queue, cancel by event.

Training in the app's own process pushed the driving loop's p95 period from 21 to 46 ms, and
two multi-threaded torch processes on two cores made inference 40x slower; so the trainer is
a separate process with one torch thread and a lower scheduling priority. It reports
everything (progress, log lines, the result, an error) as plain tuples on a queue, so nothing
it does can raise in the server: a crash is seen as a dead process and reported as an error.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ndst_app.data.names import validate_driver_name
from ndst_app.modelstore import ModelStore
from ndst_app.personalize_config import PersonalizeConfig

# Shares of the progress bar by stage, about their shares of a 5-minute take's wall time with
# the default recipe (docs/results.md, "Personalize wall time"); the head refit is the rest.
DECODE_SHARE = 0.10  # reading and cropping the frames
FEATURES_SHARE = 0.17  # caching the BDM's features
FIRST_RUN_SHARE = 0.50  # the training run that early stopping ends (all of it without a retrain)
RETRAIN_SHARE = 0.20  # the second run on all rows (the default recipe)
MIN_ETA_FRACTION = 0.02  # below this share done, a whole-job ETA would be a guess


@dataclass(frozen=True)
class JobEvent:
    """One message from the training process."""

    kind: str  # "progress", "log", "done", "error" or "cancelled"
    data: Any = None  # progress: dict of ndst_app.nn.train.Progress; done: the result summary


def _worker(
    driver: str,
    sessions_dir: str,
    models_dir: str,
    config: PersonalizeConfig,
    model_id: str,
    events: Any,
    stop: Any,
) -> None:
    """The training process. Everything it has to say goes on `events`."""
    with contextlib.suppress(OSError):
        # The driving loop must win every contest for a core.
        os.nice(10)
    try:
        import torch

        torch.set_num_threads(1)
        from ndst_app.workflows.personalize import PersonalizeJob, personalize

        job = PersonalizeJob(driver, Path(sessions_dir), Path(models_dir), None, config, model_id)
        result = asdict(
            personalize(
                job,
                progress=lambda p: events.put(("progress", asdict(p))),
                stop=stop,
                log=lambda m: events.put(("log", str(m))),
            )
        )
        keys = ("best_val_loss", "epochs_done", "stopped", "early_stopped", "n_train", "n_val")
        summary = {k: result[k] for k in (*keys, "wall_s", "head_refit")}
        summary["model_dir"] = str(result["model_dir"]) if result["model_dir"] else None
        summary["coverage_ok"] = result["coverage"].get("ok")
        summary["envelope"] = result["envelope"]
        events.put(("cancelled" if summary["stopped"] else "done", summary))
    except BaseException as e:  # noqa: BLE001 - every failure must reach the GUI as text
        events.put(
            ("error", {"message": f"{type(e).__name__}: {e}", "trace": traceback.format_exc()})
        )


def progress_fraction(p: dict[str, Any], runs_done: int = 0, retrain: bool = False) -> float:
    """0..1 over the whole job: decoding, feature caching, then the training run(s).

    runs_done: training runs already ended (the second run on all rows starts its epochs at 1
    again); retrain: the job trains that second run."""
    batches = max(1, int(p.get("batches") or 1))
    part = min(1.0, p.get("batch", 0) / batches)
    if p.get("stage") == "decode":
        return DECODE_SHARE * part
    if p.get("stage") == "features":
        return DECODE_SHARE + FEATURES_SHARE * part
    epochs = max(1, int(p.get("epochs") or 1))
    # A run that early stopping ends is done before its last epoch.
    run = 1.0 if p.get("done") else min(1.0, (max(0, int(p.get("epoch", 1)) - 1) + part) / epochs)
    before = DECODE_SHARE + FEATURES_SHARE
    if not retrain:
        return before + (FIRST_RUN_SHARE + RETRAIN_SHARE) * run
    if runs_done == 0:
        return before + FIRST_RUN_SHARE * run
    return before + FIRST_RUN_SHARE + RETRAIN_SHARE * run


def whole_job_eta_s(fraction: float, elapsed_s: float) -> float | None:
    """Seconds left of the whole job at the pace so far, None until enough is done to say."""
    if not fraction >= MIN_ETA_FRACTION or not elapsed_s > 0:
        return None
    return max(0.0, elapsed_s * (1.0 - min(fraction, 1.0)) / fraction)


@dataclass
class JobState:
    """What the GUI shows about a run."""

    fraction: float = 0.0
    stage: str = "starting"
    eta_s: float | None = None
    epoch: int = 0
    epochs: int = 0
    train_loss: list[tuple[float, float]] = field(default_factory=list)  # (epoch, loss)
    val_loss: list[tuple[float, float]] = field(default_factory=list)
    log: list[str] = field(default_factory=list)
    result: dict[str, Any] | None = None
    error: str | None = None
    finished: bool = False
    cancelled: bool = False
    runs_done: int = 0  # training runs ended (a retrain on all rows is a second run)


class PersonalizeJob:
    """One background personalization for one driver."""

    def __init__(
        self, driver: str, sessions_dir: Path, models_dir: Path, config: PersonalizeConfig
    ) -> None:
        self.driver = validate_driver_name(driver)
        self.sessions_dir = Path(sessions_dir)
        self.models_dir = Path(models_dir)
        self.config = config
        # Claiming the folder now keeps two jobs started in the same second apart.
        self.model_id = ModelStore(self.models_dir).claim(self.driver).name
        self.state = JobState(epochs=config.epochs)
        ctx = mp.get_context("spawn")  # fork would copy the server's threads and sockets
        self._events = ctx.Queue()
        self._stop = ctx.Event()
        self._proc = ctx.Process(
            target=_worker,
            args=(
                self.driver,
                str(self.sessions_dir),
                str(self.models_dir),
                config,
                self.model_id,
                self._events,
                self._stop,
            ),
            name=f"ndst-personalize-{self.driver}",
            daemon=True,
        )
        self.started_s = time.monotonic()
        self._cancelled_s = 0.0  # when Cancel was first pressed
        self.reported = False  # its end has been shown; only reaping is left

    @property
    def out_dir(self) -> Path:
        return ModelStore(self.models_dir).model_dir(self.driver, self.model_id)

    def start(self) -> None:
        self._proc.start()

    # Past this after Cancel, a process that has not stopped (still starting, or in a stage
    # that polls no stop: the head refit) is ended; it publishes nothing it has not finished.
    cancel_grace_s = 1.0

    def cancel(self) -> None:
        if not self._stop.is_set():
            self._cancelled_s = time.monotonic()
        self._stop.set()

    @property
    def cancelling(self) -> bool:
        return self._stop.is_set()

    def poll(self, max_events: int = 200) -> list[JobEvent]:
        """New events since the last poll (never blocks); updates `state`."""
        out: list[JobEvent] = []
        for _ in range(max_events):
            try:
                kind, data = self._events.get_nowait()
            except queue.Empty:
                break
            except (EOFError, OSError):
                break
            out.append(JobEvent(kind, data))
            self._apply(kind, data)
        if (
            self.cancelling
            and not self.state.finished
            and time.monotonic() - self._cancelled_s > self.cancel_grace_s
        ):
            self._proc.terminate()
            self._proc.join(1.0)  # before its claimed folder is removed
            self._apply("cancelled", {"stopped": True, "terminated": True})
            out.append(JobEvent("cancelled", self.state.result))
            return out
        if not self.state.finished and not self._proc.is_alive() and not out:
            # Exited without a last word (killed, out of memory): drain once more, then say so.
            code = self._proc.exitcode
            self._apply("error", {"message": f"the training process ended (exit code {code})"})
            out.append(JobEvent("error", {"message": self.state.error}))
        return out

    def _apply(self, kind: str, data: Any) -> None:
        s = self.state
        if kind == "progress":
            s.fraction = max(
                s.fraction, progress_fraction(data, s.runs_done, self.config.retrain_all_rows)
            )
            if data.get("stage") == "train" and data.get("done"):
                s.runs_done += 1
            s.stage = data.get("stage", s.stage)
            s.eta_s = whole_job_eta_s(s.fraction, time.monotonic() - self.started_s)
            s.epoch, s.epochs = int(data.get("epoch") or 0), int(data.get("epochs") or s.epochs)
            if s.stage == "train" and data.get("train_loss") is not None:
                x = s.epoch - 1 + min(1.0, data.get("batch", 0) / max(1, data.get("batches", 1)))
                s.train_loss.append((x, float(data["train_loss"])))
            # The end-of-epoch report carries that epoch's validation loss.
            epoch_end = data.get("batch") == data.get("batches")
            if (
                data.get("val_loss") is not None
                and epoch_end
                and (not s.val_loss or s.val_loss[-1][0] < s.epoch)
            ):
                s.val_loss.append((float(s.epoch), float(data["val_loss"])))
        elif kind == "log":
            s.log.append(str(data))
            del s.log[:-50]
        elif kind == "done":
            s.result, s.finished, s.fraction, s.stage, s.eta_s = data, True, 1.0, "done", 0.0
            if not data.get("model_dir"):
                s.error = "training finished without a model (no epoch completed)"
        elif kind == "cancelled":
            s.result, s.finished, s.cancelled, s.stage = data, True, True, "cancelled"
            # A cancelled run leaves no half-trained model behind in the list.
            self._remove_claim()
        elif kind == "error":
            s.error = str(data.get("message")) if isinstance(data, dict) else str(data)
            s.finished, s.stage = True, "error"
            self._remove_claim()

    def _remove_claim(self) -> None:
        """The id folder claimed at the start, and the driver's folder if nothing else is in
        it: a failed or cancelled job leaves no empty `models/personal/<driver>/`."""
        shutil.rmtree(self.out_dir, ignore_errors=True)
        with contextlib.suppress(OSError):
            self.out_dir.parent.rmdir()

    def reap(self) -> bool:
        """Collect the ended process without waiting; True once it is gone."""
        if self._proc.is_alive():
            return False
        self._proc.join(0)
        self._close_queue()
        return True

    def join(self, timeout_s: float = 10.0) -> None:
        """Wait for the process to end (at shutdown); kill it if it does not."""
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        self._close_queue()

    def _close_queue(self) -> None:
        with contextlib.suppress(Exception):
            self._events.close()
            self._events.join_thread()

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()
