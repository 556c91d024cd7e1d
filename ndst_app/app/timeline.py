"""*Clean a session*'s timeline: the chosen take's speed over its own time axis.

A take's t_s is the simulator's clock (it starts with the app, and *Reset to start* sets it
back to 0), so ranges are picked and shown in the take's own time, 0 at its first row, and
turned into t_s only when the mark is written (interop/cleaning.py keeps t_s on disk).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ndst_app.data.session import Session
from ndst_app.interop.cleaning import (
    ExclusionState,
    clear_exclusions,
    exclude_range,
    exclude_session,
)

MAX_POINTS = 1200  # plotted rows at most (a 10-minute take has 12,000): a small payload
# The uPlot series of `plot_data`'s arrays, and the chart's options (panels.py builds it).
PLOT_SERIES = (
    {"label": "take time s"},
    {"label": "speed m/s", "stroke": "#1c7ed6", "width": 1.5},
    {"label": "range", "stroke": "#e03131", "width": 3},
    {"label": "excluded", "stroke": "#868e96", "width": 3},
)
PLOT_OPTIONS = {
    "title": "Speed over the take's time (s)",
    # Fixed: uPlot cannot auto-range series holding NaN.
    "scales": {"x": {"time": False}, "y": {"range": (0.0, 40.0)}},
    "aspect": 2.2,
    "padding": (12, 16, 0, 0),
}


@dataclass(frozen=True)
class TakeTimeline:
    """One session's speed against its own time."""

    session_id: str
    path: Path
    t0_s: float  # the take's first t_s (the simulator's clock at its first row)
    t_s: np.ndarray  # take time of each plotted row, 0 at the first
    speed_mps: np.ndarray  # speed of each plotted row
    excluded: tuple[tuple[float, float], ...]  # ranges already excluded, in take time
    excluded_all: bool  # the whole session is excluded

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if len(self.t_s) else 0.0


def load_timeline(path: Path) -> TakeTimeline:
    s = Session.open(path)
    t = s.column("t_s")
    v = s.column("speed_mps")
    t0 = float(t[0]) if len(t) else 0.0
    step = max(1, math.ceil(len(t) / MAX_POINTS))
    return TakeTimeline(
        s.meta.session_id,
        Path(path),
        t0,
        np.asarray(t[::step] - t0, float),
        np.asarray(v[::step], float),
        tuple((a - t0, b - t0) for a, b in s.meta.excluded),
        bool(s.meta.excluded_all),
    )


def plot_data(
    tl: TakeTimeline | None, from_s: float, to_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(take time, speed, speed inside the chosen range, speed inside excluded ranges); NaN
    outside each range, so each draws only where it applies."""
    if tl is None or not len(tl.t_s):
        nan = np.full(1, np.nan)
        return np.zeros(1), nan, nan, nan
    t, v = tl.t_s, tl.speed_mps
    lo, hi = min(from_s, to_s), max(from_s, to_s)
    chosen = np.where((t >= lo) & (t <= hi), v, np.nan)
    gone = np.zeros(len(t), bool)
    if tl.excluded_all:
        gone[:] = True
    for a, b in tl.excluded:
        gone |= (t >= a) & (t <= b)
    return t, v, chosen, np.where(gone, v, np.nan)


def describe(state: ExclusionState, t0_s: float) -> str:
    """The marks as the person set them, in the take's time."""
    if state.excluded_all or not state.ranges:
        return state.describe()
    spans = ", ".join(f"{a - t0_s:.1f}-{b - t0_s:.1f} s" for a, b in state.ranges)
    return (
        f"{state.label}: excluded {spans} (take time); {state.rows_left_out} of {state.rows} "
        "rows left out of training"
    )


def clean(path: Path, action: str, from_s: float, to_s: float) -> str:
    """Write one cleaning mark (`action` "range" in take time, "session" or "clear") and say
    what the session's marks are now; InteropError for a range that matches no row."""
    t0 = load_timeline(path).t0_s
    if action == "range":
        state = exclude_range(path, from_s + t0, to_s + t0)
    elif action == "session":
        state = exclude_session(path)
    elif action == "clear":
        state = clear_exclusions(path)
    else:
        raise ValueError(f"unknown cleaning action {action!r}")
    return describe(state, t0)
