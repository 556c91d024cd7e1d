"""Coverage of recorded driving data: which longitudinal situations it holds, and the gaps.

A Personalized Block trained on thin data learns the missing situations wrong (a prototype on
6k samples never learned to slow for curves; one without cruising near the top speed never
reached 30 m/s). So before personalizing, the data is binned by speed band and phase
(accelerating, cruising, braking) and the launches from standstill and curve approaches are
counted; every cell or count below its minimum is named as a gap.

The phase is read the way a person drives, not from each row's ax: a keyboard driver holds a
speed with throttle pulses, so ax swings by +-1 m/s^2 while the speed stays put. A row is
cruising when ax averaged over `phase_window_s` is within the acceleration threshold, or when
the speed is held: over `hold_window_s` around it the speed (integrated from ax, so that
speed and phase come from one signal) stays within `hold_range_mps`, and its least-squares
trend over `trend_window_s` is within the threshold. The trend sees through pulses (a 2-3 s
pulse cycle barely tilts a 12 s fit) but not through a gentle driver's steady slow
acceleration near the top speed, which stays accelerating. Otherwise the sign of the
averaged ax (of the trend, for a held speed) says accelerating or braking.

Every band is judged alike: a band above the highest target speed of the drives is still a
gap when empty, because the PB will be asked for those speeds on other tracks. Nothing here
reads the target speed, which keeps the rule explicit.

Only numpy, the standard library, `ndst_app.data` and `ndst_app.sim.track`: analysis must run
without torch, viser or pybullet.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ndst_app.analysis.coverage_model import (
    PHASES,
    Coverage,
    CoverageConfig,
    band_labels,
    floor_tenth,
    fmt_num,
)
from ndst_app.analysis.metrics import load_session_track
from ndst_app.data.session import Session
from ndst_app.row_windows import run_bounds, runs_of, stretches, window_mean
from ndst_app.sim.track import Track

__all__ = [
    "PHASES",
    "Coverage",
    "CoverageConfig",
    "band_labels",
    "coverage_of_arrays",
    "coverage_of_sessions",
]

# A station step implying more than this is a reset or teleport, not driving: crossing an arc
# start by jumping there is no curve approach.
_MAX_STATION_STEP_MPS = 100.0


# ----------------------------------------------------------------------------- counting


@dataclass
class _Tally:
    """Sums over one or more chunks of rows, before the minimums are applied."""

    cell_s: np.ndarray  # (bands, phases) seconds
    standstill_s: float = 0.0
    above_s: float = 0.0  # at or above the top band edge
    unclassified_s: float = 0.0  # speed or ax not finite
    launches: int = 0
    curve_approaches: int = 0
    total_s: float = 0.0


def _held_speed(
    ax: np.ndarray, runs: np.ndarray, dt_s: float, cfg: CoverageConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Where the speed is held (bool per row) and its trend there (m/s^2).

    The speed is ax integrated within each run (a NaN row adds nothing), so its level is
    arbitrary and only its changes count.
    """
    n = len(ax)
    half_hold = round(cfg.hold_window_s / dt_s / 2)
    if n == 0 or half_hold <= 0:
        return np.zeros(n, dtype=bool), np.zeros(n)
    v = np.cumsum(np.where(np.isfinite(ax), ax, 0.0)) * dt_s
    first, end, bounds = run_bounds(runs)
    # Range over the window clipped to the run: padding each run with its edge values keeps
    # the clipped window's max and min.
    span = np.empty(n)
    w = 2 * half_hold + 1
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        padded = np.pad(v[a:b], half_hold, mode="edge")
        view = np.lib.stride_tricks.sliding_window_view(padded, w)
        span[a:b] = view.max(axis=1) - view.min(axis=1)
    held = span <= cfg.hold_range_mps
    half_trend = round(cfg.trend_window_s / dt_s / 2)
    if half_trend <= 0:
        return held, np.zeros(n)
    # Least-squares slope over the clipped window, from prefix sums of t, v, t*v and t^2.
    t = np.arange(n, dtype=float) * dt_s
    t = t - t.mean()  # conditioning: the sums of t^2 stay small
    sums = [np.concatenate([[0.0], np.cumsum(x)]) for x in (np.ones(n), t, v, t * v, t * t)]
    i = np.arange(n)
    lo = np.maximum(i - half_trend, first)
    hi = np.minimum(i + half_trend + 1, end)
    c, st, sv, stv, stt = (s[hi] - s[lo] for s in sums)
    with np.errstate(invalid="ignore", divide="ignore"):
        den = c * stt - st * st
        slope = np.where(den > 1e-12, (c * stv - st * sv) / np.where(den > 1e-12, den, 1.0), 0.0)
    return held, slope


