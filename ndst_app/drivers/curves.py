"""How fast a driver may be here to still slow for every curve ahead, by their own rule.

People slow for a curve as such, not just for grip (the paper's drivers took 550 m arcs at
15 of 20 m/s), so the speed accepted in a curve is the lower of `ratio` times the target and
the speed at which the lateral acceleration reaches `curve_ay_mps2`. Braking for it starts
where a deceleration of `plan_decel_mps2` just reaches that speed at the curve's entry.
Scripted styles and keyboard personas share this rule, each with its own numbers.
"""

from __future__ import annotations

import math

import numpy as np

from ndst_app.sim.track import Track


def curve_limited_speed(
    track: Track,
    station_m: float,
    speed_mps: float,
    target_mps: float,
    plan_decel_mps2: float,
    ratio: float,
    curve_ay_mps2: float,
) -> float:
    """Highest speed at `station_m` from which every curve ahead is met (inf: none ahead)."""
    horizon = speed_mps**2 / (2 * plan_decel_mps2) + 40.0
    ds = np.arange(0.0, min(horizon, 600.0), 5.0)
    k = np.abs(track.curvature_at(station_m + ds))
    if not track.closed:
        k = np.where(station_m + ds > track.length_m, 0.0, k)
    if not np.any(k > 0):
        return math.inf
    curve_v = np.minimum(ratio * target_mps, np.sqrt(curve_ay_mps2 / np.maximum(k, 1e-9)))
    curve_v = np.where(k > 0, curve_v, np.inf)
    return float(np.min(np.sqrt(curve_v**2 + 2 * plan_decel_mps2 * ds)))
