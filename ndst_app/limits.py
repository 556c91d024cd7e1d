"""The budgets of a headless drive (docs/formats.md, "Limits").

An accepted number must end in finite time: `--duration inf` or `--distance 1e308` would
run until the disk is full, with a progress bar that can never say when. The limits are far
beyond any real take (the paper's sessions are minutes) and keep a session within a disk's
reach: a day of 20 Hz frames is about 1.7 million JPEGs.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

MAX_DURATION_S = 86_400.0  # one day of simulated time
MAX_DISTANCE_M = 2_000_000.0  # 2,000 km: a day at 23 m/s
MAX_LAPS = 10_000  # laps of a closed track (the shortest bundled one: 28,000 km)
NO_PROGRESS_S = 60.0  # a drive ends when the car has moved less than NO_PROGRESS_M this long
# Along the track: less than this in NO_PROGRESS_S (0.08 m/s on average) goes nowhere, also
# for a car that creeps in stops and starts (a PB once rolled 0.3 m every 4 s for 30 min).
NO_PROGRESS_M = 5.0


def budget_problem(value: float | int | None, limit: float, unit: str) -> str | None:
    """What is wrong with one budget ("must be ..., got ..."), or None when it is fine."""
    if value is None:
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return f"must be a finite number, got {value}"
    if not value > 0:
        return f"must be > 0, got {value}"
    if value > limit:
        return f"must be at most {limit:g}{unit}, got {value:g}{unit}"
    return None


def budget_arg(kind: type, limit: float, unit: str) -> Callable[[str], float | int]:
    """An argparse type for a drive's limit: a number, positive, finite, within `limit`."""

    def parse(text: str) -> float | int:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
        problem = budget_problem(v, limit, unit)
        if problem is not None:
            raise argparse.ArgumentTypeError(problem)
        return v

    return parse
