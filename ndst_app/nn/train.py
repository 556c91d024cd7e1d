"""Training the BDM (step 0) and a PB on cached BDM features (step 2), with one shared loop.

The loop is plain: shuffle, batch, MSE on scaled targets, AdamW (Adam when weight_decay is
0, the authors' optimiser), gradient clipping, validation each epoch, a checkpoint on the best
validation loss, early stopping. It reports through a callback and checks a stop event
between batches instead of printing or reading globals, so the app can run it in a worker
process and show a progress bar.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ndst_app.nn.bdm import BDM
from ndst_app.nn.checkpoint import WEIGHTS_NAME, ModelError, load_pb, save_model
from ndst_app.nn.pb import PB
from ndst_app.nn.preprocess import ActionScale, InputConfig, adjust_brightness, to_tensor
from ndst_app.nn.stopping import StopEvent, check_stop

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
def _torch_threads(n: int) -> Iterator[None]:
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


def _seeded_model(seed: int, build: Callable[[], nn.Module]) -> nn.Module:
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
class _Task:
    """What differs between BDM and PB training; the loop itself is shared."""

    kind: str  # "BDM" or "PB"
    model: nn.Module
    # (sample indices, training?) -> (model inputs, scaled targets)
    batch: Callable[[np.ndarray, bool], tuple[tuple[torch.Tensor, ...], torch.Tensor]]
    card: Callable[[dict[str, Any]], dict[str, Any]]  # metrics -> the card to save
    fingerprint: dict[str, Any]  # must match on resume: same data, same split


class _Reporter:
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


def _evaluate(task: _Task, idx: np.ndarray, batch_size: int) -> float:
    task.model.eval()
    total = 0.0
    with torch.inference_mode():
        for start in range(0, len(idx), batch_size):
            with _torch_threads(1):  # see _fit: gathering rows is the same on one thread
                inputs, target = task.batch(idx[start : start + batch_size], False)
            total += float(F.mse_loss(task.model(*inputs), target, reduction="sum"))
    return total / (len(idx) * 3)


def _load_last(path: Path, task: _Task, opt: torch.optim.Optimizer) -> dict[str, Any]:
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


def _fit(
    task: _Task,
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    cfg: TrainConfig,
    out_dir: Path,
    progress: ProgressFn | None,
    stop: StopEvent | None,
    resume: bool,
) -> dict[str, Any]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    last_path = out_dir / LAST_NAME
    model = task.model
    opt = _optimizer(model, cfg)
    report = _Reporter(progress, cfg.progress_interval_s)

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
        tmp = last_path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(last_path)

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

    with _torch_threads(cfg.num_threads), torch.random.fork_rng(devices=[]):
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
            order = np.random.default_rng([cfg.seed, epoch]).permutation(train_idx)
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
                with _torch_threads(1):
                    inputs, target = task.batch(
                        order[b * cfg.batch_size : (b + 1) * cfg.batch_size], True
                    )
                loss = F.mse_loss(model(*inputs), target)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                with _torch_threads(1):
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
                    "loss": "mse on scaled actions",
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


def _check_len(name: str, array: np.ndarray, n: int, trailing: tuple[int, ...] = ()) -> None:
    if array.shape != (n, *trailing):
        raise ValueError(f"{name}: expected shape {(n, *trailing)}, got {array.shape}")
    if np.issubdtype(array.dtype, np.floating) and not np.isfinite(array).all():
        raise ValueError(f"{name}: contains NaN or infinite values")


def _card(
    scale: ActionScale, cfg: TrainConfig, data: dict[str, Any], extra: dict[str, Any] | None
) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """A card builder: our facts first, the caller's extra fields merged over them."""

    def build(metrics: dict[str, Any]) -> dict[str, Any]:
        card: dict[str, Any] = {
            "action_scale": scale.to_dict(),
            "train_config": asdict(cfg),
            "training_data": dict(data),
            "metrics": dict(metrics),
        }
        for key, value in (extra or {}).items():
            if isinstance(value, dict) and isinstance(card.get(key), dict):
                card[key] = {**card[key], **value}
            else:
                card[key] = value
        return card

    return build


