"""Triangle meshes of a track's road surface and markings, in numpy only.

Both the pybullet camera and the browser's 3D view draw the road from these meshes, so the
geometry lives in one place. Every kind of mesh is cut into the same station chunks (chunk i of
"surface", "edge_lines" and "centre_dashes" covers the same stretch of road), which lets a
renderer show only the chunks near the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ndst_app.sim.track import Track

SURFACE_RGBA = (0.33, 0.33, 0.35, 1.0)
EDGE_LINE_RGBA = (0.95, 0.78, 0.12, 1.0)
DASH_RGBA = (0.96, 0.96, 0.96, 1.0)
LINE_WIDTH_M = 0.15
DASH_M = 5.0
DASH_GAP_M = 5.0
# Markings sit just above the asphalt: coplanar triangles would z-fight in any rasteriser.
EDGE_LINE_Z_M = 0.01
DASH_Z_M = 0.02
# The surface texture repeats every this many metres along the road (u spans the width).
SURFACE_UV_PERIOD_M = 11.0


@dataclass(frozen=True)
class Mesh:
    """Triangles in world coordinates (z up), counter-clockwise seen from above."""

    vertices: np.ndarray  # (N, 3) float32, metres
    faces: np.ndarray  # (M, 3) int32 indices into vertices
    uvs: np.ndarray | None  # (N, 2) float32 texture coordinates, or None for a flat colour
    color_rgba: tuple[float, float, float, float]  # base colour, 0..1


def _stations(track: Track, start_m: float, end_m: float, spacing_m: float) -> np.ndarray:
    """Stations from start to end, at most spacing_m apart, keeping every piece boundary inside.

    Straights are subdivided too: long thin triangles that cross the near plane get clipped
    badly by simple rasterisers, and a renderer culling by chunk needs short pieces anyway.
    """
    bounds = [p.start_station_m for p in track.pieces if start_m < p.start_station_m < end_m]
    knots = [start_m, *bounds, end_m]
    out = [np.array([start_m])]
    for a, b in zip(knots[:-1], knots[1:], strict=True):
        n = max(1, math.ceil((b - a) / spacing_m - 1e-9))
        out.append(a + (b - a) * np.arange(1, n + 1) / n)
    return np.concatenate(out)


def _strip(
    track: Track, s: np.ndarray, left_m: float, right_m: float, z_m: float, v_period_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A quad strip between two lateral offsets (left > right) along stations s."""
    lx, ly, _ = track.pose_at(s, left_m)
    rx, ry, _ = track.pose_at(s, right_m)
    n = len(s)
    verts = np.empty((2 * n, 3), dtype=np.float32)
    verts[0::2, 0], verts[0::2, 1] = rx, ry
    verts[1::2, 0], verts[1::2, 1] = lx, ly
    verts[:, 2] = z_m
    uvs = np.empty((2 * n, 2), dtype=np.float32)
    uvs[0::2, 0], uvs[1::2, 0] = 0.0, 1.0
    # Whole repeats dropped: float32 keeps its precision on a 15 km track, and the texture
    # still runs on without a seam from one chunk to the next.
    uvs[:, 1] = np.repeat(math.fmod(s[0] / v_period_m, 1.0) + (s - s[0]) / v_period_m, 2)
    r0 = 2 * np.arange(n - 1, dtype=np.int32)
    # (right_i, right_i+1, left_i+1) and (right_i, left_i+1, left_i): counter-clockwise from +z.
    faces = np.concatenate(
        [np.stack([r0, r0 + 2, r0 + 3], axis=1), np.stack([r0, r0 + 3, r0 + 1], axis=1)]
    ).astype(np.int32)
    return verts, faces, uvs


def _merge(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], rgba: tuple, uv: bool) -> Mesh:
    verts, faces, uvs, base = [], [], [], 0
    for v, f, t in parts:
        verts.append(v)
        faces.append(f + base)
        uvs.append(t)
        base += len(v)
    if not verts:
        uvs_empty = np.zeros((0, 2), np.float32) if uv else None
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), uvs_empty, rgba)
    return Mesh(
        np.concatenate(verts),
        np.concatenate(faces).astype(np.int32),
        np.concatenate(uvs) if uv else None,
        rgba,
    )


def dash_stations(track: Track) -> np.ndarray:
    """Start stations of the centre-line dashes (5 m dash, 5 m gap from station 0)."""
    period = DASH_M + DASH_GAP_M
    n = math.floor(track.length_m / period + 1e-9)
    starts = period * np.arange(n)
    if not track.closed and track.length_m - n * period >= DASH_M:
        starts = np.append(starts, n * period)
    return starts


def road_meshes(
    track: Track, spacing_m: float = 2.0, chunk_m: float = 500.0
) -> dict[str, list[Mesh]]:
    """Road surface, edge lines and centre dashes, each as a list of meshes by station chunk.

    Chunks are equal stretches of at most chunk_m; index i covers the same stations in all
    three lists. A closed track's last chunk ends at the start pose (pose_at wraps), so the
    surface joins without a seam.
    """
    if spacing_m <= 0 or chunk_m <= 0:
        raise ValueError("spacing_m and chunk_m must be > 0")
    length = track.length_m
    n_chunks = max(1, math.ceil(length / chunk_m - 1e-9))
    edges = length * np.arange(n_chunks + 1) / n_chunks
    half = track.half_width_m
    line_c = half - track.edge_line_inset_m
    w = LINE_WIDTH_M / 2.0
    dashes = dash_stations(track)
    dash_steps = max(1, math.ceil(DASH_M / min(spacing_m, DASH_M)))
    out: dict[str, list[Mesh]] = {"surface": [], "edge_lines": [], "centre_dashes": []}
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        s = _stations(track, float(a), float(b), spacing_m)
        surface = _strip(track, s, half, -half, 0.0, SURFACE_UV_PERIOD_M)
        out["surface"].append(_merge([surface], SURFACE_RGBA, uv=True))
        lines = [
            _strip(track, s, line_c + w, line_c - w, EDGE_LINE_Z_M, 1.0),
            _strip(track, s, -line_c + w, -line_c - w, EDGE_LINE_Z_M, 1.0),
        ]
        out["edge_lines"].append(_merge(lines, EDGE_LINE_RGBA, uv=False))
        mine = dashes[(dashes >= a) & (dashes < b)]
        parts = [
            _strip(
                track,
                d + np.linspace(0.0, DASH_M, dash_steps + 1),
                w,
                -w,
                DASH_Z_M,
                1.0,
            )
            for d in mine
        ]
        out["centre_dashes"].append(_merge(parts, DASH_RGBA, uv=False))
    return out