def _count_launches(speed: np.ndarray, runs: np.ndarray, cfg: CoverageConfig) -> int:
    # Only standstill (-1) and launched (+1) rows matter; a launch is a -1 whose next such
    # row is a +1 of the same run. Mid speeds and NaN between them neither end nor break it.
    code = np.zeros(len(speed), dtype=np.int8)
    with np.errstate(invalid="ignore"):
        code[speed < cfg.standstill_mps] = -1
        code[speed >= cfg.launch_speed_mps] = 1
    idx = np.flatnonzero(code)
    c, r = code[idx], runs[idx]
    return int(np.count_nonzero((c[:-1] == -1) & (c[1:] == 1) & (r[:-1] == r[1:])))


def _curve_entries(track: Track) -> np.ndarray:
    """Start stations of arcs entered from a straight; a chain of arcs is one curve."""
    pieces = track.pieces
    out = []
    for i, p in enumerate(pieces):
        if p.kind != "arc":
            continue
        if i == 0:
            # An open track starting in an arc is never entered; a closed one is from its end.
            if not track.closed or pieces[-1].kind == "arc":
                continue
        elif pieces[i - 1].kind == "arc":
            continue
        out.append(p.start_station_m)
    return np.asarray(out, dtype=float)


def _count_curve_approaches(
    station: np.ndarray, track: Track, runs: np.ndarray, dt_s: float
) -> int:
    entries = _curve_entries(track)
    n = len(station)
    if not len(entries) or n < 2:
        return 0
    length = track.length_m
    with np.errstate(invalid="ignore"):
        d = np.diff(station)
        if track.closed:
            # The station falls back at the start line: take the shortest way round.
            d = (d + length / 2) % length - length / 2
        brk = ~np.isfinite(d) | (np.abs(d) > _MAX_STATION_STEP_MPS * dt_s) | (runs[1:] != runs[:-1])
    starts = np.concatenate([[0], np.flatnonzero(brk) + 1])
    ends = np.concatenate([starts[1:], [n]])
    count = 0
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        if b - a < 2 or not math.isfinite(station[a]):
            continue
        u = station[a] + np.concatenate([[0.0], np.cumsum(d[a : b - 1])])
        # Entries in (start, furthest] are the crossings of the running maximum, which only
        # moves forward: rocking over an arc start, or backing up and driving on, is one entry.
        lo, hi = float(u[0]), float(np.max(u))
        if track.closed:
            count += int(
                np.sum(np.floor((hi - entries) / length) - np.floor((lo - entries) / length))
            )
        else:
            count += int(np.count_nonzero((entries > lo) & (entries <= hi)))
    return count


