"""Training the BDM (step 0) and a PB on cached BDM features (step 2), over the shared loop
in `nn.fit`."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ndst_app.nn.balance import balanced_rows, row_repeats
from ndst_app.nn.bdm import BDM
from ndst_app.nn.checkpoint import load_pb, save_model
from ndst_app.nn.fit import (
    LAST_NAME,
    Progress,
    ProgressFn,
    Reporter,
    StopEvent,
    Task,
    TrainConfig,
    chunk_split,
    fit,
    random_split,
    saturated_targets,
    seeded_model,
    torch_threads,
)
from ndst_app.nn.pb import PB
from ndst_app.nn.preprocess import (
    ACTION_HIGH,
    ACTION_LOW,
    ActionScale,
    InputConfig,
    adjust_brightness,
    to_tensor,
)
from ndst_app.nn.stopping import check_stop
from ndst_app.personalize_config import SATURATION_MODES

__all__ = [
    "LAST_NAME",
    "Progress",
    "StopEvent",
    "TrainConfig",
    "chunk_split",
    "compute_features",
    "random_split",
    "refit_pb_head",
    "train_bdm",
    "train_pb",
]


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
    task = Task(
        kind="BDM",
        model=seeded_model(cfg.seed, lambda: BDM(input_cfg)),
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
    return fit(task, train_idx, val_idx, cfg, out_dir, progress, stop, resume)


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
    report = Reporter(progress, 0.25)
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
    bands: np.ndarray | None = None,
    balance_strength: float = 0.0,
    road_dropout: float = 0.0,
    saturation: str = "off",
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
    bands, balance_strength: an option, not the paper's: an integer situation per row; each
    epoch draws its rows in proportion to `nn.balance.row_repeats` (rare bands more often, the
    same number of rows per epoch), and the head refit weighs them alike; validation rows are
    never reweighted.
    road_dropout: an option, not the paper's (`PB`): dropout on the road path in training.
    saturation: an option, not the paper's ("off"): a prediction past the range the car applies
    costs nothing where its label sits at that bound (`action_bounds`, `nn.fit.action_loss`),
    in training, validation and the head refit.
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
    if bands is not None:
        bands = np.asarray(bands)
        _check_len("bands", bands, n)

    bounds = action_bounds(scale, saturation)

    def row_weights(rows: np.ndarray) -> np.ndarray | None:
        if bands is None or balance_strength == 0:
            return None
        return row_repeats(bands, rows, balance_strength).astype(np.float64)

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

    def task_for(train_rows: np.ndarray, run_cfg: TrainConfig, extra: dict[str, Any]) -> Task:
        data = {
            "n_samples": n,
            "n_train": len(train_rows),
            "n_val": len(val_idx),
            "n_chunks": int(len(np.unique(groups))),
            "split": "chunks" if len(train_rows) < n else "chunks, then all rows",
            "balance_strength": balance_strength if bands is not None else 0.0,
            "road_dropout": road_dropout,
            "speed_mps_max": float(speeds.max()) if n else 0.0,
            "saturation": saturation,
        }
        return Task(
            kind="PB",
            model=seeded_model(
                run_cfg.seed, lambda: PB(size, lookahead_size=ahead_size, road_dropout=road_dropout)
            ),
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
                "saturation": saturation,
            },
            bounds=bounds,
        )

    result = fit(
        task_for(train_idx, cfg, card_extra or {}),
        train_idx,
        val_idx,
        cfg,
        out_dir,
        progress,
        stop,
        resume,
        row_weights(train_idx),
    )
    stages = dict(result["stages"])
    if retrain_all_rows and result["model_path"] and not result["stopped"]:
        first = {k: result[k] for k in ("best_val_loss", "best_epoch", "epochs_done", "wall_s")}
        epochs = int(result["best_epoch"])
        all_cfg = replace(cfg, epochs=epochs, patience_epochs=epochs, resumable=False)
        extra = {**(card_extra or {}), "retrain_all_rows": first}
        train_idx = np.arange(n)
        result = fit(
            task_for(train_idx, all_cfg, extra),
            train_idx,
            val_idx,
            all_cfg,
            out_dir,
            progress,
            stop,
            False,
            row_weights(train_idx),
        ) | {"retrain_all_rows": first}
        stages |= {f"retrain_{k}": v for k, v in result["stages"].items()}
    if head_refit and result["model_path"] and not result["stopped"]:
        refit_start = time.perf_counter()
        # Weighted like training: a row repeated k times is a k-fold least-squares weight.
        refit_rows = train_idx
        if bands is not None and balance_strength > 0:
            refit_rows = balanced_rows(bands, train_idx, balance_strength)
        result["head_refit"] = refit_pb_head(
            out_dir, batch, refit_rows, val_idx, cfg, bounds=bounds
        )
        stages["head_refit_s"] = time.perf_counter() - refit_start
    # Seconds per stage of the whole call (the run's own result keeps its own figures).
    result["stages"] = stages
    return result


def action_bounds(scale: ActionScale, saturation: str) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The bounds where a label saturates, in the scaled units the PB predicts, or None
    ("off"). "full": full lock (steering +-1) and full pedal (throttle or brake 1); "all":
    zero pedal as well, the whole range the car applies."""
    if saturation == "off":
        return None
    if saturation not in SATURATION_MODES:
        modes = ", ".join(SATURATION_MODES)
        raise ValueError(f"saturation must be one of {modes}, got {saturation!r}")
    low = ACTION_LOW.astype(np.float32)
    if saturation == "full":
        low[1:] = -np.inf  # zero pedal stays a plain label
    high = ACTION_HIGH.astype(np.float32)
    return torch.as_tensor(scale.scale(low)), torch.as_tensor(scale.scale(high))


