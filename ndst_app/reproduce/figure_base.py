"""What the report's figures are drawn from: a drive's arrays (`DriveData`), and figures of a
fixed size in pixels written as PNG (`new_figure`, `save_figure`).

matplotlib with the Agg backend only (no display).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ndst_app.analysis.metrics import (  # noqa: E402
    STRAIGHT_CURVATURE_1PM,
    load_session_track,
    trace_from_session,
)
from ndst_app.data.session import Session  # noqa: E402
from ndst_app.sim.track import Track  # noqa: E402

DPI = 100
ROAD_TYPES = ("straight", "left", "right")
_ARRAYS = (
    "t_s",
    "progress_m",
    "speed_mps",
    "target_mps",
    "ax_mps2",
    "ay_mps2",
    "x_m",
    "y_m",
    "station_m",
    "throttle",
    "brake",
    "curvature_1pm",
)


@dataclass(frozen=True)
class FigureInfo:
    """A written figure, as the report lists it."""

    file: str  # name inside the figures folder
    title: str
    caption: str
    width_px: int
    height_px: int


@dataclass
class DriveData:
    """One drive's arrays for plotting (one or more sessions, concatenated)."""

    name: str
    track: Track | None  # None when sessions on different tracks were pooled
    t_s: np.ndarray
    progress_m: np.ndarray  # distance along the track since the drive's start
    speed_mps: np.ndarray
    target_mps: np.ndarray
    ax_mps2: np.ndarray
    ay_mps2: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    station_m: np.ndarray
    throttle: np.ndarray
    brake: np.ndarray
    curvature_1pm: np.ndarray  # of the track at each row (NaN without a track)
    color: str = "k"
    linestyle: str = "-"
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def along_m(self) -> np.ndarray:
        """Station unwrapped along the drive: a start projected just behind the line of a
        closed track (station 13,308.9 of 13,309) counts as 0, not as a lap ahead."""
        if not len(self):
            return self.station_m
        s0 = float(self.station_m[0])
        if self.track is not None and self.track.closed and s0 > self.track.length_m / 2:
            s0 -= self.track.length_m
        return s0 + (self.progress_m - self.progress_m[0])

    def road_mask(self, road: str) -> np.ndarray:
        k = self.curvature_1pm
        if road == "straight":
            return np.abs(k) <= STRAIGHT_CURVATURE_1PM
        if road == "left":
            return k > STRAIGHT_CURVATURE_1PM
        if road == "right":
            return k < -STRAIGHT_CURVATURE_1PM
        return np.ones(len(k), dtype=bool)


def drive_data(
    sessions: Sequence[Session | Path | str], name: str, color: str = "k", linestyle: str = "-"
) -> DriveData:
    """A drive (or a driver's pooled recordings) from sessions."""
    parts: dict[str, list[np.ndarray]] = {}
    tracks = []
    for s in sessions:
        session = s if isinstance(s, Session) else Session.open(s)
        track = load_session_track(session)
        tracks.append(track)
        tr = trace_from_session(session, track)
        progress = tr.progress_m if tr.progress_m is not None else np.zeros(len(tr))
        k = (
            track.curvature_at(np.nan_to_num(tr.station_m))
            if track is not None
            else np.full(len(tr), np.nan)
        )
        cols = {
            "t_s": tr.t_s,
            "progress_m": progress,
            "speed_mps": tr.speed_mps,
            "target_mps": tr.target_speed_mps,
            "ax_mps2": tr.ax_mps2,
            "ay_mps2": tr.ay_mps2,
            "x_m": np.asarray(session.column("x_m"), float),
            "y_m": np.asarray(session.column("y_m"), float),
            "station_m": tr.station_m,
            "throttle": tr.throttle,
            "brake": tr.brake,
            "curvature_1pm": np.asarray(k, float),
        }
        for key, arr in cols.items():
            parts.setdefault(key, []).append(np.asarray(arr, float))
    if not parts:
        arrays = {k: np.zeros(0) for k in _ARRAYS}
    else:
        arrays = {k: np.concatenate(v) for k, v in parts.items()}
    names = {t.name for t in tracks if t is not None}
    track = next((t for t in tracks if t is not None), None) if len(names) == 1 else None
    return DriveData(name, track, color=color, linestyle=linestyle, **arrays)


def new_figure(width_px: int, height_px: int, nrows: int, ncols: int, **kw: Any):
    return plt.subplots(
        nrows, ncols, figsize=(width_px / DPI, height_px / DPI), dpi=DPI, squeeze=False, **kw
    )


def save_figure(fig: Any, out_dir: Path, file: str, title: str, caption: str) -> FigureInfo:
    out_dir.mkdir(parents=True, exist_ok=True)
    width, height = (int(round(v)) for v in fig.get_size_inches() * DPI)
    fig.savefig(out_dir / file, dpi=DPI, format="png")
    plt.close(fig)
    return FigureInfo(file, title, caption, width, height)


def no_data(ax: Any, text: str = "no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.5")
