"""The training loop shared by the BDM and the PB: shuffle, batch, MSE on scaled targets,
AdamW (Adam when weight_decay is 0, the authors' optimiser), gradient clipping, validation
each epoch, a checkpoint on the best validation loss, early stopping, resume from `last.pt`.

It reports through a callback and checks a stop event between batches instead of printing or
reading globals, so the app can run it in a worker process and show a progress bar.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ndst_app.fileio import atomic_write
from ndst_app.nn.balance import epoch_order
from ndst_app.nn.checkpoint import WEIGHTS_NAME, ModelError, save_model
from ndst_app.nn.stopping import StopEvent

LAST_NAME = "last.pt"  # resumable state (weights, optimiser, history) beside model.pt


@dataclass(frozen=True)
class TrainConfig:
    """How one network is trained. Defaults follow the authors except where noted."""

    epochs: int = 100  # maximum epochs (the authors allowed 1000; early stopping ends sooner)
    batch_size: int = 64  # training samples per optimiser step (the authors' 64)
    lr: float = 1e-4  # Adam learning rate (the authors' 1e-4)
    grad_clip: float = 1.0  # maximum global L2 norm of the gradient (the authors clipped at 1)
    patience_epochs: int = 10  # stop after this many epochs without a better validation loss
    min_delta: float = 0.0  # a validation loss must beat the best by more than this to count
    val_fraction: float = 0.2  # share of samples held out for validation (the authors' 20 %)
    seed: int = 0  # seeds initialisation, the split, shuffling, dropout and augmentation
    num_threads: int = 2  # torch intra-op threads while training (1 for a background PB)
    weight_decay: float = 0.0  # decoupled weight decay; 0 makes AdamW plain Adam
    brightness_augment: bool = False  # BDM only: the authors' HSV V x (1 + U(-0.5, 0.15))
    resumable: bool = True  # write last.pt (weights, optimiser, history) each epoch and on stop
    progress_interval_s: float = 0.25  # minimum time between per-batch progress reports
    eval_batch_size: int = 256  # samples per forward pass for validation

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.eval_batch_size < 1:
            raise ValueError("TrainConfig: epochs and batch sizes must be at least 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(
                f"TrainConfig: val_fraction must be in (0, 1), got {self.val_fraction}"
            )
        if self.patience_epochs < 1 or self.num_threads < 1:
            raise ValueError("TrainConfig: patience_epochs and num_threads must be at least 1")
        if self.lr <= 0 or self.grad_clip <= 0 or self.weight_decay < 0 or self.min_delta < 0:
            raise ValueError(
                "TrainConfig: lr and grad_clip must be > 0, weight_decay and min_delta >= 0"
            )


# The budget fields a user-level config names as TrainConfig does (its `threads` is num_threads).
BUDGET_FIELDS = ("epochs", "batch_size", "lr", "patience_epochs", "val_fraction", "seed")


def budget_train_config(budget: Any, **changes: Any) -> TrainConfig:
    """The TrainConfig of a user-level config (PersonalizeConfig, TrainBaselineConfig): its
    budget fields and `threads`, with `changes` over them."""
    values = {name: getattr(budget, name) for name in BUDGET_FIELDS}
    return TrainConfig(**values, num_threads=budget.threads, **changes)


@dataclass(frozen=True)
class Progress:
    """One progress report, sent per batch (throttled), per epoch and once at the end."""

    stage: str  # "features" (caching BDM outputs) or "train"
    epoch: int  # current epoch, 1-based (0 while caching features)
    epochs: int  # maximum epochs of the run (0 while caching features)
    batch: int  # batches done in this epoch (or feature batches done)
    batches: int  # batches per epoch (or feature batches in total)
    train_loss: float | None  # mean training loss so far this epoch (scaled MSE)
    val_loss: float | None  # validation loss of the last finished epoch, None until known
    best_val_loss: float | None  # best validation loss so far
    samples_per_s: float  # training (or feature) throughput in this epoch
    eta_s: float | None  # estimated time left if the run goes to the last epoch
    done: bool = False  # the last report of a run


ProgressFn = Callable[[Progress], None]


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Set torch's intra-op threads for a block and put the caller's setting back after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _clip_and_step(model: nn.Module, opt: torch.optim.Optimizer, max_norm: float) -> None:
    """`clip_grad_norm_` then `opt.step()`, the same numbers, without a pass that changes nothing.

    clip_grad_norm_ multiplies every gradient by min(max_norm / (norm + 1e-6), 1); most PB steps
    are under the norm, and a factor of exactly 1 leaves the 3.5 M road-feature gradients as
    they are, so that multiply is skipped then (a NaN norm still goes through it, as before).
    """
    params = [p for p in model.parameters() if p.grad is not None]
    total = nn.utils.get_total_norm([p.grad for p in params], 2.0)
    if not float(max_norm / (total + 1e-6)) >= 1.0:
        nn.utils.clip_grads_with_norm_(params, max_norm, total)
    opt.step()


def seeded_model(seed: int, build: Callable[[], nn.Module]) -> nn.Module:
    # fork_rng keeps the caller's global torch RNG untouched by our seeding.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def random_split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded random (train_idx, val_idx) over n samples, as the authors split."""
    n_val = int(round(n * val_fraction))
    if n < 2 or not 1 <= n_val < n:
        raise ValueError(f"random_split: {n} samples cannot give a validation share {val_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def chunk_split(
    groups: np.ndarray, val_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, val_idx) where validation takes whole chunks (group ids), chosen at random
    until they hold at least val_fraction of the samples.

    Neighbouring frames are near duplicates, so a per-sample split would validate on frames
    the network has practically seen; whole chunks (say 10 s of driving) give an honest
    validation loss for early stopping. At least one chunk is always left for training.
    """
    groups = np.asarray(groups)
    if groups.ndim != 1 or len(groups) < 2:
        raise ValueError(f"chunk_split: expected a 1-D array of group ids, got {groups.shape}")
    ids, counts = np.unique(groups, return_counts=True)
    if len(ids) < 2:
        raise ValueError("chunk_split: need at least 2 chunks to hold one out for validation")
    order = np.random.default_rng(seed).permutation(len(ids))
    wanted = val_fraction * len(groups)
    chosen: list[int] = []
    total = 0
    for k in order[:-1]:  # never the last one, so training keeps at least one chunk
        if total >= wanted:
            break
        chosen.append(int(k))
        total += int(counts[k])
    is_val = np.isin(groups, ids[chosen])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


# --- the shared loop ------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """What differs between BDM and PB training; the loop itself is shared."""

    kind: str  # "BDM" or "PB"
    model: nn.Module
    # (sample indices, training?) -> (model inputs, scaled targets)
    batch: Callable[[np.ndarray, bool], tuple[tuple[torch.Tensor, ...], torch.Tensor]]
    card: Callable[[dict[str, Any]], dict[str, Any]]  # metrics -> the card to save
    fingerprint: dict[str, Any]  # must match on resume: same data, same split
    # Optional (low, high) scaled bounds per output channel, the range the car applies; a
    # prediction past a bound costs nothing on a row whose label sits at it (`action_loss`).
    bounds: tuple[torch.Tensor, torch.Tensor] | None = None


class Reporter:
    """Sends progress reports, at most one per interval for batch-level updates."""

    def __init__(self, fn: ProgressFn | None, interval_s: float) -> None:
        self.fn = fn
        self.interval_s = interval_s
        self.last_s = -math.inf

    def __call__(self, progress: Progress, force: bool = False) -> None:
        if self.fn is None:
            return
        now = time.perf_counter()
        if force or now - self.last_s >= self.interval_s:
            self.last_s = now
            self.fn(progress)


SATURATED_TOL = 1e-3  # a label within this (scaled) of a bound sits at it


def saturated_targets(
    pred: torch.Tensor, target: torch.Tensor, bounds: tuple[torch.Tensor, torch.Tensor] | None
) -> torch.Tensor:
    """The targets with each saturated label replaced by the prediction where the prediction
    is already past the bound: the car clips the command, so full throttle asked as 1.3 is
    the same full throttle. Without it a mean squared error pulls a bounded label inwards,
    and a held W next to its release is learnt as less than full throttle."""
    if bounds is None:
        return target
    low, high = (b.to(dtype=pred.dtype) for b in bounds)
    pred_d = pred.detach()
    at_high = (target >= high - SATURATED_TOL) & (pred_d > high)
    at_low = (target <= low + SATURATED_TOL) & (pred_d < low)
    return torch.where(at_high | at_low, pred_d, target)


def action_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """MSE on scaled actions; with `bounds`, not counting a prediction past a bound its label
    sits at (`saturated_targets`)."""
    return F.mse_loss(pred, saturated_targets(pred, target, bounds), reduction=reduction)


def _evaluate(task: Task, idx: np.ndarray, batch_size: int) -> float:
    task.model.eval()
    total = 0.0
    with torch.inference_mode():
        for start in range(0, len(idx), batch_size):
            with torch_threads(1):  # see _fit: gathering rows is the same on one thread
                inputs, target = task.batch(idx[start : start + batch_size], False)
            total += float(action_loss(task.model(*inputs), target, task.bounds, "sum"))
    return total / (len(idx) * 3)


def _load_last(path: Path, task: Task, opt: torch.optim.Optimizer) -> dict[str, Any]:
    try:
        last = torch.load(path, map_location="cpu", weights_only=True)
        if last["fingerprint"] != task.fingerprint:
            raise ModelError(
                f"{path} was written for other data or settings ({last['fingerprint']}), "
                f"not {task.fingerprint}; train without resume to start over"
            )
        task.model.load_state_dict(last["model"])
        opt.load_state_dict(last["optimizer"])
    except ModelError:
        raise
    except Exception as exc:
        raise ModelError(f"{path} cannot be resumed from: {exc}") from exc
    return last


def _optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    try:
        # The fused CPU kernel made a PB step about 2x faster on one thread (Adam's update of
        # the 3.5 M road-feature weights otherwise costs more than the forward pass).
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def fit(
    task: Task,
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    cfg: TrainConfig,
    out_dir: Path,
    progress: ProgressFn | None,
    stop: StopEvent | None,
    resume: bool,
    weights: np.ndarray | None = None,
) -> dict[str, Any]:
    """Train `task.model` on `train_idx`, validating on `val_idx` each epoch.

    weights: optional, one per train_idx row; an epoch then draws len(train_idx) rows with
    replacement in proportion to them (rare situations more often at the same cost per
    epoch), instead of every row once.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    last_path = out_dir / LAST_NAME
    model = task.model
    opt = _optimizer(model, cfg)
    report = Reporter(progress, cfg.progress_interval_s)

    history: list[dict[str, Any]] = []
    best_val: float | None = None
    best_epoch: int | None = None
    bad_epochs = 0
    done_epochs = 0
    rng_state: torch.Tensor | None = None
    if resume and last_path.exists():
        last = _load_last(last_path, task, opt)
        history = list(last["history"])
        best_val, best_epoch = last["best_val_loss"], last["best_epoch"]
        bad_epochs, done_epochs = int(last["bad_epochs"]), int(last["epoch"])
        rng_state = last["torch_rng_state"]

    # A run that cannot be resumed (a PB's) keeps its best weights in memory and writes them
    # once at the end: each save of a PB copies, fsyncs and hashes 14 MB, and the
    # retrain-all-rows run improves on nearly every epoch. A resumable run still writes each
    # best epoch, because resuming relies on model.pt holding the best so far.
    best_state: dict[str, torch.Tensor] | None = None
    best_card: dict[str, Any] | None = None
    stage_s = {"train_s": 0.0, "validation_s": 0.0, "checkpoint_s": 0.0}

    n_train = len(train_idx)
    batches = math.ceil(n_train / cfg.batch_size)
    stopped = early_stopped = False
    run_samples, run_train_s, run_start = 0, 0.0, time.perf_counter()
    epoch_overhead = 1.0  # (train + validation + saving) / train time of the last epoch

    def save_last(epoch_done: int) -> None:
        if not cfg.resumable:
            return
        state = {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "epoch": epoch_done,
            "history": history,
            "best_val_loss": best_val,
            "best_epoch": best_epoch,
            "bad_epochs": bad_epochs,
            "torch_rng_state": torch.get_rng_state(),
            "fingerprint": task.fingerprint,
        }
        atomic_write(last_path, lambda p: torch.save(state, p))

    def progress_now(epoch: int, batch: int, loss: float | None, rate: float) -> Progress:
        left = (cfg.epochs - epoch) * n_train + max(0, n_train - batch * cfg.batch_size)
        return Progress(
            stage="train",
            epoch=epoch,
            epochs=cfg.epochs,
            batch=batch,
            batches=batches,
            train_loss=loss,
            val_loss=history[-1]["val_loss"] if history else None,
            best_val_loss=best_val,
            samples_per_s=rate,
            eta_s=left / rate * epoch_overhead if rate > 0 else None,
        )

    with torch_threads(cfg.num_threads), torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        if rng_state is not None:
            torch.set_rng_state(rng_state)  # dropout continues as if never interrupted
        epoch = done_epochs
        # A resumed run that had already early-stopped stays stopped (unless patience grew).
        early_stopped = bad_epochs >= cfg.patience_epochs
        last_epoch = done_epochs if early_stopped else cfg.epochs
        for epoch in range(done_epochs + 1, last_epoch + 1):
            model.train()
            # Shuffling keyed by (seed, epoch) needs no saved state to resume identically.
            order = epoch_order(train_idx, weights, np.random.default_rng([cfg.seed, epoch]))
            epoch_start = time.perf_counter()
            loss_sum, seen = 0.0, 0
            for b in range(batches):
                if stop is not None and stop.is_set():
                    stopped = True
                    break
                # Only the matrix products gain from a second thread. Gathering a batch, the
                # gradient norm and the optimiser step are element-wise or memory-bound and give
                # the same bits on one thread; on two, each of their parallel regions waits for
                # both cores, which on a machine shared with other jobs cost up to a scheduler
                # slice apiece (the step alone went from 6 to 70 ms).
                with torch_threads(1):
                    inputs, target = task.batch(
                        order[b * cfg.batch_size : (b + 1) * cfg.batch_size], True
                    )
                loss = action_loss(model(*inputs), target, task.bounds)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                with torch_threads(1):
                    _clip_and_step(model, opt, cfg.grad_clip)
                loss_sum += loss.detach().item() * len(target)
                seen += len(target)
                rate = seen / max(time.perf_counter() - epoch_start, 1e-9)
                report(progress_now(epoch, b + 1, loss_sum / seen, rate))
            train_s = time.perf_counter() - epoch_start
            run_samples += seen
            run_train_s += train_s
            stage_s["train_s"] += train_s
            if stopped:
                # Mid-epoch weights are kept, but the epoch counts as not done: a resume
                # runs it again from these weights.
                save_last(epoch - 1)
                break
            val_start = time.perf_counter()
            val_loss = _evaluate(task, val_idx, cfg.eval_batch_size)
            stage_s["validation_s"] += time.perf_counter() - val_start
            train_loss = loss_sum / max(seen, 1)
            improved = best_val is None or val_loss < best_val - cfg.min_delta
            if improved:
                best_val, best_epoch, bad_epochs = val_loss, epoch, 0
            else:
                bad_epochs += 1
            history.append(
                {
                    "epoch": epoch,
                    "train_loss": train_loss,
                    "val_loss": val_loss,
                    "samples_per_s": seen / max(train_s, 1e-9),
                    "wall_s": time.perf_counter() - epoch_start,
                }
            )
            save_start = time.perf_counter()
            if improved:
                metrics = {
                    "best_val_loss": val_loss,
                    "best_epoch": epoch,
                    "train_loss": train_loss,
                    "loss": "mse on scaled actions"
                    + (", saturated labels not pulled in" if task.bounds is not None else ""),
                }
                if cfg.resumable:
                    save_model(out_dir, model, task.card(metrics))
                else:
                    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                    best_card = task.card(metrics)
            save_last(epoch)
            stage_s["checkpoint_s"] += time.perf_counter() - save_start
            epoch_overhead = (time.perf_counter() - epoch_start) / max(train_s, 1e-9)
            report(progress_now(epoch, batches, train_loss, seen / max(train_s, 1e-9)), force=True)
            if bad_epochs >= cfg.patience_epochs:
                early_stopped = True
                break

    if best_state is not None and best_card is not None:
        save_start = time.perf_counter()
        model.load_state_dict(best_state)
        save_model(out_dir, model, best_card)
        stage_s["checkpoint_s"] += time.perf_counter() - save_start
    model.eval()
    model_path = out_dir / WEIGHTS_NAME
    result = {
        "kind": task.kind,
        "history": history,
        "best_val_loss": best_val,
        "best_epoch": best_epoch,
        "epochs_done": history[-1]["epoch"] if history else 0,
        "stopped": stopped,
        "early_stopped": early_stopped,
        "model_path": str(model_path) if best_epoch is not None else None,
        "n_train": n_train,
        "n_val": len(val_idx),
        "samples_per_s": run_samples / run_train_s if run_train_s > 0 else 0.0,
        "wall_s": time.perf_counter() - run_start,
        "stages": stage_s,
    }
    final_rate = float(result["samples_per_s"])
    final = replace(progress_now(epoch, batches, None, final_rate), eta_s=0.0, done=True)
    report(final, force=True)
    return result
