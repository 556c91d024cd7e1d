"""Metrics of one drive: how far, how clean, and above all how it was driven longitudinally.

The style metrics follow the NDST paper's evidence: the distance from standstill to the target
speed (0 -> 30 m/s took style A 2250 m, style B 500 m), the distance from a curve exit back to
the target speed (150 m vs 80 m) and the spread of the G-G diagram (style B about three times
style A). The paper only showed plots; here each becomes a number, so that a policy's drive
can be compared with its driver's metric by metric (`style_fidelity`).

`drive_metrics` is a pure function of arrays (a `Trace`), so it serves recorded sessions,
live drives and hand-made test traces alike. Conventions:
- Distances that were never reached are None (JSON null), never a sentinel number.
- Statistics of no samples are None; counts and distances of an empty drive are 0.
- No value is ever NaN or infinite: the result always passes `json.dumps(allow_nan=False)`.

Only numpy, the standard library, `ndst_app.data` and `ndst_app.sim.track`: analysis must run
without torch, viser or pybullet.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from ndst_app.analysis.fidelity import (
    STYLE_KEYS,
    relative_difference,
    relative_error,
    style_fidelity,
)
from ndst_app.analysis.geometry import convex_hull, gg_area
from ndst_app.data.session import Session
from ndst_app.drivers.guard_rules import rule_counts
from ndst_app.fileio import json_safe, write_json
from ndst_app.sim.track import Track, TrackError, load_track

__all__ = [
    "CURVE_EXIT_FRACTION",
    "STANDSTILL_MPS",
    "STYLE_KEYS",
    "TARGET_FRACTION",
    "Metrics",
    "Trace",
    "convex_hull",
    "curve_exit_spans",
    "drive_metrics",
    "gg_area",
    "load_session_track",
    "load_session_tracks",
    "off_road_mask",
    "off_road_rows",
    "relative_difference",
    "relative_error",
    "session_metrics",
    "style_fidelity",
    "trace_from_session",
    "write_metrics_json",
]

Metrics = dict[str, Any]

# "Reached the target" means 95 % of it: an asymptotic speed controller may never hit 100 %.
TARGET_FRACTION = 0.95
CURVE_EXIT_FRACTION = TARGET_FRACTION
STANDSTILL_MPS = 0.5
# Distance between the left and right wheels when meta.json does not say (VehicleConfig's).
DEFAULT_WHEEL_TRACK_M = 1.6

ROAD_TYPES = ("straight", "left", "right")
# Piece curvatures are exact (0 for straights), so any tolerance only absorbs float noise.
STRAIGHT_CURVATURE_1PM = 1e-9


# ----------------------------------------------------------------------------- the trace


@dataclass(frozen=True)
class Trace:
    """One drive, one row per control step, every array of the same length.

    `ax_mps2` is the body-frame longitudinal acceleration, `ay_mps2` the body-frame lateral one
    (left positive). `lateral_offset_m` is measured from the driving-lane centre, as in the
    session's telemetry. `guard` is the per-step bit mask of the guard's rules that acted
    (`drivers.guard_rules`; 0 = none, and an older 0/1 flag reads as its first rule).
    `progress_m` is the distance along the track; None derives it by
    integrating speed over time.
    """

    t_s: np.ndarray
    speed_mps: np.ndarray
    ax_mps2: np.ndarray
    ay_mps2: np.ndarray
    station_m: np.ndarray
    lateral_offset_m: np.ndarray
    target_speed_mps: np.ndarray
    steering: np.ndarray
    throttle: np.ndarray
    brake: np.ndarray
    off_road: np.ndarray | None = None
    guard: np.ndarray | None = None
    progress_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = None
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            dtype = bool if f.name == "off_road" else float
            arr = np.atleast_1d(np.asarray(v, dtype=dtype))
            if arr.ndim != 1:
                raise ValueError(f"Trace.{f.name} must be one-dimensional, got shape {arr.shape}")
            if n is None:
                n = len(arr)
            elif len(arr) != n:
                raise ValueError(f"Trace.{f.name} has {len(arr)} rows, expected {n}")
            # Frozen: the coerced copy replaces the caller's array once, here.
            object.__setattr__(self, f.name, arr)

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def empty(cls) -> Trace:
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, z, z, z, z)


def load_session_track(session: Session) -> Track | None:
    """The session's track (meta.track is a bundled name or a path), None if it won't load."""
    try:
        return load_track(session.meta.track)
    except (TrackError, OSError, ValueError):
        return None


def load_session_tracks(sessions: Sequence[Session]) -> dict[str, Track | None]:
    """Each distinct track of the sessions (by meta.track), loaded once; None if it won't."""
    tracks: dict[str, Track | None] = {}
    for s in sessions:
        if s.meta.track not in tracks:
            tracks[s.meta.track] = load_session_track(s)
    return tracks


