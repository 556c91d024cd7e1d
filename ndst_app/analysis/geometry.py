"""The G-G diagram's spread: the convex hull of (ax, ay) points and its area."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

__all__ = ["convex_hull", "gg_area"]


def convex_hull(points: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """Convex hull (Andrew's monotone chain), counter-clockwise, without collinear points.

    Returns an (m, 2) array; m < 3 for degenerate input (no points, one point, a segment).
    Non-finite points are ignored.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return np.zeros((0, 2))
    # np.unique sorts lexicographically by x then y, which is the order the chain needs.
    pts = np.unique(pts, axis=0)
    if len(pts) < 3:
        return pts
    ordered = [(float(x), float(y)) for x, y in pts]

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def chain(seq: Iterable[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            # <= 0 also drops collinear middle points, so a straight line has no area.
            while len(out) >= 2 and cross(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out

    lower = chain(ordered)
    upper = chain(reversed(ordered))
    hull = lower[:-1] + upper[:-1]
    return np.asarray(hull, dtype=float).reshape(-1, 2)


def gg_area(ax_mps2: np.ndarray, ay_mps2: np.ndarray) -> float:
    """Area (m^2/s^4) of the convex hull of the G-G points; 0 for fewer than 3 in general
    position."""
    hull = convex_hull(np.column_stack([np.ravel(ax_mps2), np.ravel(ay_mps2)]))
    if len(hull) < 3:
        return 0.0
    x, y = hull[:, 0], hull[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