def _hidden_and_targets(
    pb: PB, batch: Callable[[np.ndarray, bool], Any], idx: np.ndarray, batch_size: int
) -> tuple[np.ndarray, np.ndarray]:
    hs, ys = [], []
    with torch.inference_mode():
        for start in range(0, len(idx), batch_size):
            with torch_threads(1):  # see _fit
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
    bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
    passes: int = 5,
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
    With `bounds` (saturation-aware training) the fit and the losses leave out a prediction
    past a bound its label sits at: `passes` least-squares solves, each on the targets with
    those labels replaced by the previous solve's predictions (`nn.fit.saturated_targets`).
    """
    with torch_threads(cfg.num_threads):
        pb, card = load_pb(out_dir)
        h, y = _hidden_and_targets(pb, batch, train_idx, cfg.eval_batch_size)
        hv, yv = _hidden_and_targets(pb, batch, val_idx, cfg.eval_batch_size)
    w0 = pb.head.weight.detach().double().numpy().T
    b0 = pb.head.bias.detach().double().numpy()
    a = np.hstack([h, np.ones((len(h), 1))])
    gram = a.T @ a
    reg = np.eye(len(gram)) * ridge * float(np.mean(np.diag(gram)))
    reg[-1, -1] = 0.0

    def effective(pred: np.ndarray, yy: np.ndarray) -> np.ndarray:
        return saturated_targets(torch.from_numpy(pred), torch.from_numpy(yy), bounds).numpy()

    w1, b1 = w0, b0
    for _ in range(passes if bounds is not None else 1):
        # Each pass fits the targets the previous solution leaves at a bound (majorize-minimize).
        solution = np.linalg.solve(gram + reg, a.T @ effective(h @ w1 + b1, y))
        w1, b1 = solution[:-1], solution[-1]

    def mse(hh: np.ndarray, yy: np.ndarray, w: np.ndarray, b: np.ndarray) -> float:
        pred = hh @ w + b
        return float(np.mean((pred - effective(pred, yy)) ** 2))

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
