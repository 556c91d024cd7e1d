"""What a PB learns from a session's rows: the driver's intended command and the target as asked.

The recorded columns stay what was applied; this turns them into training labels.

- Intended pedals. A keyboard driver holds a speed with on/off pulses, so the applied throttle
  flickers between 0 and the ramp's peak while the car's state hardly changes: one picture,
  two answers. What the person intends is the pulses' average, so the PB's longitudinal labels
  are the signed pedal (throttle - brake) averaged over a centred window of `pedal_window_s`,
  split back into throttle and brake. Smooth drivers (scripted styles, a wheel) barely change.
- Waits. A person driving freely stops where they like while the set speed stays, say, 20 m/s:
  the rows then say "standing, target 20: brake", and a PB trained on them never launches. A
  stop is a target of 0 in the person's head, so the rows of each stop (the approach from the
  last throttle on, the standstill until the throttle comes back) train with target 0.
  A guided take's stops have target 0 already and are not changed.
- Excursions. A person at a keyboard sometimes takes a curve too fast and runs wide: the rows
  off the road, the seconds that led there and the way back show what the person did not
  mean to do, and a PB trained on them learns to leave the road. They are marked
  (`TrainingRows.excursions`) so that training and the envelope leave them out.

Only numpy and the sessions: runs without torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ndst_app.analysis.metrics import load_session_track, off_road_rows
from ndst_app.data.session import Session
from ndst_app.sim.track import Track


@dataclass(frozen=True)
class IntentConfig:
    """How recorded rows become training labels (0 / False = the recorded values, the paper's)."""

    pedal_window_s: float = 1.0  # centred window of the intended pedal; 0 keeps the recorded
    waits_target_zero: bool = True  # stops under a target > 0 train with target 0
    standstill_mps: float = 0.5  # slower than this is standing
    min_target_mps: float = 1.0  # a target below this is a stop already
    throttle_on: float = 0.05  # throttle above this ends a wait (the person wants to go)
    max_approach_s: float = 30.0  # a stop's approach reaches back at most this far
    # A stop stands at least this long: the gaps between a calm driver's W taps while the car
    # is still below standstill_mps are a launch, not a wait.
    min_wait_s: float = 1.0
    # An excursion is the rows with a wheel off the road, the mistake before (a curve entered
    # too fast shows seconds ahead of the edge) and the way back onto the lane after.
    excursion_before_s: float = 3.0
    excursion_after_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.pedal_window_s >= 0:
            raise ValueError(f"pedal_window_s must be >= 0, got {self.pedal_window_s}")
        for name in ("excursion_before_s", "excursion_after_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def segments(t_s: np.ndarray) -> list[slice]:
    """Runs of rows with regular time steps (a pause, a reset or a gap starts a new one)."""
    n = len(t_s)
    if n == 0:
        return []
    dt = np.diff(t_s)
    ok = dt[np.isfinite(dt) & (dt > 0)]
    step = float(np.median(ok)) if ok.size else 0.05
    breaks = np.flatnonzero(~(np.isfinite(dt) & (dt > 0) & (dt < 1.5 * step))) + 1
    edges = [0, *breaks.tolist(), n]
    return [slice(a, b) for a, b in zip(edges, edges[1:], strict=False) if b > a]


def intended_pedals(
    t_s: np.ndarray, throttle: np.ndarray, brake: np.ndarray, window_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Throttle and brake labels: the signed pedal averaged over a centred window per segment."""
    throttle = np.asarray(throttle, float)
    brake = np.asarray(brake, float)
    pedal = throttle - brake
    if window_s <= 0 or len(pedal) == 0:
        return throttle.copy(), brake.copy()
    out = pedal.copy()
    for seg in segments(np.asarray(t_s, float)):
        p = pedal[seg]
        dt = np.diff(np.asarray(t_s, float)[seg])
        step = float(np.median(dt)) if len(dt) else 0.05
        half = max(0, int(round(window_s / step / 2.0)))
        if half == 0 or len(p) < 2:
            continue
        # Centred mean, the window shrinking at the segment's ends.
        c = np.concatenate([[0.0], np.cumsum(p)])
        i = np.arange(len(p))
        lo, hi = np.maximum(0, i - half), np.minimum(len(p), i + half + 1)
        out[seg] = (c[hi] - c[lo]) / (hi - lo)
    return np.maximum(out, 0.0), np.maximum(-out, 0.0)


def wait_rows(
    t_s: np.ndarray,
    speed_mps: np.ndarray,
    throttle: np.ndarray,
    target_mps: np.ndarray,
    cfg: IntentConfig,
) -> np.ndarray:
    """Rows of stops the driver made under a target > 0: the standstill while no throttle is
    pressed, and the approach to it since the last throttle (up to `max_approach_s`)."""
    n = len(speed_mps)
    out = np.zeros(n, bool)
    speed = np.asarray(speed_mps, float)
    target = np.asarray(target_mps, float)
    no_throttle = np.asarray(throttle, float) <= cfg.throttle_on
    t = np.asarray(t_s, float)
    for seg in segments(t):
        idx = np.arange(seg.start, seg.stop)
        standing = (speed[idx] < cfg.standstill_mps) & no_throttle[idx]
        k = 0
        while k < len(idx):
            if not standing[k]:
                k += 1
                continue
            end = k
            while end < len(idx) and no_throttle[idx[end]] and speed[idx[end]] < 3.0:
                end += 1  # the wait lasts until the throttle (or a roll) ends it
            if t[idx[end - 1]] - t[idx[k]] < cfg.min_wait_s:
                k = end  # too short to be a stop
                continue
            # The approach reaches back to the last throttle, but not past a target of 0: a
            # stop that was asked for (a guided take's) began there, and what came before
            # followed the target in force then.
            start = k
            while (
                start > 0
                and no_throttle[idx[start - 1]]
                and target[idx[start - 1]] >= cfg.min_target_mps
                and t[idx[k]] - t[idx[start - 1]] <= cfg.max_approach_s
            ):
                start -= 1
            rows = idx[start:end]
            out[rows[target[rows] >= cfg.min_target_mps]] = True
            k = max(end, k + 1)
    return out


@dataclass
class TrainingRows:
    """One session's labels and measures for every row (row-aligned with the session)."""

    throttle: np.ndarray  # intended throttle label
    brake: np.ndarray  # intended brake label
    target_mps: np.ndarray  # the target as the PB sees it (0 over the driver's own stops)
    waits: np.ndarray  # bool: rows whose target was set to 0
    curvature_per_m: np.ndarray  # |road curvature| at each row (track map, else yaw rate)
    # bool: rows of an excursion off the road, with the margins before and after (all False
    # when the track does not load: then where the road is is unknown)
    excursions: np.ndarray


def excursion_rows(
    t_s: np.ndarray, off_road: np.ndarray, before_s: float, after_s: float
) -> np.ndarray:
    """Rows off the road, and those within `before_s` before or `after_s` after such a row."""
    t = np.asarray(t_s, float)
    off_t = t[np.asarray(off_road, bool)]
    if off_t.size == 0:
        return np.zeros(len(t), bool)
    off_t = np.sort(off_t)
    nxt = np.searchsorted(off_t, t, side="left")  # first off-road time >= t
    prv = np.searchsorted(off_t, t, side="right") - 1  # last off-road time <= t
    ahead = np.where(nxt < off_t.size, off_t[np.minimum(nxt, off_t.size - 1)] - t, np.inf)
    behind = np.where(prv >= 0, t - off_t[np.maximum(prv, 0)], np.inf)
    return (ahead <= before_s) | (behind <= after_s)


def training_rows(session: Session, cfg: IntentConfig) -> TrainingRows:
    """Labels for every row of the session; callers select the rows they train on."""
    t = session.column("t_s")
    speed = session.column("speed_mps")
    throttle, brake = intended_pedals(
        t, session.column("throttle"), session.column("brake"), cfg.pedal_window_s
    )
    target = session.column("target_speed_mps").astype(float).copy()
    waits = np.zeros(len(target), bool)
    if cfg.waits_target_zero:
        waits = wait_rows(t, speed, session.column("throttle"), target, cfg)
        target[waits] = 0.0
    track = load_session_track(session)
    if track is not None:
        curvature = np.abs(track.curvature_at(session.column("station_m")))
    else:
        curvature = np.abs(session.column("yaw_rate_rps")) / np.maximum(speed, 1.0)
    excursions = session_excursions(session, cfg, track)
    return TrainingRows(throttle, brake, target, waits, np.asarray(curvature, float), excursions)


def session_excursions(session: Session, cfg: IntentConfig, track: Track | None) -> np.ndarray:
    """Bool per row: the session's excursions off the road with their margins, on its own
    `track` (None, a track that did not load: none, off-road is measured against it)."""
    t = session.column("t_s")
    if track is None:
        return np.zeros(len(t), bool)
    off_road = off_road_rows(session, track)
    return excursion_rows(t, off_road, cfg.excursion_before_s, cfg.excursion_after_s)
