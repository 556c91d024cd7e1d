"""The budgets of a headless drive (docs/formats.md, "Limits").

An accepted number must end in finite time: `--duration inf` or `--distance 1e308` would
run until the disk is full, with a progress bar that can never say when. The limits are far
beyond any real take (the paper's sessions are minutes) and keep a session within a disk's
reach: a day of 20 Hz frames is about 1.7 million JPEGs.
"""

from __future__ import annotations

import math

MAX_DURATION_S = 86_400.0  # one day of simulated time
MAX_DISTANCE_M = 2_000_000.0  # 2,000 km: a day at 23 m/s
MAX_LAPS = 10_000  # laps of a closed track (the shortest bundled one: 28,000 km)
NO_PROGRESS_S = 60.0  # a drive ends when the car has moved less than NO_PROGRESS_M this long
NO_PROGRESS_M = 0.5  # along the track; a stop of the target profiles holds 3 s


def budget_problem(name: str, value: float | int | None, limit: float, unit: str) -> str | None:
    """What is wrong with one budget (`name` as the user wrote it), or None when it is fine."""
    if value is None:
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return f"{name} must be a finite number, got {value}"
    if not value > 0:
        return f"{name} must be > 0, got {value}"
    if value > limit:
        return f"{name} must be at most {limit:g}{unit}, got {value:g}{unit}"
    return None