def _tally(
    speed: np.ndarray,
    ax: np.ndarray,
    station: np.ndarray | None,
    track: Track | None,
    runs: np.ndarray,
    dt_s: float,
    cfg: CoverageConfig,
) -> _Tally:
    edges = np.asarray(cfg.speed_bands_mps, dtype=float)
    n_bands = len(edges) - 1
    t = _Tally(cell_s=np.zeros((n_bands, len(PHASES))))
    n = len(speed)
    t.total_s = n * dt_s
    if n == 0:
        return t
    finite_v = np.isfinite(speed)
    band = np.searchsorted(edges, np.where(finite_v, speed, 0.0), side="right") - 1
    t.standstill_s = float(np.count_nonzero(finite_v & (band < 0))) * dt_s
    t.above_s = float(np.count_nonzero(finite_v & (band >= n_bands))) * dt_s
    in_band = finite_v & (band >= 0) & (band < n_bands)
    ok = in_band & np.isfinite(ax)
    t.unclassified_s = float(np.count_nonzero(~finite_v | (in_band & ~ok))) * dt_s
    thr = cfg.accel_threshold_mps2
    mean_ax = window_mean(ax, runs, round(cfg.phase_window_s / dt_s / 2))
    held, trend = _held_speed(ax, runs, dt_s, cfg)
    # A held speed whose averaged ax already reads cruising stays so (the trend window may
    # reach into a launch next to it); otherwise its trend decides.
    rate = np.where(held & (np.abs(mean_ax) > thr), trend, mean_ax)
    phase = np.where(rate > thr, 0, np.where(rate < -thr, 2, 1))
    counts = np.bincount(band[ok] * len(PHASES) + phase[ok], minlength=n_bands * len(PHASES))
    t.cell_s = counts.reshape(n_bands, len(PHASES)) * dt_s
    t.launches = _count_launches(speed, runs, cfg)
    if station is not None and track is not None:
        t.curve_approaches = _count_curve_approaches(station, track, runs, dt_s)
    return t


def _finish(
    tallies: Sequence[_Tally], cfg: CoverageConfig, notes: list[str], left_out_s: float = 0.0
) -> Coverage:
    labels = band_labels(cfg)
    cell_s = sum((t.cell_s for t in tallies), np.zeros((len(labels), len(PHASES))))

    def total(name: str) -> float:
        # Rounded: 56 rows of 0.05 s are 2.8 s, not 2.8000000000000003.
        return round(float(sum(getattr(t, name) for t in tallies)), 6)

    cells = {
        label: {p: round(float(cell_s[i, j]), 6) for j, p in enumerate(PHASES)}
        for i, label in enumerate(labels)
    }
    launches = sum(t.launches for t in tallies)
    curves = sum(t.curve_approaches for t in tallies)
    gaps = [
        f"{p} at {label} m/s: {floor_tenth(s)} s of {fmt_num(cfg.min_seconds_per_cell)} s needed"
        for label, phases in cells.items()
        for p, s in phases.items()
        if s < cfg.min_seconds_per_cell
    ]
    if launches < cfg.min_launches:
        gaps.append(f"launches from standstill: {launches} of {cfg.min_launches}")
    if curves < cfg.min_curve_approaches:
        gaps.append(f"curve approaches: {curves} of {cfg.min_curve_approaches}")
    notes = list(notes)
    above = total("above_s")
    if above > 0:
        notes.append(
            f"{fmt_num(above)} s at or above {fmt_num(cfg.speed_bands_mps[-1])} m/s: no band"
        )
    unclassified = total("unclassified_s")
    if unclassified > 0:
        notes.append(f"{fmt_num(unclassified)} s without a finite speed or ax: in no cell")
    return Coverage(
        cells=cells,
        standstill_s=total("standstill_s"),
        launches=launches,
        curve_approaches=curves,
        total_s=total("total_s"),
        gaps=gaps,
        notes=notes,
        config=cfg,
        left_out_s=round(left_out_s, 6),
    )


def _track_notes(track: Track | None, where: str) -> list[str]:
    if track is None:
        return [f"{where}: no track, so its curve approaches are not counted"]
    if not len(_curve_entries(track)):
        return [f"{where}: track {track.name!r} has no curve entered from a straight"]
    return []


# ----------------------------------------------------------------------------- entry points


