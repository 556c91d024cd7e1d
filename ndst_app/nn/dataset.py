"""Sessions on disk -> the arrays the trainers take (network-size images, speeds, labels).

Frames are decoded and cropped once per training run, with a small thread pool (OpenCV
releases the GIL), into one preallocated uint8 array: 90k network-size frames are 3.6 GB.
Rows excluded by the session's cleaning marks, and rows without an image, are left out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ndst_app.data.session import Session, SessionError
from ndst_app.nn.preprocess import InputConfig, crop_resize
from ndst_app.nn.stopping import StopEvent, check_stop

PROGRESS_EVERY = 128  # decoded frames between two progress reports and stop polls


@dataclass
class DriveArrays:
    """Training samples from one or more sessions, row-aligned."""

    images: np.ndarray  # (N, H, W, 3) uint8, already crop_resized to the network's input
    speeds_mps: np.ndarray  # (N,) float32
    target_speeds_mps: np.ndarray  # (N,) float32
    actions: np.ndarray  # (N, 3) float32 raw steering, throttle, brake labels
    groups: np.ndarray  # (N,) int64 chunk ids: validation takes whole chunks of driving
    stations_m: np.ndarray  # (N,) float64 station along the session's track
    sessions: list[str]  # the sessions used, in order
    session_rows: list[int]  # rows taken from each session, in order (they sum to N)
    # per session, rows left out (excluded, not asked for by `rows`, or without an image)
    left_out: dict[str, int]

    def __len__(self) -> int:
        return len(self.speeds_mps)


# What the networks take from a row besides its image; each must be a number.
_FINITE_COLUMNS = ("t_s", "speed_mps", "target_speed_mps", "steering", "throttle", "brake")


def require_validation_chunks(arrays: DriveArrays, chunk_s: float) -> None:
    """Training validates on whole chunks of driving and needs two of them: a SessionError
    naming the sessions when there is less (a 1-row session, 5 s of driving)."""
    chunks = len(np.unique(arrays.groups))
    if chunks < 2:
        names = ", ".join(arrays.sessions)
        raise SessionError(
            f"{names}: {len(arrays)} usable row(s) make {chunks} chunk(s) of {chunk_s:g} s; "
            f"training holds whole chunks out for validation and needs at least 2 "
            f"(more than {chunk_s:g} s of driving)"
        )


def usable_rows(session: Session) -> np.ndarray:
    """The rows a network trains on: not excluded by cleaning, with a camera frame."""
    has_image = session.column("image") != ""
    return np.flatnonzero(session.training_mask() & has_image)


def load_drive_arrays(
    paths: Sequence[str | Path],
    input_cfg: InputConfig,
    chunk_s: float = 10.0,
    threads: int = 2,
    progress: Callable[[int, int], None] | None = None,
    stop: StopEvent | None = None,
    rows: Sequence[np.ndarray] | None = None,
) -> DriveArrays:
    """Decode every usable frame of the sessions into network-size arrays.

    `rows`: per session, the row indices to load, each a subset of its `usable_rows` (the
    default: all of them). `progress(done, total)` is called every PROGRESS_EVERY frames;
    `stop` is polled as often and raises Stopped (the frames not yet decoded are never
    started)."""
    sessions = [Session.open(p) for p in paths]
    if rows is None:
        rows = [usable_rows(s) for s in sessions]
    elif len(rows) != len(sessions):
        raise ValueError(f"rows for {len(rows)} sessions, {len(sessions)} sessions given")
    total = int(sum(len(r) for r in rows))
    if total == 0:
        names = ", ".join(str(s.path) for s in sessions)
        raise SessionError(f"{names}: no usable frames (excluded or telemetry-only)")
    images = np.empty((total, input_cfg.height_px, input_cfg.width_px, 3), np.uint8)
    jobs = []
    offset = 0
    for s, r in zip(sessions, rows, strict=True):
        jobs += [(offset + k, s.image_path(int(i))) for k, i in enumerate(r)]
        offset += len(r)

    def decode(job: tuple[int, Path]) -> None:
        k, path = job
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SessionError(f"{path}: cannot decode the frame")
        size = (input_cfg.source_height_px, input_cfg.source_width_px)
        if bgr.shape[:2] != size:
            raise SessionError(
                f"{path}: the frame is {bgr.shape[1]}x{bgr.shape[0]} pixels, the network "
                f"takes {size[1]}x{size[0]}"
            )
        images[k] = crop_resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), input_cfg)

    done = 0
    pool = ThreadPoolExecutor(max(1, threads))
    try:
        for _ in pool.map(decode, jobs):
            done += 1
            if done % PROGRESS_EVERY == 0 or done == total:
                check_stop(stop, "reading frames")
                if progress is not None:
                    progress(done, total)
    finally:
        # A stop or a bad frame drops the queued decodes instead of waiting for all of them.
        pool.shutdown(wait=True, cancel_futures=True)

    def col(name: str) -> np.ndarray:
        return np.concatenate([s.column(name)[r] for s, r in zip(sessions, rows, strict=True)])

    for name in _FINITE_COLUMNS:
        for s, r in zip(sessions, rows, strict=True):
            bad = np.flatnonzero(~np.isfinite(s.column(name)[r]))
            if bad.size:
                # The trainer would say "speeds: contains NaN" without saying where.
                raise SessionError(
                    f"{s.path / 'telemetry.csv'}: column {name} is not finite in "
                    f"{bad.size} training row(s), first at row {int(r[bad[0]])}"
                )
    chunk = [
        i * 1_000_000 + np.floor(s.column("t_s")[r] / chunk_s).astype(np.int64)
        for i, (s, r) in enumerate(zip(sessions, rows, strict=True))
    ]
    return DriveArrays(
        images=images,
        speeds_mps=col("speed_mps").astype(np.float32),
        target_speeds_mps=col("target_speed_mps").astype(np.float32),
        actions=np.stack([col("steering"), col("throttle"), col("brake")], 1).astype(np.float32),
        groups=np.concatenate(chunk),
        stations_m=col("station_m").astype(np.float64),
        sessions=[str(s.path) for s in sessions],
        session_rows=[len(r) for r in rows],
        left_out={str(s.path): len(s) - len(r) for s, r in zip(sessions, rows, strict=True)},
    )
