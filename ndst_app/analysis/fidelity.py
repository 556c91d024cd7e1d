"""Style fidelity: a drive's metrics against its driver's, metric by metric."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# The metrics that describe how a drive was driven (analysis.metrics computes them).
STYLE_KEYS: tuple[str, ...] = (
    "dist_to_target_from_standstill_m",
    "curve_exit_dist_to_target_m",
    "ax_p95_mps2",
    "ax_p05_mps2",
    "ay_p95_abs_mps2",
    "gg_area",
    "mean_speed_mps",
)

__all__ = ["STYLE_KEYS", "relative_difference", "relative_error", "style_fidelity"]


def _number(x: object) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating):
        return None
    f = float(x)
    return f if math.isfinite(f) else None


def relative_difference(value: float | None, reference: float | None) -> float | None:
    """(value - reference) / |reference| with its sign; None if either is missing or ref is 0."""
    v, r = _number(value), _number(reference)
    if v is None or r is None or r == 0:
        return None
    return (v - r) / abs(r)


def relative_error(value: float | None, reference: float | None) -> float | None:
    """|value - reference| / |reference|; None if either is missing or the reference is 0."""
    d = relative_difference(value, reference)
    return None if d is None else abs(d)


def style_fidelity(
    metrics: Mapping[str, Any],
    reference_metrics: Mapping[str, Any],
    keys: Sequence[str] = STYLE_KEYS,
) -> dict[str, float | None]:
    """Relative error of each style metric against the reference drive (the driver's own),
    plus "mean_rel_error" over those that are defined (None if none is)."""
    out: dict[str, float | None] = {
        k: relative_error(metrics.get(k), reference_metrics.get(k)) for k in keys
    }
    known = [e for e in out.values() if e is not None]
    out["mean_rel_error"] = float(np.mean(known)) if known else None
    return out