def trace_from_session(session: Session, track: Track | None = None) -> Trace:
    """A `Trace` of a session's telemetry.

    `track` defaults to the session's own track (loaded by name or path; None if it won't
    load). With a track, `off_road` is estimated from the lateral offset (a wheel beyond the
    road edge, the car assumed parallel to the road; the wheel track comes from meta.vehicle)
    and `progress_m` is the unwrapped station. Without one both are left to `drive_metrics`'
    fallbacks (unknown, and integrated speed). The `guard` column, when present, is the
    per-step bit mask of the guard's rules (see `Trace`).
    """
    if track is None:
        track = load_session_track(session)
    col = session.column
    names = (
        "t_s",
        "speed_mps",
        "ax_mps2",
        "ay_mps2",
        "station_m",
        "lateral_offset_m",
        "target_speed_mps",
        "steering",
        "throttle",
        "brake",
    )
    data = {k: np.array(col(k), dtype=float) for k in names}
    guard = np.array(col("guard"), dtype=float) if "guard" in session.columns else None
    off_road = progress = None
    if track is not None:
        off_road = off_road_rows(session, track)
        unwrapped = _unwrap_station(data["station_m"], track)
        progress = unwrapped - unwrapped[0] if len(unwrapped) else unwrapped
    return Trace(**data, off_road=off_road, guard=guard, progress_m=progress)


def off_road_rows(session: Session, track: Track) -> np.ndarray:
    """Bool per row of the session: a wheel beyond the road edge (`off_road_mask`, the wheel
    track from meta.vehicle)."""
    wheel_track = session.meta.vehicle.get("track_width_m", DEFAULT_WHEEL_TRACK_M)
    if not isinstance(wheel_track, int | float) or not math.isfinite(wheel_track):
        wheel_track = DEFAULT_WHEEL_TRACK_M
    return off_road_mask(session.column("lateral_offset_m"), track, float(wheel_track))


def off_road_mask(
    lateral_offset_m: np.ndarray, track: Track, wheel_track_m: float = DEFAULT_WHEEL_TRACK_M
) -> np.ndarray:
    """Bool per row: a wheel beyond the road edge, estimated from the offset from the
    driving-lane centre with the car assumed parallel to the road."""
    road_offset = np.asarray(lateral_offset_m, float) + track.lane_offset_m
    return np.abs(road_offset) + 0.5 * float(wheel_track_m) > track.half_width_m


def _unwrap_station(station_m: np.ndarray, track: Track | None) -> np.ndarray:
    # A closed track's station jumps back at the start line; take the shortest way round,
    # as the world does when it counts progress.
    s = np.asarray(station_m, dtype=float)
    if len(s) < 2 or track is None or not track.closed:
        return s.copy()
    length = track.length_m
    d = np.diff(s)
    d = (d + length / 2) % length - length / 2
    return np.concatenate([[s[0]], s[0] + np.cumsum(d)])


# ----------------------------------------------------------------------------- metrics


def _finite(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]


