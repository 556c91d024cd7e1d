"""Speed of the networks on this machine, for `ndst-app bench` (measures, asserts nothing)."""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ndst_app.nn.bdm import BDM
from ndst_app.nn.fit import TrainConfig, torch_threads
from ndst_app.nn.pb import NDST, PB
from ndst_app.nn.preprocess import ActionScale, InputConfig, crop_resize, to_tensor
from ndst_app.nn.train import compute_features, train_bdm, train_pb


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def bench_nn(
    train_samples: int = 1536, pb_samples: int = 4096, feature_frames: int = 1024, seed: int = 0
) -> dict[str, float]:
    """Median single-frame latencies (ms) and throughputs (samples or frames per second).

    Uses random pixels: the cost of these networks does not depend on the image content.
    Takes about half a minute on 2 cores.

    The training figures are one epoch of the training loop alone (no decoding, feature
    caching, validation, checkpoints, head refit or second run, one process on an otherwise
    idle core): the loop's own speed, not a personalize run's wall time, which
    `ndst_app.benches.personalize` measures end to end.
    """
    input_cfg = InputConfig()
    scale = ActionScale()
    rng = np.random.default_rng(seed)
    src = (input_cfg.source_height_px, input_cfg.source_width_px, 3)
    frame = rng.integers(0, 256, size=src, dtype=np.uint8)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        bdm = BDM(input_cfg).eval()
        pb = PB(bdm.road_features_size).eval()
    policy = NDST(bdm, pb, scale)
    results: dict[str, float] = {}

    with torch_threads(1), torch.inference_mode():
        x = to_tensor(crop_resize(frame, input_cfg))
        speed = torch.tensor([15.0])
        target = torch.tensor([20.0])
        results["preprocess_1frame_ms"] = _median_ms(
            lambda: to_tensor(crop_resize(frame, input_cfg)), 200
        )
        results["bdm_forward_1frame_1thread_ms"] = _median_ms(lambda: bdm(x, speed), 300)
        results["bdm_pb_forward_1frame_1thread_ms"] = _median_ms(
            lambda: policy(x, speed, target), 300
        )
        results["predict_frame_bdm_pb_1thread_ms"] = _median_ms(
            lambda: policy.predict_frame(frame, 15.0, 20.0), 200
        )

    h, w = input_cfg.height_px, input_cfg.width_px
    images = rng.integers(
        0, 256, size=(max(train_samples, feature_frames), h, w, 3), dtype=np.uint8
    )
    for threads in (1, 2):
        with torch_threads(threads):
            compute_features(bdm, images[:64], np.zeros(64, np.float32))  # warm-up
            t0 = time.perf_counter()
            compute_features(
                bdm, images[:feature_frames], np.full(feature_frames, 10.0, np.float32)
            )
            results[f"feature_cache_{threads}thread_frames_per_s"] = feature_frames / (
                time.perf_counter() - t0
            )

    with tempfile.TemporaryDirectory() as tmp:
        n = train_samples
        speeds = rng.uniform(0, 30, n).astype(np.float32)
        actions = rng.uniform(0, 1, (n, 3)).astype(np.float32)
        cfg = TrainConfig(epochs=1, batch_size=64, num_threads=2, val_fraction=0.1)
        out = train_bdm(images[:n], speeds, actions, cfg, Path(tmp) / "bdm", input_cfg, scale)
        results["bdm_train_2thread_samples_per_s"] = float(out["samples_per_s"])

        m = pb_samples
        feats = rng.uniform(0, 1, (m, bdm.road_features_size)).astype(np.float16)
        groups = np.arange(m) // 200
        pb_args = (
            feats,
            rng.normal(0, 1, (m, 3)).astype(np.float32),
            rng.uniform(0, 30, m).astype(np.float32),
            rng.uniform(0, 30, m).astype(np.float32),
            rng.uniform(0, 1, (m, 3)).astype(np.float32),
            groups,
        )
        cfg_pb = TrainConfig(epochs=1, batch_size=64, num_threads=1, val_fraction=0.1)
        out = train_pb(*pb_args, cfg_pb, Path(tmp) / "pb", scale, "0" * 64)
        results["pb_train_1thread_samples_per_s"] = float(out["samples_per_s"])
    return results


if __name__ == "__main__":
    for key, value in bench_nn().items():
        print(f"{key:40s} {value:10.2f}")