def train_bdm(
    images: np.ndarray,
    speeds_mps: np.ndarray,
    actions: np.ndarray,
    cfg: TrainConfig,
    out_dir: Path,
    input_cfg: InputConfig,
    scale: ActionScale,
    progress: ProgressFn | None = None,
    stop: StopEvent | None = None,
    resume: bool = False,
    card_extra: dict[str, Any] | None = None,
    groups: np.ndarray | None = None,
) -> dict[str, Any]:
    """Train a BDM from scratch (or resume from out_dir/last.pt) and save the best to out_dir.

    images: (N, height_px, width_px, 3) uint8, already `crop_resize`d (a np.memmap is fine:
    only one batch at a time is converted to float). speeds_mps: (N,). actions: (N, 3) raw
    (steering, throttle, brake). groups: optional chunk id per sample for `chunk_split`;
    without it the split is per sample at random, as the authors did.
    Returns history and best metrics; model.pt/card.json hold the best validation epoch.
    """
    n = len(images)
    expected = (n, input_cfg.height_px, input_cfg.width_px, 3)
    if images.shape != expected or images.dtype != np.uint8:
        raise ValueError(
            f"train_bdm: images must be uint8 {expected} (crop_resize output), "
            f"got {images.dtype} {images.shape}"
        )
    speeds = np.asarray(speeds_mps, dtype=np.float32)
    raw = np.asarray(actions, dtype=np.float32)
    _check_len("speeds_mps", speeds, n)
    _check_len("actions", raw, n, (3,))
    targets = np.asarray(scale.scale(raw), dtype=np.float32)
    if groups is None:
        train_idx, val_idx = random_split(n, cfg.val_fraction, cfg.seed)
    else:
        train_idx, val_idx = chunk_split(groups, cfg.val_fraction, cfg.seed)
    aug_rng = np.random.default_rng([cfg.seed, 1])

    def batch(idx: np.ndarray, training: bool) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        idx = np.sort(idx)  # ascending reads are far faster from a memmap
        imgs = images[idx]
        if training and cfg.brightness_augment:
            imgs = adjust_brightness(imgs, aug_rng)
        x = to_tensor(imgs)
        return (x, torch.from_numpy(speeds[idx])), torch.from_numpy(targets[idx])

    data = {
        "n_samples": n,
        "n_train": len(train_idx),
        "n_val": len(val_idx),
        "split": "random" if groups is None else "chunks",
        "speed_mps_max": float(speeds.max()) if n else 0.0,
    }
    task = _Task(
        kind="BDM",
        model=_seeded_model(cfg.seed, lambda: BDM(input_cfg)),
        batch=batch,
        card=_card(scale, cfg, data, card_extra),
        fingerprint={
            "kind": "BDM",
            "n_samples": n,
            "n_val": len(val_idx),
            "seed": cfg.seed,
            "input_config": input_cfg.to_dict(),
            "action_scale": scale.to_dict(),
        },
    )
    return _fit(task, train_idx, val_idx, cfg, out_dir, progress, stop, resume)