def coverage_of_arrays(
    speed_mps: np.ndarray | Sequence[float],
    ax_mps2: np.ndarray | Sequence[float],
    station_m: np.ndarray | Sequence[float] | None = None,
    track: Track | None = None,
    cfg: CoverageConfig | None = None,
    segment_ids: np.ndarray | Sequence[Any] | None = None,
    left_out: np.ndarray | Sequence[bool] | None = None,
) -> Coverage:
    """Coverage of one or more drives given as per-row arrays at `cfg.control_hz`.

    Rows whose `segment_ids` differ from the previous row's start a new drive: a launch or a
    curve approach is never pieced together across drives. Curve approaches need both
    `station_m` and `track`; without them they are 0 (and a note says so). Rows `left_out`
    marks (bool per row) do not count, and the rows after such a gap start a new drive.
    `cfg` None means the defaults.
    """
    cfg = cfg if cfg is not None else CoverageConfig()
    speed = np.atleast_1d(np.asarray(speed_mps, dtype=float))
    ax = np.atleast_1d(np.asarray(ax_mps2, dtype=float))
    if speed.ndim != 1 or ax.shape != speed.shape:
        raise ValueError(f"speed_mps {speed.shape} and ax_mps2 {ax.shape} must be equal 1-D")
    station = None
    if station_m is not None:
        station = np.atleast_1d(np.asarray(station_m, dtype=float))
        if station.shape != speed.shape:
            raise ValueError(f"station_m has shape {station.shape}, expected {speed.shape}")
    runs = runs_of(segment_ids, len(speed))
    dt_s = 1.0 / cfg.control_hz
    dropped = 0
    if left_out is not None:
        out = np.atleast_1d(np.asarray(left_out, dtype=bool))
        if out.shape != speed.shape:
            raise ValueError(f"left_out has shape {out.shape}, expected {speed.shape}")
        keep = np.flatnonzero(~out)
        dropped = len(speed) - len(keep)
        # A new run wherever the segment changes or rows were dropped in between.
        new_run = (np.diff(keep) != 1) | (np.diff(runs[keep]) != 0)
        runs = np.concatenate([[0], np.cumsum(new_run)]) if len(keep) else keep
        speed, ax = speed[keep], ax[keep]
        station = station[keep] if station is not None else None
    notes = []
    if station is None or track is None:
        notes.append("no track or no station given, so curve approaches are not counted")
    else:
        notes.extend(_track_notes(track, "the drive"))
    tally = _tally(speed, ax, station, track, runs, dt_s, cfg)
    return _finish([tally], cfg, notes, dropped * dt_s)


def coverage_of_sessions(
    sessions: Sequence[Session],
    cfg: CoverageConfig | None = None,
    left_out: Sequence[np.ndarray] | None = None,
) -> Coverage:
    """Coverage of the rows of `sessions` that training would use.

    Rows outside `session.training_mask()` do not count, nor those `left_out` marks (per
    session, bool per row: personalize's excursions off the road), and each unbroken stretch
    of kept rows is a drive of its own (a launch is not pieced together across a gap).
    Each session's rows last 1 / its meta.control_hz; its track is loaded from meta.track, and
    a session whose track does not load adds no curve approaches (a note names it). `cfg`
    None means the defaults (its control_hz is not used here).
    """
    cfg = cfg if cfg is not None else CoverageConfig()
    tracks: dict[str, Track | None] = {}
    tallies: list[_Tally] = []
    notes: list[str] = []
    excluded_all = 0
    left_out_s = 0.0
    if left_out is not None and len(left_out) != len(sessions):
        raise ValueError(f"left_out for {len(left_out)} sessions, {len(sessions)} sessions given")
    for i, session in enumerate(sessions):
        name = session.meta.track
        if name not in tracks:
            tracks[name] = load_session_track(session)
        track = tracks[name]
        mask = np.asarray(session.training_mask(), dtype=bool)
        dt_s = 1.0 / session.meta.control_hz
        if left_out is not None:
            dropped = mask & np.asarray(left_out[i], dtype=bool)
            left_out_s += np.count_nonzero(dropped) * dt_s
            mask = mask & ~dropped
        if len(mask) and not mask.any():
            excluded_all += 1
        keep = np.flatnonzero(mask)
        # A kept row whose predecessor was dropped (or another stretch's) starts a new run.
        stretch = stretches(keep)
        speed = np.asarray(session.column("speed_mps"), dtype=float)[keep]
        ax = np.asarray(session.column("ax_mps2"), dtype=float)[keep]
        station = np.asarray(session.column("station_m"), dtype=float)[keep]
        if len(keep):
            notes.extend(_track_notes(track, f"{session.meta.driver}/{session.meta.session_id}"))
        tallies.append(_tally(speed, ax, station, track, stretch, dt_s, cfg))
    if excluded_all:
        notes.append(f"{excluded_all} session(s) wholly excluded from training: not counted")
    if not sessions:
        notes.append("no sessions")
    return _finish(tallies, cfg, notes, left_out_s)
