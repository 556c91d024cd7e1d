"""What a guided take plans with: the track's straights, and point-mass reference drivers
(their acceleration fading with speed, the curve speed of the scripted styles: the lower of
`curve_ratio` times the target and the grip speed at `curve_ay`) that say how fast a driver
gets on each straight."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ndst_app.sim.track import Track

TOP_BAND_MPS = 28.0  # the coverage's top speed band starts here


@dataclass(frozen=True)
class ReferenceDriver:
    """A point-mass driver used to judge what a straight allows."""

    name: str  # "brisk" or "gentle", for the notes
    accel_mps2: float  # acceleration at low speed
    accel_at_30_mps2: float  # acceleration left at 30 m/s (geometric fade from fade_from)
    fade_from_mps: float  # speed where the acceleration starts to fade
    decel_mps2: float  # braking planned for a curve ahead
    curve_ay_mps2: float  # lateral acceleration accepted in curves
    curve_ratio: float = 0.75  # curve speed at most this fraction of the target

    def accel(self, v_mps: np.ndarray) -> np.ndarray:
        span = max(30.0 - self.fade_from_mps, 1e-6)
        x = np.clip((v_mps - self.fade_from_mps) / span, 0.0, None)
        return self.accel_mps2 * (self.accel_at_30_mps2 / self.accel_mps2) ** x

    def curve_mps(self, curvature_1pm: float, target_mps: float) -> float:
        grip = math.sqrt(self.curve_ay_mps2 / max(abs(curvature_1pm), 1e-9))
        return min(self.curve_ratio * target_mps, grip)

    def peak_mps(self, v0_mps: float, length_m: float, v_end_mps: float, top_mps: float) -> float:
        """Highest speed on a straight entered at v0 that still slows to v_end at its end."""
        ds = 1.0
        v, best = v0_mps, v0_mps
        for s in np.arange(0.0, length_m, ds):
            room = length_m - s
            # The braking this speed needs before the end must still fit.
            if v > v_end_mps and (v * v - v_end_mps**2) / (2 * self.decel_mps2) >= room:
                break
            best = max(best, v)
            if v < top_mps:
                v = math.sqrt(v * v + 2 * float(self.accel(np.asarray(v))) * ds)
        return min(best, top_mps)


# Near the scripted styles B and A (ndst_app.drivers.scripted), planned at 0.7 of peak braking.
BRISK = ReferenceDriver("brisk", 1.15, 0.46, 15.0, 2.1, 3.5)
GENTLE = ReferenceDriver("gentle", 0.6, 0.042, 17.0, 0.7, 2.0)


@dataclass(frozen=True)
class Straight:
    """A run of straight road and the curves around it (stations on the first lap)."""

    curve_start_m: float  # where the curve before it starts (= start_m without one)
    start_m: float  # where the straight starts
    length_m: float  # its length
    curvature_before_1pm: float  # sharpest |curvature| of the curve before it
    curvature_after_1pm: float  # sharpest |curvature| of the curve after it


def straights_of(track: Track, step_m: float = 1.0) -> list[Straight]:
    """The track's straights in driving order; on a closed track one across the start line
    is one straight."""
    s = np.arange(0.0, track.length_m, step_m)
    k = np.abs(track.curvature_at(s))
    straight = k == 0
    if straight.all() or not straight.any():
        return [Straight(0.0, 0.0, track.length_m, 0.0, 0.0)] if straight.all() else []
    n = len(s)
    # Rotate a closed track so that it begins at a curve: no run is cut at the start line.
    shift = int(np.flatnonzero(~straight)[0]) if track.closed else 0
    idx = (np.arange(n) + shift) % n if track.closed else np.arange(n)
    st, kk = straight[idx], k[idx]
    edges = np.flatnonzero(np.diff(st.astype(np.int8)))
    bounds = np.concatenate([[0], edges + 1, [n]])
    runs = [(a, b, bool(st[a])) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    out = []
    for j, (a, b, is_straight) in enumerate(runs):
        if not is_straight:
            continue
        before = runs[j - 1] if j > 0 else (runs[-1] if track.closed else None)
        after = runs[j + 1] if j + 1 < len(runs) else (runs[0] if track.closed else None)
        k_before = float(kk[before[0] : before[1]].max()) if before and not before[2] else 0.0
        k_after = float(kk[after[0] : after[1]].max()) if after and not after[2] else 0.0
        curve_start = before[0] if before and not before[2] else a
        start = float(s[idx[a]])
        c0 = float(s[idx[curve_start]])
        if track.closed and c0 > start:
            c0 -= track.length_m  # the curve before lies across the start line
        out.append(Straight(c0, start, (b - a) * step_m, k_before, k_after))
    return sorted(out, key=lambda x: x.start_m)
