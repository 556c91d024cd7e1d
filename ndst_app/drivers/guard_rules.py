"""The guard's rules by name, and the per-step bit mask a drive records (no torch: metrics
read it from sessions)."""

from __future__ import annotations

import math

import numpy as np

GUARD_RULES: tuple[str, ...] = (
    "steering",  # steering bounded to the BDM's +- max_steer_correction or the ay envelope
    "bdm_brake",  # the BDM brakes firmly: its brake is kept
    "lateral_accel",  # the car corners beyond max_ay_mps2: no more throttle, no less brake
    "top_speed",  # above the driver's top speed
    "target_speed",  # above the target plus the driver's overshoot (or own level under it)
    "curve_speed",  # above the driver's speed for the curves ahead
    "launch",  # standing with a target > 0 where the BDM would move off
    # far below the target on a clear road: at least the driver's own pedal (or the
    # acceleration a driver cut short on their way to their level still had, or the one a
    # driver had on an approach from under their held band to their level)
    "progress",
)
BIT = {name: 1 << i for i, name in enumerate(GUARD_RULES)}


def rules_of(mask: float) -> list[str]:
    """The rule names of a per-step `guard` value (a session's guard column)."""
    m = int(mask) if math.isfinite(mask) and mask > 0 else 0
    return [name for name, bit in BIT.items() if m & bit]


def rule_counts(masks: np.ndarray) -> dict[str, int]:
    """Steps each rule acted in a drive's `guard` column (NaN and 0 count for none)."""
    m = np.nan_to_num(np.asarray(masks, float), nan=0.0, posinf=0.0, neginf=0.0)
    m = np.clip(m, 0, 2 ** len(GUARD_RULES) - 1).astype(np.int64)
    return {name: int(np.count_nonzero(m & bit)) for name, bit in BIT.items()}
