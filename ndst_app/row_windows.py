"""Time windows over recorded rows that never reach past the rows' own stretch of driving.

Measures over a driver's rows (coverage, the envelope) concatenate several sessions, each
with gaps where rows were left out (no frame, excluded, an excursion off the road). A window
that ran across such a seam would mix two drives: a target that seems steady for 10 s when
the session before ended at another, or a mean ax made of the last seconds of one take and
the first of the next. So every window here is clipped to its run: a run number per row, the
same within one unbroken stretch of one drive (`runs_of_picks`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def runs_of(labels: np.ndarray | None, n: int, name: str = "segment_ids") -> np.ndarray:
    """A run number per row, changing wherever `labels` (one per row: segment ids, or run
    numbers already) does; None: one run. A `labels` of another length is refused, naming
    it `name`."""
    if labels is None or n == 0:
        return np.zeros(n, dtype=np.int64)
    ids = np.asarray(labels)
    if ids.shape != (n,):
        raise ValueError(f"{name} has shape {ids.shape}, expected ({n},)")
    return np.concatenate([[0], np.cumsum(ids[1:] != ids[:-1])])


def stretches(rows: np.ndarray) -> np.ndarray:
    """A run number per entry of `rows` (row indices of one drive, ascending), new wherever
    a row was skipped."""
    rows = np.asarray(rows)
    if rows.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([[0], np.cumsum(np.diff(rows) != 1)])


def runs_of_picks(picks: Sequence[np.ndarray]) -> np.ndarray:
    """Run numbers for the picked rows of several drives, concatenated in order: a new run at
    each drive and at each gap within one."""
    parts, first = [], 0
    for rows in picks:
        runs = stretches(rows)
        parts.append(runs + first)
        first += int(runs[-1]) + 1 if runs.size else 0
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def run_bounds(runs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each row's run start and end (exclusive), and the bounds of all runs in order."""
    runs = np.asarray(runs)
    n = len(runs)
    bounds = np.concatenate([[0], np.flatnonzero(runs[1:] != runs[:-1]) + 1, [n]])
    run_of = np.searchsorted(bounds, np.arange(n), side="right") - 1
    return bounds[run_of], bounds[run_of + 1], bounds


def rows_into_run(runs: np.ndarray) -> np.ndarray:
    """Each row's index within its run: how many rows of its own drive came before it."""
    first, _, _ = run_bounds(runs)
    return np.arange(len(first)) - first


def window_mean(x: np.ndarray, runs: np.ndarray, half_rows: int) -> np.ndarray:
    """`x` averaged over the rows within `half_rows` of each row, in the same run.

    Non-finite rows stay NaN and are left out of their neighbours' means; near a run's ends
    the window holds only the rows that exist. Prefix sums, so any length works, a run
    shorter than the window included.
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    if half_rows <= 0 or not n:
        return x
    finite = np.isfinite(x)
    sums = np.concatenate([[0.0], np.cumsum(np.where(finite, x, 0.0))])
    counts = np.concatenate([[0], np.cumsum(finite)])
    first, end, _ = run_bounds(runs)
    i = np.arange(n)
    lo = np.maximum(i - half_rows, first)
    hi = np.minimum(i + half_rows + 1, end)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (sums[hi] - sums[lo]) / (counts[hi] - counts[lo])
    return np.where(finite, mean, np.nan)


def recent_max(x: np.ndarray, runs: np.ndarray, window: int) -> np.ndarray:
    """Each row's highest value over itself and the `window` rows before it in its run
    (non-finite values count as -inf)."""
    x = np.where(np.isfinite(x), np.asarray(x, dtype=float), -np.inf)
    if window <= 0 or len(x) == 0:
        return x
    out = np.empty_like(x)
    _, _, bounds = run_bounds(runs)
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        padded = np.concatenate([np.full(window, -np.inf), x[a:b]])
        out[a:b] = np.lib.stride_tricks.sliding_window_view(padded, window + 1).max(axis=1)
    return out