def _pct(a: np.ndarray, q: float) -> float | None:
    a = _finite(a)
    return float(np.percentile(a, q)) if len(a) else None


def _mean(a: np.ndarray) -> float | None:
    a = _finite(a)
    return float(np.mean(a)) if len(a) else None


def _max(a: np.ndarray) -> float | None:
    a = _finite(a)
    return float(np.max(a)) if len(a) else None


def _min(a: np.ndarray) -> float | None:
    a = _finite(a)
    return float(np.min(a)) if len(a) else None


def _integrated_progress(t_s: np.ndarray, speed_mps: np.ndarray) -> np.ndarray:
    if len(t_s) == 0:
        return np.zeros(0)
    # A time going backwards (a reset glitch) adds no distance rather than negative distance.
    dt = np.clip(np.nan_to_num(np.diff(t_s)), 0.0, None)
    v = np.nan_to_num(speed_mps)
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])


def _crossing(
    pos: np.ndarray, v: np.ndarray, origin: int, threshold: float, limit_pos: float = math.inf
) -> float | None:
    """Position where `v` first reaches `threshold` from index `origin` on, interpolated
    linearly within the step; None if never, or only past `limit_pos`."""
    hits = np.flatnonzero(v[origin:] >= threshold)
    if not len(hits):
        return None
    j = origin + int(hits[0])
    if j == origin:
        cross = float(pos[j])
    else:
        f = (threshold - v[j - 1]) / (v[j] - v[j - 1])
        cross = float(pos[j - 1] + f * (pos[j] - pos[j - 1]))
    return None if cross > limit_pos else cross


def _dist_from_standstill(progress: np.ndarray, v: np.ndarray, target: np.ndarray) -> float | None:
    still = np.flatnonzero((v < STANDSTILL_MPS) & (target > 0))
    if not len(still):
        return None
    i0 = int(still[0])
    cross = _crossing(progress, v, i0, TARGET_FRACTION * float(target[i0]))
    if cross is None:
        return None
    return max(0.0, cross - float(progress[i0]))


def curve_exit_spans(track: Track) -> list[tuple[float, float]]:
    """(exit station, station where the next arc starts) of every arc followed by a straight.

    On a closed track the next arc may lie past the start line, so its station is unwrapped
    beyond the exit; on an open track with no arc ahead the limit is infinite.
    """
    pieces = track.pieces
    n = len(pieces)
    out = []
    for i, p in enumerate(pieces):
        if p.kind != "arc":
            continue
        if i + 1 < n:
            nxt = i + 1
        elif track.closed:
            nxt = 0
        else:
            continue
        if pieces[nxt].kind != "straight":
            continue
        exit_s = p.start_station_m + p.length_m
        limit = math.inf
        for step in range(1, n + 1):
            j = i + step
            if j >= n and not track.closed:
                break
            q = pieces[j % n]
            if q.kind == "arc":
                limit = q.start_station_m + (track.length_m if j >= n else 0.0)
                break
        out.append((exit_s, limit))
    return out


def _curve_exit_distances(
    trace: Trace, track: Track, unwrapped: np.ndarray
) -> tuple[list[float], int]:
    """Distances from each slow curve exit back to the target, and how many never got there."""
    u, v, target = unwrapped, trace.speed_mps, trace.target_speed_mps
    if len(u) < 2:
        return [], 0
    length = track.length_m
    reached: list[float] = []
    unreached = 0
    lo, hi = float(np.min(u)), float(np.max(u))
    for exit_s, limit in curve_exit_spans(track):
        if track.closed:
            laps = range(math.floor((lo - exit_s) / length), math.ceil((hi - exit_s) / length) + 1)
        else:
            laps = range(1)
        for k in laps:
            e = exit_s + k * length
            crossings = np.flatnonzero((u[:-1] < e) & (u[1:] >= e))
            if not len(crossings):
                continue
            # Only the first crossing: a car rocking over the line is still one exit.
            i = int(crossings[0]) + 1
            f = (e - u[i - 1]) / (u[i] - u[i - 1])
            v_exit = float(v[i - 1] + f * (v[i] - v[i - 1]))
            goal = float(target[i])
            if not (math.isfinite(goal) and goal > 0 and v_exit < CURVE_EXIT_FRACTION * goal):
                continue
            # Past the next curve the speed says nothing about the exit any more.
            pos = np.concatenate([[e], u[i:]])
            vel = np.concatenate([[v_exit], v[i:]])
            cross = _crossing(pos, vel, 0, CURVE_EXIT_FRACTION * goal, limit + k * length)
            if cross is None:
                unreached += 1
            else:
                reached.append(max(0.0, cross - e))
    return reached, unreached