def compute_features(
    bdm: BDM,
    images_uint8: np.ndarray,
    speeds: np.ndarray,
    batch_size: int = 256,
    progress: ProgressFn | None = None,
    stop: StopEvent | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Run the frozen BDM once over a driver's frames (`stop` polled per batch: Stopped).

    -> (BDM scaled actions (N, 3) float32, road features (N, F) float16). The features are
    all a PB needs from the images, so its training never touches the BDM again; float16
    halves their memory (F = 7040 at 200x66: about 14 KB per frame).
    """
    n = len(images_uint8)
    speeds_arr = np.array(speeds, dtype=np.float32)  # a writable copy for torch.from_numpy
    _check_len("speeds", speeds_arr, n)
    actions = np.empty((n, 3), dtype=np.float32)
    features = np.empty((n, bdm.road_features_size), dtype=np.float16)
    batches = math.ceil(n / batch_size)
    report = _Reporter(progress, 0.25)
    fp16_max = float(np.finfo(np.float16).max)
    bdm.eval()
    start = time.perf_counter()
    with torch.inference_mode():
        for b in range(batches):
            check_stop(stop, "caching the baseline's features")
            sl = slice(b * batch_size, (b + 1) * batch_size)
            x = to_tensor(np.asarray(images_uint8[sl]))
            act, road = bdm.forward_with_features(x, torch.from_numpy(speeds_arr[sl]))
            actions[sl] = act.numpy()
            features[sl] = road.clamp_max(fp16_max).numpy()
            rate = min(n, (b + 1) * batch_size) / max(time.perf_counter() - start, 1e-9)
            left = max(0, n - (b + 1) * batch_size)
            report(
                Progress("features", 0, 0, b + 1, batches, None, None, None, rate, left / rate),
                force=b + 1 == batches,
            )
    return actions, features


def train_pb(
    features: np.ndarray,
    bdm_actions: np.ndarray,
    speeds_mps: np.ndarray,
    target_speeds_mps: np.ndarray,
    actions_raw: np.ndarray,
    groups: np.ndarray,
    cfg: TrainConfig,
    out_dir: Path,
    scale: ActionScale,
    bdm_sha256: str,
    progress: ProgressFn | None = None,
    stop: StopEvent | None = None,
    card_extra: dict[str, Any] | None = None,
    resume: bool = False,
    head_refit: bool = True,
    lookahead: np.ndarray | None = None,
    retrain_all_rows: bool = False,
) -> dict[str, Any]:
    """Train a PB on one driver's data and save the best to out_dir.

    features and bdm_actions come from `compute_features` with the frozen BDM whose
    model.pt hashes to bdm_sha256; only these cached arrays are used, so the BDM cannot
    change. The PB gets the paper's four inputs: the BDM action, the road features, the
    speed, and target speed - speed. actions_raw: the driver's (N, 3) actions, the targets.
    groups: chunk id per sample; validation takes whole chunks (`chunk_split`).
    head_refit: then refit the output layer with dropout off (`refit_pb_head`).
    lookahead: optional (N, K) fifth input (`sim.lookahead`, an option, not the paper's).
    retrain_all_rows: an option, not the paper's: once early stopping has chosen the epoch
    count E, train again from the same initialisation on every row (the validation chunks
    too) for E epochs. Why: a gentle driver spends only seconds near its top speed, and the
    chunks held out for validation take a fifth of those away from the PB. The validation
    loss of that second run is in-sample; the card keeps the first run's figures as well.
    """
    n = len(features)
    if features.ndim != 2:
        raise ValueError(f"train_pb: features must be (N, F), got {features.shape}")
    bdm_act = np.asarray(bdm_actions, dtype=np.float32)
    speeds = np.asarray(speeds_mps, dtype=np.float32)
    speed_err = np.asarray(target_speeds_mps, dtype=np.float32) - speeds
    raw = np.asarray(actions_raw, dtype=np.float32)
    _check_len("bdm_actions", bdm_act, n, (3,))
    _check_len("speeds_mps", speeds, n)
    _check_len("target_speeds_mps", speed_err, n)
    _check_len("actions_raw", raw, n, (3,))
    _check_len("groups", np.asarray(groups), n)
    ahead = None
    if lookahead is not None:
        ahead = np.asarray(lookahead, dtype=np.float32)
        if ahead.ndim != 2 or ahead.shape[1] < 1:
            raise ValueError(f"train_pb: lookahead must be (N, K) with K >= 1, got {ahead.shape}")
        _check_len("lookahead", ahead, n, ahead.shape[1:])
    ahead_size = 0 if ahead is None else ahead.shape[1]
    targets = np.asarray(scale.scale(raw), dtype=np.float32)
    train_idx, val_idx = chunk_split(groups, cfg.val_fraction, cfg.seed)
    size = features.shape[1]
    # torch gathers float16 rows and widens them to float32 (exactly, as numpy does) about
    # 3x faster than numpy's fancy index + astype; the features stay float16 in memory.
    features_t = torch.as_tensor(np.ascontiguousarray(features))

    def batch(idx: np.ndarray, training: bool) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        road = features_t.index_select(0, torch.as_tensor(idx, dtype=torch.long)).float()
        inputs = (
            torch.from_numpy(bdm_act[idx]),
            road,
            torch.from_numpy(speeds[idx]),
            torch.from_numpy(speed_err[idx]),
        )
        if ahead is not None:
            inputs += (torch.from_numpy(ahead[idx]),)
        return inputs, torch.from_numpy(targets[idx])

    def task_for(train_rows: np.ndarray, run_cfg: TrainConfig, extra: dict[str, Any]) -> _Task:
        data = {
            "n_samples": n,
            "n_train": len(train_rows),
            "n_val": len(val_idx),
            "n_chunks": int(len(np.unique(groups))),
            "split": "chunks" if len(train_rows) < n else "chunks, then all rows",
            "speed_mps_max": float(speeds.max()) if n else 0.0,
        }
        return _Task(
            kind="PB",
            model=_seeded_model(run_cfg.seed, lambda: PB(size, lookahead_size=ahead_size)),
            batch=batch,
            card=_card(scale, run_cfg, data, {"parent_bdm_sha256": bdm_sha256, **extra}),
            fingerprint={
                "kind": "PB",
                "n_samples": n,
                "n_train": len(train_rows),
                "n_val": len(val_idx),
                "seed": run_cfg.seed,
                "road_features_size": size,
                "lookahead_size": ahead_size,
                "bdm_sha256": bdm_sha256,
                "action_scale": scale.to_dict(),
            },
        )

    result = _fit(
        task_for(train_idx, cfg, card_extra or {}),
        train_idx,
        val_idx,
        cfg,
        out_dir,
        progress,
        stop,
        resume,
    )
    stages = dict(result["stages"])
    if retrain_all_rows and result["model_path"] and not result["stopped"]:
        first = {k: result[k] for k in ("best_val_loss", "best_epoch", "epochs_done", "wall_s")}
        epochs = int(result["best_epoch"])
        all_cfg = replace(cfg, epochs=epochs, patience_epochs=epochs, resumable=False)
        extra = {**(card_extra or {}), "retrain_all_rows": first}
        train_idx = np.arange(n)
        result = _fit(
            task_for(train_idx, all_cfg, extra),
            train_idx,
            val_idx,
            all_cfg,
            out_dir,
            progress,
            stop,
            False,
        ) | {"retrain_all_rows": first}
        stages |= {f"retrain_{k}": v for k, v in result["stages"].items()}
    if head_refit and result["model_path"] and not result["stopped"]:
        refit_start = time.perf_counter()
        result["head_refit"] = refit_pb_head(out_dir, batch, train_idx, val_idx, cfg)
        stages["head_refit_s"] = time.perf_counter() - refit_start
    # Seconds per stage of the whole call (the run's own result keeps its own figures).
    result["stages"] = stages
    return result


def _hidden_and_targets(
    pb: PB, batch: Callable[[np.ndarray, bool], Any], idx: np.ndarray, batch_size: int
) -> tuple[np.ndarray, np.ndarray]:
    hs, ys = [], []
    with torch.inference_mode():
        for start in range(0, len(idx), batch_size):
            with _torch_threads(1):  # see _fit
                inputs, target = batch(idx[start : start + batch_size], False)
            hs.append(pb.hidden(*inputs).double().numpy())
            ys.append(target.double().numpy())
    return np.concatenate(hs), np.concatenate(ys)


def refit_pb_head(
    out_dir: Path,
    batch: Callable[[np.ndarray, bool], Any],
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    cfg: TrainConfig,
    ridge: float = 1e-6,
) -> dict[str, Any]:
    """Refit the saved PB's linear head by least squares on its dropout-off activations.

    Why: the PB is trained with dropout after its first dense layer, and the ReLU layer after
    it makes the network's output with dropout off (driving) differ from its mean output with
    dropout on (what the MSE fitted). On style A this shift was -0.005 to -0.012 of throttle,
    and a gentle driver's approach to 30 m/s moves by about 15 % per 0.005 of throttle. The
    head is linear, so the exact least-squares fit to the training targets is one solve.
    It is kept only if the validation loss improves; the card records both losses.
    `ridge` is relative to the mean diagonal of the normal equations (the bias is not
    regularised). `batch(idx, training)` gives the PB's inputs and scaled targets.
    """
    with _torch_threads(cfg.num_threads):
        pb, card = load_pb(out_dir)
        h, y = _hidden_and_targets(pb, batch, train_idx, cfg.eval_batch_size)
        hv, yv = _hidden_and_targets(pb, batch, val_idx, cfg.eval_batch_size)
    w0 = pb.head.weight.detach().double().numpy().T
    b0 = pb.head.bias.detach().double().numpy()
    a = np.hstack([h, np.ones((len(h), 1))])
    gram = a.T @ a
    reg = np.eye(len(gram)) * ridge * float(np.mean(np.diag(gram)))
    reg[-1, -1] = 0.0
    solution = np.linalg.solve(gram + reg, a.T @ y)
    w1, b1 = solution[:-1], solution[-1]

    def mse(hh: np.ndarray, yy: np.ndarray, w: np.ndarray, b: np.ndarray) -> float:
        return float(np.mean((hh @ w + b - yy) ** 2))

    report: dict[str, Any] = {
        "train_loss_before": mse(h, y, w0, b0),
        "train_loss_after": mse(h, y, w1, b1),
        "val_loss_before": mse(hv, yv, w0, b0),
        "val_loss_after": mse(hv, yv, w1, b1),
    }
    report["kept"] = bool(report["val_loss_after"] < report["val_loss_before"])
    if report["kept"]:
        with torch.no_grad():
            pb.head.weight.copy_(torch.from_numpy(w1.T))
            pb.head.bias.copy_(torch.from_numpy(b1))
        card["metrics"] = {**card["metrics"], "val_loss_after_head_refit": report["val_loss_after"]}
    card["head_refit"] = report
    save_model(out_dir, pb, card)
    return report
