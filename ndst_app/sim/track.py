"""Tracks: a chain of straight and circular pieces, loaded from JSON, queried in closed form.

The paper's tracks are straights joined by 90 degree arcs, so a piecewise description is exact
and projection onto it needs no sampled polyline: every query below is a few numpy operations
per piece, vectorized over points. Conventions: stations run along the centreline from the
start; lateral offsets are signed, left of the direction of travel positive; curvature is
positive for left turns.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ndst_app.jsonvalues import finite_number, short_repr

TRACKS_DIR = Path(__file__).resolve().parents[2] / "assets" / "tracks"
CLOSE_TOLERANCE_M = 0.5
CLOSE_TOLERANCE_DEG = 0.5
# Limits of a track file (docs/formats.md, "Limits"): the bundled tracks have 1-19 pieces and
# 15 km at most. The road meshes and the camera's bodies grow with the piece count, so a file
# of 10^5 one-metre pieces would take tens of seconds and a gigabyte before the first step.
MAX_TRACK_FILE_BYTES = 4_000_000
MAX_PIECES = 10_000
MAX_TRACK_LENGTH_M = 1_000_000.0


class TrackError(ValueError):
    """A track file is missing or invalid; the message names the file and the field."""


@dataclass(frozen=True)
class Piece:
    """One straight or arc of the centreline, with its start pose resolved."""

    kind: str  # "straight" or "arc"
    length_m: float  # arc length along the centreline
    curvature_1pm: float  # 0 for straights, +1/R for left arcs, -1/R for right arcs
    start_station_m: float  # station where the piece begins
    x0_m: float  # start position
    y0_m: float
    heading0_rad: float  # start heading, counter-clockwise from +x


@dataclass(frozen=True)
class SpeedZone:
    """From `from_m` on (until the next zone) the target speed is `target_mps`."""

    from_m: float  # zone start station
    target_mps: float  # target speed inside the zone


@dataclass(frozen=True)
class Track:
    """A road: centreline pieces plus width, driving lane and speed zones."""

    name: str  # short name (file stem for bundled tracks)
    road_width_m: float  # full road width, edge to edge
    lane_offset_m: float  # driving-lane centre relative to the centreline, left positive
    closed: bool  # the end joins the start (laps are counted)
    pieces: tuple[Piece, ...]  # the centreline, in driving order
    speed_zones: tuple[SpeedZone, ...] = ()  # optional target speeds by station
    edge_line_inset_m: float = 1.0  # edge lines lie this far inside each road edge
    description: str = ""  # free text shown in listings
    source: str = ""  # the file it was loaded from

    # -- derived geometry -------------------------------------------------------------------
    @property
    def length_m(self) -> float:
        last = self.pieces[-1]
        return last.start_station_m + last.length_m

    @property
    def half_width_m(self) -> float:
        return self.road_width_m / 2.0

    @property
    def curves(self) -> tuple[Piece, ...]:
        return tuple(p for p in self.pieces if p.kind == "arc")

    @property
    def min_radius_m(self) -> float | None:
        radii = [1.0 / abs(p.curvature_1pm) for p in self.curves]
        return min(radii) if radii else None

    def _arrays(self) -> tuple[np.ndarray, ...]:
        # Cached by hand: the dataclass is frozen, so object.__setattr__ is the honest way.
        cached = self.__dict__.get("_piece_arrays")
        if cached is None:
            cols = [
                [getattr(p, f) for p in self.pieces]
                for f in ("start_station_m", "length_m", "curvature_1pm", "x0_m", "y0_m")
            ]
            heading = [p.heading0_rad for p in self.pieces]
            cached = tuple(np.asarray(c, dtype=float) for c in (*cols, heading))
            object.__setattr__(self, "_piece_arrays", cached)
        return cached

    def wrap(self, station_m: np.ndarray | float) -> np.ndarray:
        """Stations folded into [0, length) on a closed track, clipped on an open one."""
        s = np.asarray(station_m, dtype=float)
        return np.mod(s, self.length_m) if self.closed else np.clip(s, 0.0, self.length_m)

    def _piece_index(self, s: np.ndarray) -> np.ndarray:
        starts = self._arrays()[0]
        return np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(self.pieces) - 1)

    def pose_at(
        self, station_m: np.ndarray | float, offset_m: np.ndarray | float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World (x, y, heading) at a station and a signed lateral offset (left positive)."""
        s = self.wrap(station_m)
        i = self._piece_index(s)
        s0, _, k, x0, y0, h0 = (a[i] for a in self._arrays())
        u = s - s0
        h = h0 + k * u
        # Chord of an arc, with the straight as its k -> 0 limit (sinc form avoids 0/0).
        half = 0.5 * k * u
        chord = u * np.sinc(half / np.pi)
        x = x0 + chord * np.cos(h0 + half)
        y = y0 + chord * np.sin(h0 + half)
        off = np.asarray(offset_m, dtype=float)
        return x - off * np.sin(h), y + off * np.cos(h), h

    def heading_at(self, station_m: np.ndarray | float) -> np.ndarray:
        return self.pose_at(station_m)[2]

    def curvature_at(self, station_m: np.ndarray | float) -> np.ndarray:
        """Signed curvature (1/m, left positive) of the centreline at a station."""
        s = self.wrap(station_m)
        k = self._arrays()[2][self._piece_index(s)]
        if not self.closed:
            k = np.where(
                (np.asarray(station_m) < 0) | (np.asarray(station_m) > self.length_m), 0, k
            )
        return k

    def project(
        self,
        x_m: np.ndarray | float,
        y_m: np.ndarray | float,
        hint_station_m: float | None = None,
        window_m: float = 150.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest centreline station and signed offset (left positive) of points.

        With `hint_station_m` only pieces within `window_m` of the hint are candidates, which
        keeps a car on its own stretch where two parts of a track pass close to each other.
        """
        px = np.atleast_1d(np.asarray(x_m, dtype=float))[:, None]
        py = np.atleast_1d(np.asarray(y_m, dtype=float))[:, None]
        if hint_station_m is None:
            return self._project_on(np.arange(len(self.pieces)), px, py, None, window_m)
        # Only the pieces overlapping the window can hold a candidate near the hint, so a step
        # costs the same on a track of many pieces as on one of a few.
        near = self._pieces_near(float(hint_station_m), window_m)
        found = self._project_on(near, px, py, float(hint_station_m), window_m)
        if found is not None:
            return found
        return self._project_on(
            np.arange(len(self.pieces)), px, py, float(hint_station_m), window_m, True
        )

    def _pieces_near(self, station_m: float, window_m: float) -> np.ndarray:
        """Indices of the pieces overlapping [station - window, station + window]."""
        starts, lengths = self._arrays()[:2]
        n = len(self.pieces)
        lo, hi = station_m - window_m, station_m + window_m
        if self.closed and (hi - lo >= self.length_m):
            return np.arange(n)
        spans = [(lo, hi)]
        if self.closed:
            spans = [(lo + k * self.length_m, hi + k * self.length_m) for k in (-1, 0, 1)]
        out = []
        for a, b in spans:
            first = max(0, int(np.searchsorted(starts + lengths, a, side="left")))
            last = min(n, int(np.searchsorted(starts, b, side="right")))
            if first < last:
                out.append(np.arange(first, last))
        return np.unique(np.concatenate(out)) if out else np.arange(min(n, 1))

    def _project_on(
        self,
        idx: np.ndarray,
        px: np.ndarray,
        py: np.ndarray,
        hint_station_m: float | None,
        window_m: float,
        every_piece: bool = False,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """`project` over the pieces `idx`; None when a point has no candidate near the hint
        among them, unless they are `every_piece` (then such a point searches them all)."""
        s0, length, k, x0, y0, h0 = (a[idx] for a in self._arrays())
        tx0, ty0 = np.cos(h0), np.sin(h0)
        # Straights: clamp the projection onto the segment.
        along = np.clip((px - x0) * tx0 + (py - y0) * ty0, 0.0, length)
        # Arcs: angle swept around the centre, clamped to the arc (nearest end when outside).
        safe_k = np.where(k == 0.0, 1.0, k)
        radius = 1.0 / np.abs(safe_k)
        sign = np.sign(safe_k)
        cx, cy = x0 - ty0 / safe_k, y0 + tx0 / safe_k
        phi = np.arctan2(py - cy, px - cx) - np.arctan2(y0 - cy, x0 - cx)
        swept = np.mod(sign * phi, 2.0 * np.pi)
        sweep = length / radius
        beyond = swept > sweep
        to_end = swept - sweep
        to_start = 2.0 * np.pi - swept
        swept = np.where(beyond, np.where(to_end < to_start, sweep, 0.0), swept)
        u = np.where(k == 0.0, along, swept * radius)
        # Pose of the candidate nearest points, same closed form as pose_at.
        half = 0.5 * k * u
        chord = u * np.sinc(half / np.pi)
        qx = x0 + chord * np.cos(h0 + half)
        qy = y0 + chord * np.sin(h0 + half)
        h = h0 + k * u
        dx, dy = px - qx, py - qy
        dist2 = dx * dx + dy * dy
        if hint_station_m is not None:
            gap = np.abs(s0 + u - hint_station_m)
            if self.closed:
                gap = np.minimum(gap, self.length_m - gap)
            far = gap > window_m
            lost = far.all(axis=1, keepdims=True)
            if lost.any() and not every_piece:
                return None
            # A hint far from every candidate (a teleported car) falls back to the global search.
            dist2 = np.where(far & ~lost, np.inf, dist2)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(px.shape[0])
        station = s0[best] + u[rows, best]
        offset = np.cos(h[rows, best]) * dy[rows, best] - np.sin(h[rows, best]) * dx[rows, best]
        return station, offset

    def lane_offset(self, road_offset_m: np.ndarray | float) -> np.ndarray:
        """Offset from the driving-lane centre, given the offset from the road centreline."""
        return np.asarray(road_offset_m, dtype=float) - self.lane_offset_m

    def on_road(self, x_m: np.ndarray | float, y_m: np.ndarray | float) -> np.ndarray:
        """True where a point lies on the road surface (edge to edge, within the track's ends)."""
        s, off = self.project(x_m, y_m)
        inside = np.abs(off) <= self.half_width_m
        if not self.closed:
            # Projection clamps to the ends; a point beyond an end is off the road.
            x_e, y_e, _ = self.pose_at(s, off)
            inside &= np.hypot(x_e - np.atleast_1d(x_m), y_e - np.atleast_1d(y_m)) < 1e-6
        return inside

    def target_speed_at(self, station_m: np.ndarray | float, default_mps: float) -> np.ndarray:
        """Target speed from the speed zones, `default_mps` before the first zone or without."""
        s = self.wrap(station_m)
        if not self.speed_zones:
            return np.full_like(s, default_mps)
        starts = np.array([z.from_m for z in self.speed_zones])
        speeds = np.array([z.target_mps for z in self.speed_zones])
        i = np.searchsorted(starts, s, side="right") - 1
        return np.where(i >= 0, speeds[np.maximum(i, 0)], default_mps)

    def sample(self, spacing_m: float = 2.0) -> tuple[np.ndarray, ...]:
        """Stations, x, y, heading, curvature along the centreline, every piece boundary kept."""
        stations = [np.zeros(1)]
        for p in self.pieces:
            n = max(1, math.ceil(p.length_m / spacing_m)) if p.kind == "arc" else 1
            stations.append(p.start_station_m + p.length_m * np.arange(1, n + 1) / n)
        s = np.concatenate(stations)
        x, y, h = self.pose_at(np.minimum(s, self.length_m - 1e-9))
        if s[-1] >= self.length_m:
            # pose_at wraps the last point on a closed track; take the true end pose instead.
            x[-1], y[-1], h[-1] = _end_pose(self.pieces[-1])
        return s, x, y, h, self.curvature_at(np.minimum(s, self.length_m - 1e-9))

    def summary(self) -> dict[str, Any]:
        radius = self.min_radius_m
        return {
            "name": self.name,
            "length_m": round(self.length_m, 1),
            "closed": self.closed,
            "curves": len(self.curves),
            "min_radius_m": None if radius is None else round(radius, 1),
            "road_width_m": self.road_width_m,
            "description": self.description,
        }


def _end_pose(p: Piece) -> tuple[float, float, float]:
    h1 = p.heading0_rad + p.curvature_1pm * p.length_m
    if p.curvature_1pm == 0.0:
        return (
            p.x0_m + p.length_m * math.cos(p.heading0_rad),
            p.y0_m + p.length_m * math.sin(p.heading0_rad),
            h1,
        )
    r = 1.0 / p.curvature_1pm
    return (
        p.x0_m + r * (math.sin(h1) - math.sin(p.heading0_rad)),
        p.y0_m - r * (math.cos(h1) - math.cos(p.heading0_rad)),
        h1,
    )


# -- loading -----------------------------------------------------------------------------------
def _number(d: Mapping[str, Any], key: str, where: str, positive: bool = True) -> float:
    if key not in d:
        raise TrackError(f"{where}: missing field '{key}'")
    v = finite_number(d[key])
    if v is None:
        raise TrackError(
            f"{where}: field '{key}' must be a finite number, got {short_repr(d[key])}"
        )
    if positive and v <= 0:
        raise TrackError(f"{where}: field '{key}' must be > 0, got {v!r}")
    return v


def build_pieces(
    specs: Sequence[Mapping[str, Any]], start: tuple[float, float, float], where: str
) -> tuple[Piece, ...]:
    """Chain piece specifications from a start pose (x, y, heading_rad)."""
    if not isinstance(specs, list | tuple) or not specs:
        raise TrackError(f"{where}: 'pieces' must be a non-empty list")
    if len(specs) > MAX_PIECES:
        raise TrackError(
            f"{where}: field 'pieces' holds {len(specs)} pieces, more than the limit of "
            f"{MAX_PIECES}"
        )
    x, y, h = start
    s = 0.0
    pieces = []
    for i, spec in enumerate(specs):
        here = f"{where}: pieces[{i}]"
        if not isinstance(spec, Mapping):
            raise TrackError(f"{here} must be an object")
        kind = spec.get("type")
        if kind == "straight":
            length, k = _number(spec, "length_m", here), 0.0
        elif kind == "arc":
            radius = _number(spec, "radius_m", here)
            angle = _number(spec, "angle_deg", here)
            if angle > 360:
                raise TrackError(f"{here}: field 'angle_deg' must be <= 360, got {angle}")
            direction = spec.get("direction")
            if direction not in ("left", "right"):
                raise TrackError(f"{here}: field 'direction' must be 'left' or 'right'")
            length = radius * math.radians(angle)
            k = (1.0 if direction == "left" else -1.0) / radius
        else:
            raise TrackError(f"{here}: field 'type' must be 'straight' or 'arc', got {kind!r}")
        if not (math.isfinite(length) and length > 0):
            raise TrackError(f"{here}: its length {length!r} m must be a positive finite number")
        piece = Piece(kind, length, k, s, x, y, h)
        pieces.append(piece)
        x, y, h = _end_pose(piece)
        s += length
        # Each piece finite is not enough: 1e308 m twice overflows the station or the pose.
        if not all(math.isfinite(v) for v in (x, y, h, s)):
            raise TrackError(f"{here}: the track grows beyond the range of a float there")
        if s > MAX_TRACK_LENGTH_M:
            raise TrackError(
                f"{here}: the track grows longer than the limit of {MAX_TRACK_LENGTH_M:.0f} m there"
            )
    return tuple(pieces)


def track_from_dict(d: Mapping[str, Any], where: str = "track") -> Track:
    """Validate a parsed track file; errors name the field."""
    if not isinstance(d, Mapping):
        raise TrackError(f"{where}: the file must hold a JSON object")
    name = d.get("name")
    if not isinstance(name, str) or not name.strip():
        raise TrackError(f"{where}: field 'name' must be a non-empty string")
    width = _number(d, "road_width_m", where)
    lane = _number(d, "lane_offset_m", where, positive=False)
    if abs(lane) >= width / 2:
        raise TrackError(f"{where}: field 'lane_offset_m' must lie inside the road (|x| < width/2)")
    closed = d.get("closed")
    if not isinstance(closed, bool):
        raise TrackError(f"{where}: field 'closed' must be true or false")
    start = d.get("start", {"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0})
    if not isinstance(start, Mapping):
        raise TrackError(f"{where}: field 'start' must be an object")
    pose = tuple(
        _number(start, k, f"{where}: start", positive=False) for k in ("x_m", "y_m", "heading_deg")
    )
    pieces = build_pieces(d.get("pieces"), (pose[0], pose[1], math.radians(pose[2])), where)
    inset = _number(d, "edge_line_inset_m", where) if "edge_line_inset_m" in d else 1.0
    zones = []
    raw_zones = d.get("speed_zones", []) or []
    if not isinstance(raw_zones, list):
        raise TrackError(
            f"{where}: field 'speed_zones' must be a list, got {short_repr(raw_zones)}"
        )
    for i, z in enumerate(raw_zones):
        here = f"{where}: speed_zones[{i}]"
        if not isinstance(z, Mapping):
            raise TrackError(f"{here} must be an object")
        zones.append(SpeedZone(_number(z, "from_m", here, False), _number(z, "target_mps", here)))
    if [z.from_m for z in zones] != sorted(z.from_m for z in zones):
        raise TrackError(f"{where}: 'speed_zones' must be sorted by 'from_m'")
    track = Track(
        name=name,
        road_width_m=width,
        lane_offset_m=lane,
        closed=closed,
        pieces=pieces,
        speed_zones=tuple(zones),
        edge_line_inset_m=inset,
        description=str(d.get("description", "")),
        source=where,
    )
    if closed:
        ex, ey, eh = _end_pose(pieces[-1])
        gap_m = math.hypot(ex - pieces[0].x0_m, ey - pieces[0].y0_m)
        turn = math.degrees(eh - pieces[0].heading0_rad)
        gap_deg = abs((turn + 180.0) % 360.0 - 180.0)
        if gap_m > CLOSE_TOLERANCE_M or gap_deg > CLOSE_TOLERANCE_DEG:
            raise TrackError(
                f"{where}: field 'closed' is true but the pieces end {gap_m:.2f} m and "
                f"{gap_deg:.2f} deg from the start (tolerance {CLOSE_TOLERANCE_M} m, "
                f"{CLOSE_TOLERANCE_DEG} deg)"
            )
    return track


def track_path(name_or_path: str | Path) -> Path:
    """A bundled track name (`circuit-train`) or a path to any track file."""
    p = Path(name_or_path)
    if p.suffix == ".json" or p.exists() or len(p.parts) > 1:
        if not p.is_file():
            raise TrackError(f"track file not found: {p}")
        return p
    bundled = TRACKS_DIR / f"{name_or_path}.json"
    if not bundled.is_file():
        known = ", ".join(bundled_track_names()) or "none"
        raise TrackError(f"unknown track '{name_or_path}' (bundled: {known}; or give a path)")
    return bundled


def load_track(name_or_path: str | Path) -> Track:
    """Load and validate a track by bundled name or by path."""
    path = track_path(name_or_path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise TrackError(f"{path}: cannot read: {e}") from e
    if size > MAX_TRACK_FILE_BYTES:
        raise TrackError(
            f"{path}: the file has {size} bytes, more than the limit of "
            f"{MAX_TRACK_FILE_BYTES} for a track"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise TrackError(f"{path}: cannot read: {e}") from e
    except RecursionError:
        raise TrackError(f"{path}: nested too deeply to be a track") from None
    except ValueError as e:
        # JSONDecodeError, and integers beyond Python's digit limit (also a ValueError).
        raise TrackError(f"{path}: not valid JSON: {e}") from None
    try:
        return track_from_dict(data, str(path))
    except TrackError:
        raise
    except (ArithmeticError, ValueError, RecursionError) as e:
        # e.g. "math domain error" from extreme geometry: say which file it came from.
        raise TrackError(f"{path}: cannot be built ({type(e).__name__}: {e})") from None


def bundled_track_names() -> list[str]:
    return sorted(p.stem for p in TRACKS_DIR.glob("*.json"))