def _gg_summary(ax: np.ndarray, ay: np.ndarray, speed: np.ndarray) -> dict[str, Any]:
    ok = np.isfinite(ax) & np.isfinite(ay)
    n = int(np.count_nonzero(ok))
    return {
        "samples": n,
        "ax_p95_mps2": _pct(ax, 95),
        "ax_p05_mps2": _pct(ax, 5),
        "ay_p95_abs_mps2": _pct(np.abs(ay), 95),
        "gg_area": gg_area(ax[ok], ay[ok]) if n else None,
        "mean_speed_mps": _mean(speed),
    }


def _rising_edges(flags: np.ndarray) -> int:
    f = np.asarray(flags, dtype=bool)
    return int(np.count_nonzero(f[1:] & ~f[:-1])) if len(f) > 1 else 0


def drive_metrics(
    trace: Trace, track: Track | None = None, laps_completed: int | None = None
) -> Metrics:
    """The metrics of one drive (see the module doc for None and NaN conventions).

    Keys: distance_m, duration_s, laps_completed, off_road_events, mean_abs_lateral_offset_m,
    max_abs_lateral_offset_m, mean_speed_mps, ax_p95_mps2, ax_p05_mps2, ay_p95_abs_mps2,
    gg_area, jerk_rms_mps3, dist_to_target_from_standstill_m, curve_exit_dist_to_target_m,
    guard_interventions; extras: frames, max_speed_mps, ax_max_mps2, ax_min_mps2,
    ay_max_abs_mps2, off_road_steps, curve_exits_counted, curve_exits_unreached,
    guard_steps, guard_rules ({rule: steps}, None without a guard column), per_road_type
    ({straight, left, right} -> G-G summary; None without a track).

    Each row stands for one control step (the median time step): `duration_s` and
    `distance_m` include the last row's step, as meta.duration_s does. `laps_completed`
    overrides the laps counted from that distance on a closed track (None without a track).
    Curve exits and per-road-type summaries need `track`; without it they are None / 0.
    A slow curve exit whose speed is not back to 95 % of the target before the next arc
    starts (or the drive ends) counts in `curve_exits_unreached`, not in the median:
    `curve_exits_counted` is reached + unreached.
    """
    n = len(trace)
    t, v = trace.t_s, trace.speed_mps
    ax, ay = trace.ax_mps2, trace.ay_mps2
    progress = trace.progress_m
    if progress is None:
        progress = _integrated_progress(t, v)
    progress = np.nan_to_num(progress)

    # A row is the state before its step: the drive went on for one step after the last row
    # (as meta.duration_s counts it), and a lap finished in that step is a lap.
    dt_all = np.diff(t)
    dt_ok = dt_all[np.isfinite(dt_all) & (dt_all > 0)]
    step_s = float(np.median(dt_ok)) if len(dt_ok) else 0.0
    last_v = float(np.nan_to_num(v[-1])) if n else 0.0
    distance = float(progress[-1] - progress[0]) + last_v * step_s if n else 0.0
    finite_t = _finite(t)
    duration = float(finite_t[-1] - finite_t[0]) + step_s if len(finite_t) else 0.0

    if laps_completed is None and track is not None:
        laps_completed = max(0, math.floor(distance / track.length_m)) if track.closed and n else 0

    jerk_rms = None
    if n >= 2:
        dt = np.diff(t)
        dax = np.diff(ax)
        ok = np.isfinite(dt) & np.isfinite(dax) & (dt > 0)
        if np.any(ok):
            jerk = dax[ok] / dt[ok]
            jerk_rms = float(np.sqrt(np.mean(jerk * jerk)))

    gg_ok = np.isfinite(ax) & np.isfinite(ay)
    abs_off = np.abs(trace.lateral_offset_m)

    off_road_events = off_road_steps = None
    if trace.off_road is not None:
        off_road_events = _rising_edges(trace.off_road)
        off_road_steps = int(np.count_nonzero(trace.off_road))

    guard_interventions, guard_steps, guard_rules = 0, 0, None
    if trace.guard is not None and n:
        g = np.clip(np.nan_to_num(trace.guard), 0.0, None)
        # The per-step value is the bit mask of the rules that acted: a step is one
        # intervention however many rules acted in it.
        guard_interventions = guard_steps = int(np.count_nonzero(g > 0))
        guard_rules = rule_counts(g)

    curve_exit = None
    exits_counted = exits_unreached = 0
    per_road: dict[str, Any] | None = None
    if track is not None:
        unwrapped = _unwrap_station(trace.station_m, track)
        distances, exits_unreached = _curve_exit_distances(trace, track, unwrapped)
        exits_counted = len(distances) + exits_unreached
        if distances:
            curve_exit = float(np.median(distances))
        k = track.curvature_at(np.nan_to_num(trace.station_m)) if n else np.zeros(0)
        masks = {
            "straight": np.abs(k) <= STRAIGHT_CURVATURE_1PM,
            "left": k > STRAIGHT_CURVATURE_1PM,
            "right": k < -STRAIGHT_CURVATURE_1PM,
        }
        per_road = {name: _gg_summary(ax[m], ay[m], v[m]) for name, m in masks.items()}

    metrics: Metrics = {
        "distance_m": distance,
        "duration_s": duration,
        "laps_completed": laps_completed,
        "off_road_events": off_road_events,
        "mean_abs_lateral_offset_m": _mean(abs_off),
        "max_abs_lateral_offset_m": _max(abs_off),
        "mean_speed_mps": _mean(v),
        "ax_p95_mps2": _pct(ax, 95),
        "ax_p05_mps2": _pct(ax, 5),
        "ay_p95_abs_mps2": _pct(np.abs(ay), 95),
        "gg_area": gg_area(ax[gg_ok], ay[gg_ok]) if np.any(gg_ok) else None,
        "jerk_rms_mps3": jerk_rms,
        "dist_to_target_from_standstill_m": (
            _dist_from_standstill(progress, v, trace.target_speed_mps) if n else None
        ),
        "curve_exit_dist_to_target_m": curve_exit,
        "guard_interventions": guard_interventions,
        "frames": n,
        "max_speed_mps": _max(v),
        "ax_max_mps2": _max(ax),
        "ax_min_mps2": _min(ax),
        "ay_max_abs_mps2": _max(np.abs(ay)),
        "off_road_steps": off_road_steps,
        "curve_exits_counted": exits_counted,
        "curve_exits_unreached": exits_unreached,
        "guard_steps": guard_steps,
        "guard_rules": guard_rules,
        "per_road_type": per_road,
    }
    return json_safe(metrics)


def session_metrics(path: Path | str | Session) -> Metrics:
    """`drive_metrics` of a recorded session, with its track when that loads.

    The whole drive counts, excluded training ranges included: they describe the drive.
    """
    session = path if isinstance(path, Session) else Session.open(path)
    track = load_session_track(session)
    return drive_metrics(trace_from_session(session, track), track)


# ----------------------------------------------------------------------------- output


def write_metrics_json(path: Path | str, metrics: Mapping[str, Any]) -> Path:
    """Write metrics as pretty JSON (atomically: a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_json(path, metrics)
