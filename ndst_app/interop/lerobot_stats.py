"""Per-episode and dataset statistics in LeRobot's layout (episodes_stats.jsonl, stats.json):
min/max/mean/std/count per feature, images per channel in [0, 1]."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

__all__ = ["aggregate", "image_stats", "stats"]

# Frames decoded per episode for the image statistics (LeRobot samples a few too).
_STATS_FRAMES = 60


def stats(values: np.ndarray) -> dict[str, list[Any]]:
    """min/max/mean/std/count over axis 0, as LeRobot's episodes_stats.jsonl holds them."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    return {
        "min": v.min(0).tolist(),
        "max": v.max(0).tolist(),
        "mean": v.mean(0).tolist(),
        "std": v.std(0).tolist(),
        "count": [len(v)],
    }


def image_stats(jpegs: Sequence[bytes]) -> dict[str, list[Any]]:
    # Per channel, in [0, 1], shaped (3, 1, 1): what LeRobot computes for camera features.
    pick = np.unique(np.linspace(0, len(jpegs) - 1, min(len(jpegs), _STATS_FRAMES)).astype(int))
    frames = []
    for i in pick:
        bgr = cv2.imdecode(np.frombuffer(jpegs[i], np.uint8), cv2.IMREAD_COLOR)
        if bgr is not None:
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).reshape(-1, 3) / 255.0)
    px = np.concatenate(frames) if frames else np.zeros((1, 3))

    def shaped(a: np.ndarray) -> list[Any]:
        return [[[float(x)]] for x in a]

    return {
        "min": shaped(px.min(0)),
        "max": shaped(px.max(0)),
        "mean": shaped(px.mean(0)),
        "std": shaped(px.std(0)),
        "count": [len(frames)],
    }


def aggregate(per_episode: list[dict[str, dict[str, list[Any]]]]) -> dict[str, Any]:
    """Dataset-wide stats from per-episode ones (pooled mean and variance)."""
    out: dict[str, Any] = {}
    for key in per_episode[0]:
        parts = [e[key] for e in per_episode]
        counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
        means = np.array([p["mean"] for p in parts], dtype=np.float64)
        stds = np.array([p["std"] for p in parts], dtype=np.float64)
        w = (counts / max(counts.sum(), 1.0)).reshape((-1,) + (1,) * (means.ndim - 1))
        mean = (w * means).sum(0)
        var = (w * (stds**2 + (means - mean) ** 2)).sum(0)
        out[key] = {
            "min": np.min([p["min"] for p in parts], axis=0).tolist(),
            "max": np.max([p["max"] for p in parts], axis=0).tolist(),
            "mean": mean.tolist(),
            "std": np.sqrt(var).tolist(),
            "count": [int(counts.sum())],
        }
    return out
