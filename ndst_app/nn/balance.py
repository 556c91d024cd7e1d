"""Repeat the training rows of rare groups, so that a few seconds of a situation weigh.

A row of a group with `c` training rows is shown `(c_max / c) ** strength` times per epoch
(rounded, capped at `max_repeat`): rare groups weigh more without a single row dominating.
Validation rows are never repeated, so early stopping still judges the driver's real mix.
What the groups are is the caller's (`analysis.row_balance` bands a PB's rows by situation).
"""

from __future__ import annotations

import numpy as np

MAX_REPEAT = 8  # no row is shown more than this many times per epoch
MIN_GROUP_ROWS = 20  # groups smaller than this are noise, not a situation: not boosted


def row_repeats(
    bands: np.ndarray, rows: np.ndarray, strength: float, max_repeat: int = MAX_REPEAT
) -> np.ndarray:
    """How many times each of `rows` (indices into `bands`) appears in a training epoch.

    strength 0 gives every row once (the authors' plain MSE); 1 would give every band the
    same weight (up to the cap). Counts are taken over `rows` only, so the held-out chunks do
    not change what the training rows weigh.
    """
    if not strength >= 0:
        raise ValueError(f"balance strength must be >= 0, got {strength}")
    rows = np.asarray(rows, dtype=np.int64)
    out = np.ones(len(rows), dtype=np.int64)
    if strength == 0 or len(rows) == 0:
        return out
    _, inverse, counts = np.unique(bands[rows], return_inverse=True, return_counts=True)
    factor = (counts.max() / counts) ** strength
    factor[counts < MIN_GROUP_ROWS] = 1.0
    repeat = np.clip(np.rint(factor), 1, max_repeat).astype(np.int64)
    return repeat[inverse]


def balanced_rows(
    bands: np.ndarray, rows: np.ndarray, strength: float, max_repeat: int = MAX_REPEAT
) -> np.ndarray:
    """`rows` with each repeated `row_repeats` times (the epoch's rows before shuffling)."""
    rows = np.asarray(rows, dtype=np.int64)
    return np.repeat(rows, row_repeats(bands, rows, strength, max_repeat))


def epoch_order(
    train_idx: np.ndarray, weights: np.ndarray | None, rng: np.random.Generator
) -> np.ndarray:
    """One epoch's rows: every row once in random order, or, with weights (one positive
    number per row), len(train_idx) rows drawn with replacement in proportion to them, so that
    balancing costs no more per epoch than plain training."""
    if weights is None:
        return rng.permutation(train_idx)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != np.shape(train_idx) or not (np.isfinite(w) & (w > 0)).all():
        raise ValueError("epoch_order: weights must be one positive number per training row")
    return rng.choice(train_idx, len(train_idx), p=w / w.sum())
