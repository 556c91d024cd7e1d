"""Recorded driving sessions on disk: the writer used while driving and the reader used by
training, analysis and the GUI.

A session is a folder `<sessions_dir>/<driver>/<session_id>/` holding `meta.json`,
`telemetry.csv` (one row per control step) and `frames/NNNNNN.jpg`. The format is a
user-facing contract (docs/formats.md describes it); this module is
its only writer.

Crash safety: a session killed while recording loses at most about the last second of rows
and still opens, marked incomplete. That holds because the image of a row is written before
the row, rows are flushed and fsync'ed every `control_hz` rows, `meta.json` is only ever
replaced atomically, and the reader drops a truncated tail instead of failing on it.

Only the standard library, numpy and cv2: this layer must stay importable without torch,
viser or pybullet.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import json
import logging
import math
import operator
import os
import secrets
import shutil
import stat
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from ndst_app import __version__
from ndst_app.data.names import InvalidNameError, validate_driver_name, validate_session_id
from ndst_app.jsonvalues import finite_number, short_repr

__all__ = [
    "POLICY_COLUMNS",
    "SCHEMA_VERSION",
    "SOURCES",
    "TELEMETRY_COLUMNS",
    "BrokenSession",
    "Session",
    "SessionError",
    "SessionMeta",
    "SessionWriter",
    "frame_file",
    "list_sessions",
    "new_id_dir",
    "new_session_id",
    "resolve_session",
    "scan_sessions",
    "update_meta",
]

log = logging.getLogger(__name__)
MAX_CONTROL_HZ = 10_000.0  # rows per second a meta.json may claim (the recorders write 20)

SCHEMA_VERSION = 1
SOURCES = ("human", "scripted", "policy")
META_FILE = "meta.json"
TELEMETRY_FILE = "telemetry.csv"
FRAMES_DIR = "frames"

TELEMETRY_COLUMNS: tuple[str, ...] = (
    "frame",
    "t_s",
    "image",
    "steering",
    "throttle",
    "brake",
    "speed_mps",
    "vx_mps",
    "vy_mps",
    "ax_mps2",
    "ay_mps2",
    "yaw_rate_rps",
    "x_m",
    "y_m",
    "yaw_rad",
    "station_m",
    "lateral_offset_m",
    "target_speed_mps",
    "source",
)
POLICY_COLUMNS: tuple[str, ...] = (
    "bdm_steering",
    "bdm_throttle",
    "bdm_brake",
    "pb_steering",
    "pb_throttle",
    "pb_brake",
    "pb_weight",
    "guard",
)
_TEXT_COLUMNS = frozenset({"image", "source"})
# The writer supplies these; a caller passing them would be ambiguous about frame numbering.
_WRITER_COLUMNS = frozenset({"frame", "image"})
# %.6g would round a 12 km station or a 2-hour timestamp to 0.1 m / 0.1 s.
_FORMATS: dict[str, str] = {"t_s": "%.4f", "x_m": "%.3f", "y_m": "%.3f", "station_m": "%.3f"}
_DEFAULT_FORMAT = "%.6g"
META_INTERVAL_S = 10.0


class SessionError(ValueError):
    """A session on disk that cannot be read; the message names the file (and line/column)."""


# ----------------------------------------------------------------------------- metadata


@dataclass(frozen=True)
class SessionMeta:
    """The contents of `meta.json`.

    `excluded` holds (from_s, to_s) pairs of `t_s` ranges to leave out of training; on disk
    it is a list of {"from_s": a, "to_s": b}. `camera`, `vehicle` and `extra` are free JSON
    objects (treat them as read-only).
    """

    session_id: str
    driver: str
    track: str
    source: str
    control_hz: float
    camera: dict[str, Any]
    vehicle: dict[str, Any]
    app_version: str
    created_utc: str
    frame_count: int
    duration_s: float
    complete: bool
    telemetry_only: bool
    excluded: tuple[tuple[float, float], ...] = ()
    excluded_all: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict in the on-disk layout (a deep copy)."""
        return {
            "schema_version": self.schema_version,
            "session_id": self.session_id,
            "driver": self.driver,
            "track": self.track,
            "source": self.source,
            "control_hz": self.control_hz,
            "camera": copy.deepcopy(self.camera),
            "vehicle": copy.deepcopy(self.vehicle),
            "app_version": self.app_version,
            "created_utc": self.created_utc,
            "frame_count": self.frame_count,
            "duration_s": self.duration_s,
            "complete": self.complete,
            "telemetry_only": self.telemetry_only,
            "excluded": [{"from_s": a, "to_s": b} for a, b in self.excluded],
            "excluded_all": self.excluded_all,
            "extra": copy.deepcopy(self.extra),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: Path | str | None = None) -> SessionMeta:
        """Validate a parsed `meta.json` and build the metadata.

        Raises SessionError naming `path` (or "session metadata") and the offending key.
        `excluded` entries may be {"from_s", "to_s"} objects or [from_s, to_s] pairs.
        """
        where = str(path) if path is not None else "session metadata"

        def fail(msg: str) -> SessionError:
            return SessionError(f"{where}: {msg}")

        if not isinstance(d, Mapping):
            raise fail(f"expected a JSON object, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in d if k not in known)
        if unknown:
            raise fail(f"unknown key(s) {', '.join(unknown)}")
        optional = {"excluded", "excluded_all", "extra"}
        missing = [k for k in _META_KEY_ORDER if k not in d and k not in optional]
        if missing:
            raise fail(f"missing key(s) {', '.join(missing)}")

        version = d["schema_version"]
        if not _is_int(version):
            raise fail(f"schema_version must be an integer, got {version!r}")
        if version != SCHEMA_VERSION:
            raise fail(
                f"schema_version {version} is not supported "
                f"(this ndst-app {__version__} reads version {SCHEMA_VERSION})"
            )

        def text(key: str) -> str:
            v = d[key]
            if not isinstance(v, str) or not v:
                raise fail(f"{key} must be a non-empty string, got {v!r}")
            return v

        def name(key: str, check: Any) -> str:
            try:
                return check(d[key])
            except InvalidNameError as e:
                raise fail(f"{key}: {e}") from None

        def number(key: str, positive: bool = False) -> float:
            v = finite_number(d[key])
            if v is None or v < 0 or (positive and v == 0):
                kind = "a positive" if positive else "a non-negative"
                raise fail(f"{key} must be {kind} finite number, got {short_repr(d[key])}")
            return v

        def flag(key: str, default: bool | None = None) -> bool:
            v = d.get(key, default)
            if not isinstance(v, bool):
                raise fail(f"{key} must be true or false, got {v!r}")
            return v

        def obj(key: str) -> dict[str, Any]:
            v = d.get(key, {})
            if not isinstance(v, Mapping):
                raise fail(f"{key} must be a JSON object, got {type(v).__name__}")
            return copy.deepcopy(dict(v))

        source = d["source"]
        if source not in SOURCES:
            raise fail(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
        created = text("created_utc")
        try:
            datetime.fromisoformat(created)
        except ValueError:
            raise fail(f"created_utc is not an ISO 8601 time: {created!r}") from None
        frame_count = d["frame_count"]
        if not _is_int(frame_count) or frame_count < 0:
            raise fail(f"frame_count must be a non-negative integer, got {frame_count!r}")
        control_hz = number("control_hz", positive=True)
        if control_hz > MAX_CONTROL_HZ:
            # 1e308 Hz passes as a number and overflows the first rows-per-second count.
            raise fail(f"control_hz must be at most {MAX_CONTROL_HZ:g}, got {control_hz!r}")

        return cls(
            schema_version=SCHEMA_VERSION,
            session_id=name("session_id", validate_session_id),
            driver=name("driver", validate_driver_name),
            track=text("track"),
            source=source,
            control_hz=control_hz,
            camera=obj("camera"),
            vehicle=obj("vehicle"),
            app_version=text("app_version"),
            created_utc=created,
            frame_count=int(frame_count),
            duration_s=number("duration_s"),
            complete=flag("complete"),
            telemetry_only=flag("telemetry_only"),
            excluded=_parse_excluded(d.get("excluded", []), fail),
            excluded_all=flag("excluded_all", False),
            extra=obj("extra"),
        )


_META_KEY_ORDER = (
    "schema_version",
    "session_id",
    "driver",
    "track",
    "source",
    "control_hz",
    "camera",
    "vehicle",
    "app_version",
    "created_utc",
    "frame_count",
    "duration_s",
    "complete",
    "telemetry_only",
    "excluded",
    "excluded_all",
    "extra",
)


def _is_int(v: object) -> bool:
    # bool is an int subclass, but `true` is never a valid count or version.
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _parse_excluded(v: object, fail: Any) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, Sequence) or isinstance(v, str):
        raise fail(f'excluded must be a list of {{"from_s": a, "to_s": b}}, got {v!r}')
    out = []
    for i, item in enumerate(v):
        if isinstance(item, Mapping):
            if set(item) != {"from_s", "to_s"}:
                raise fail(f"excluded[{i}] must have exactly the keys from_s and to_s: {item!r}")
            a, b = item["from_s"], item["to_s"]
        elif isinstance(item, Sequence) and not isinstance(item, str) and len(item) == 2:
            a, b = item
        else:
            raise fail(f'excluded[{i}] must be {{"from_s": a, "to_s": b}}, got {item!r}')
        fa, fb = finite_number(a), finite_number(b)
        if fa is None or fb is None:
            raise fail(
                f"excluded[{i}]: from_s and to_s must be finite numbers, got {short_repr(item)}"
            )
        if fa > fb:
            raise fail(f"excluded[{i}]: from_s {fa} is after to_s {fb}")
        out.append((fa, fb))
    return tuple(out)


JPEG_QUALITY = 90  # camera frames are stored as JPEG at this quality


def encode_jpeg(image_rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """An RGB uint8 frame as the JPEG bytes a session stores."""
    bgr = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {image_rgb.shape}")
    return buf.tobytes()


def as_stored(image_rgb: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """The frame as a session gives it back (JPEG round trip), i.e. what the networks trained on.

    The networks learn from stored frames; a live render fed to them raw differs by the JPEG
    loss, which moved the BDM's throttle by 0.007 on a straight at 27 m/s.
    """
    buf = np.frombuffer(encode_jpeg(image_rgb, quality), dtype=np.uint8)
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def new_session_id() -> str:
    """A fresh session id, "%Y%m%d-%H%M%S-" (UTC) plus 4 random hex digits.

    UTC so that ids sort in recording order across daylight-saving changes; the random
    suffix keeps two sessions started in the same second apart.
    """
    return datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(2)


def new_id_dir(parent: Path) -> Path:
    """Create and return `parent/<new_session_id()>`, drawing again on a same-second clash.

    Creating the folder is what claims the id, so two writers can never share one.
    """
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    while True:
        path = parent / new_session_id()
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue


def fsync_dir(path: Path) -> None:
    # Makes a new or renamed entry survive power loss; some filesystems refuse, which is fine.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write_json(path: Path, obj: Mapping[str, Any]) -> None:
    data = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    # Unique per writer so the recorder and a GUI edit never share a temporary file.
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def _read_meta(meta_path: Path) -> SessionMeta:
    try:
        raw = meta_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SessionError(f"{meta_path}: missing (not a session folder?)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SessionError(f"{meta_path}: cannot be read ({e})") from None
    try:
        d = json.loads(raw)
        return SessionMeta.from_dict(d, meta_path)
    except RecursionError:
        raise SessionError(f"{meta_path}: nested too deeply for session metadata") from None
    except SessionError:
        raise
    except ValueError as e:
        # JSONDecodeError, and integers beyond Python's digit limit (also a ValueError).
        raise SessionError(f"{meta_path}: not valid JSON ({e})") from None


def _session_dir(path: Path | str) -> Path:
    p = Path(path)
    return p.parent if p.name == META_FILE else p


def update_meta(path: Path | str, **changes: Any) -> SessionMeta:
    """Change fields of a session's `meta.json` atomically and return the new metadata.

    `path` is the session folder (or its meta.json). Used for exclusions, e.g.
    `update_meta(p, excluded=[(12.0, 15.5)])` or `update_meta(p, excluded_all=True)`.
    The identity fields (schema_version, session_id, driver) cannot change. A session that is
    still being recorded rewrites its meta.json every few seconds, so edit it after closing.
    """
    meta_path = _session_dir(path) / META_FILE
    current = _read_meta(meta_path)
    known = {f.name for f in fields(SessionMeta)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise TypeError(f"update_meta: unknown field(s) {', '.join(unknown)}")
    for key in ("schema_version", "session_id", "driver"):
        if key in changes and changes[key] != getattr(current, key):
            raise ValueError(f"update_meta: {key} of {meta_path} cannot be changed")
    d = current.to_dict()
    d.update(changes)
    new = SessionMeta.from_dict(d, meta_path)
    _atomic_write_json(meta_path, new.to_dict())
    return new


# ----------------------------------------------------------------------------- writer


def _json_object(name: str, value: Mapping[str, Any] | None) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise TypeError(f"{name} must be a dict, got {type(value).__name__}")
    try:
        # A round trip both checks that meta.json can hold it and detaches it from the caller.
        return json.loads(json.dumps(dict(value), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be JSON-serializable (finite numbers only): {e}") from None


class SessionWriter:
    """Records one session. Use as a context manager, or call `close()` / `discard()`.

    Leaving the `with` block normally closes the session as complete; an exception closes it
    as incomplete (keeping every row written) and propagates. Not thread-safe: call it from
    the one loop that steps the world.
    """

    def __init__(
        self,
        sessions_dir: Path | str,
        driver: str,
        track: str,
        source: str,
        control_hz: float,
        camera: dict[str, Any] | None = None,
        vehicle: dict[str, Any] | None = None,
        extra: dict[str, Any] | None = None,
        session_id: str | None = None,
        policy_columns: bool = False,
        jpeg_quality: int = JPEG_QUALITY,
    ) -> None:
        self.driver = validate_driver_name(driver)
        if source not in SOURCES:
            raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
        self.source = source
        track = os.fspath(track)
        if not isinstance(track, str) or not track:
            raise ValueError(f"track must be a non-empty name or path, got {track!r}")
        self.track = track
        control_hz = float(control_hz)
        if not math.isfinite(control_hz) or control_hz <= 0:
            raise ValueError(f"control_hz must be a positive number, got {control_hz!r}")
        self.control_hz = control_hz
        if not _is_int(jpeg_quality) or not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be an integer in 1..100, got {jpeg_quality!r}")
        self._jpeg_quality = int(jpeg_quality)
        self._camera = _json_object("camera", camera)
        self._vehicle = _json_object("vehicle", vehicle)
        self._extra = _json_object("extra", extra)
        self.columns: tuple[str, ...] = TELEMETRY_COLUMNS + (
            POLICY_COLUMNS if policy_columns else ()
        )
        self._row_columns = [c for c in self.columns if c not in _WRITER_COLUMNS]
        self._numeric = [c for c in self._row_columns if c not in _TEXT_COLUMNS]
        self._accepted = frozenset(self._row_columns)
        self._cell_formats = [(c, _FORMATS.get(c, _DEFAULT_FORMAT)) for c in self.columns]

        self._sync_every = max(1, math.floor(control_hz))
        self._meta_every = max(1, round(META_INTERVAL_S * control_hz))
        self.frame_count = 0
        self._synced = 0
        self._meta_frames = 0
        self._images = 0
        self._t_first: float | None = None
        self._t_last: float | None = None
        self._closed = False
        self._discarded = False
        self._final_complete: bool | None = None
        self.created_utc = datetime.now(UTC).isoformat(timespec="milliseconds")

        driver_dir = Path(sessions_dir) / self.driver
        if session_id is None:
            session_id = new_id_dir(driver_dir).name
        else:
            validate_session_id(session_id)
            driver_dir.mkdir(parents=True, exist_ok=True)
            try:
                (driver_dir / session_id).mkdir()
            except FileExistsError:
                raise FileExistsError(
                    f"session {driver_dir / session_id} already exists; pick another id"
                ) from None
        self.session_id = session_id
        self.path = driver_dir / session_id
        try:
            (self.path / FRAMES_DIR).mkdir()
            # Open for the writer's lifetime; close() and discard() close it.
            self._csv = open(self.path / TELEMETRY_FILE, "w", encoding="utf-8", newline="")  # noqa: SIM115
            self._csv.write(",".join(self.columns) + "\n")
            self._sync()
            # meta.json last: a folder with meta.json always has a telemetry header too.
            self._write_meta(complete=False)
            fsync_dir(driver_dir)
        except BaseException:
            self._closed = True
            if hasattr(self, "_csv"):
                self._csv.close()
            shutil.rmtree(self.path, ignore_errors=True)
            raise

    # The number of rows that are on disk and fsync'ed (what survives a crash).
    @property
    def synced_frame_count(self) -> int:
        return self._synced

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def meta(self) -> SessionMeta:
        """The metadata as written now (complete=False while recording)."""
        if self._final_complete is None:
            return self._meta(complete=False)
        return self._meta(complete=self._final_complete, final=True)

    def append(
        self, row: Mapping[str, float | int | str | bool], image: np.ndarray | None = None
    ) -> None:
        """Record one control step.

        `row` holds every telemetry column except frame and image (the writer numbers frames
        from 0 and names the image); `source` defaults to the session's source. `image` is an
        RGB uint8 (H, W, 3) array or None for a telemetry-only step.
        """
        if self._closed:
            raise ValueError(f"session {self.path} is closed")
        cells = self._format_row(row)
        frame = self.frame_count
        rel = ""
        if image is not None:
            rel = f"{FRAMES_DIR}/{frame:06d}.jpg"
            # The image goes to disk before the row that names it, so no row points at nothing.
            (self.path / rel).write_bytes(self._encode(image))
            self._images += 1
        cells["frame"] = str(frame)
        cells["image"] = rel
        self._csv.write(",".join([cells[c] for c in self.columns]) + "\n")
        self.frame_count = frame + 1
        t = float(row["t_s"])
        if self._t_first is None:
            self._t_first = t
        self._t_last = t
        if self.frame_count - self._synced >= self._sync_every:
            self._sync()
            if self.frame_count - self._meta_frames >= self._meta_every:
                self._write_meta(complete=False)

    def close(self, complete: bool = True) -> Path:
        """Finish the session and return its folder. Calling it again does nothing."""
        if self._discarded:
            raise ValueError(f"session {self.path} was discarded")
        if self._closed:
            return self.path
        self._closed = True
        try:
            self._sync()
        finally:
            self._csv.close()
        self._final_complete = complete
        self._write_meta(complete=complete, final=True)
        return self.path

    def discard(self) -> None:
        """Delete the session folder (also after `close()`): the GUI's "Discard take"."""
        if not self._closed:
            self._closed = True
            # The folder is about to go, so a failed flush is irrelevant.
            with contextlib.suppress(OSError):
                self._csv.close()
        self._discarded = True
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.close(complete=True)
            return
        try:
            self.close(complete=False)
        except Exception as e:
            # The original exception matters more than a failure to finish the files (a full
            # disk fails both): one line, not a second traceback.
            log.warning("could not close session %s after an error: %s", self.path, e)

    def __repr__(self) -> str:
        state = "discarded" if self._discarded else "closed" if self._closed else "open"
        return f"SessionWriter({str(self.path)!r}, frames={self.frame_count}, {state})"

    # -- internals

    def _format_row(self, row: Mapping[str, Any]) -> dict[str, str]:
        unknown = sorted(str(k) for k in row if k not in self._accepted)
        if unknown:
            hint = " (the writer fills frame and image)" if _WRITER_COLUMNS & set(unknown) else ""
            raise ValueError(f"unknown telemetry column(s) {', '.join(unknown)}{hint}")
        missing = [c for c in self._numeric if c not in row]
        if missing:
            raise ValueError(f"telemetry row is missing column(s) {', '.join(missing)}")
        cells: dict[str, str] = {}
        for c, fmt in self._cell_formats:
            if c in _WRITER_COLUMNS:
                continue
            if c == "source":
                src = row.get("source", self.source)
                if src not in SOURCES:
                    raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {src!r}")
                cells[c] = src
                continue
            v = row[c]
            if isinstance(v, str | bytes) or v is None:
                raise TypeError(f"telemetry column {c} must be a number, got {v!r}")
            try:
                cells[c] = fmt % float(v)
            except (TypeError, ValueError):
                raise TypeError(f"telemetry column {c} must be a number, got {v!r}") from None
        if not math.isfinite(float(row["t_s"])):
            raise ValueError(f"t_s must be finite, got {row['t_s']!r}")
        return cells

    def _encode(self, image: np.ndarray) -> bytes:
        if (
            not isinstance(image, np.ndarray)
            or image.dtype != np.uint8
            or image.ndim != 3
            or image.shape[2] != 3
        ):
            desc = (
                f"{image.dtype} {image.shape}"
                if isinstance(image, np.ndarray)
                else type(image).__name__
            )
            raise ValueError(f"image must be an RGB uint8 (H, W, 3) array, got {desc}")
        return encode_jpeg(image, self._jpeg_quality)

    def _sync(self) -> None:
        self._csv.flush()
        os.fsync(self._csv.fileno())
        self._synced = self.frame_count

    def _meta(self, complete: bool, final: bool = False) -> SessionMeta:
        if self._t_first is None or self._t_last is None:
            duration = 0.0
        else:
            duration = max(0.0, self._t_last - self._t_first + 1.0 / self.control_hz)
        return SessionMeta(
            session_id=self.session_id,
            driver=self.driver,
            track=self.track,
            source=self.source,
            control_hz=self.control_hz,
            camera=copy.deepcopy(self._camera),
            vehicle=copy.deepcopy(self._vehicle),
            app_version=__version__,
            created_utc=self.created_utc,
            # Never claim rows that a crash could still take away.
            frame_count=self._synced,
            duration_s=round(duration, 6),
            complete=complete,
            # While recording, "no images yet" is not yet a property of the session.
            telemetry_only=final and self._images == 0,
            extra=copy.deepcopy(self._extra),
        )

    def _write_meta(self, complete: bool, final: bool = False) -> None:
        meta = self._meta(complete, final).to_dict()
        # Cleaning marks made while recording (app or `ndst-app exclude`) must survive.
        try:
            on_disk = json.loads((self.path / META_FILE).read_text(encoding="utf-8"))
            for key in ("excluded", "excluded_all"):
                if key in on_disk:
                    meta[key] = on_disk[key]
        except (OSError, ValueError):
            pass
        _atomic_write_json(self.path / META_FILE, meta)
        self._meta_frames = self._synced


# ----------------------------------------------------------------------------- reader


def _header_problem(header: list[str]) -> str | None:
    base, full = list(TELEMETRY_COLUMNS), list(TELEMETRY_COLUMNS + POLICY_COLUMNS)
    if header in (base, full):
        return None
    known = set(full)
    unknown = [c for c in header if c not in known]
    if unknown:
        return f"unknown column {unknown[0]!r} in the header"
    expected = full if any(c in POLICY_COLUMNS for c in header) else base
    missing = [c for c in expected if c not in header]
    if missing:
        return f"missing column {missing[0]!r} in the header"
    for i, (got, want) in enumerate(zip(header, expected, strict=False)):
        if got != want:
            return f"header column {i + 1} is {got!r}, expected {want!r}"
    return f"header has {len(header)} columns, expected {len(expected)}"


def _jpeg_ok(path: Path) -> bool:
    # JPEG start and end markers: cv2 happily decodes a truncated file into a grey tail.
    try:
        with open(path, "rb") as f:
            head = f.read(2)
            f.seek(0, os.SEEK_END)
            if f.tell() < 4:
                return False
            f.seek(-2, os.SEEK_END)
            tail = f.read(2)
    except OSError:
        return False
    return head == b"\xff\xd8" and tail == b"\xff\xd9"


_FRAME_PREFIX = FRAMES_DIR + "/"


def _frame_name(rel: str) -> str | None:
    """The file name if `rel` is exactly `frames/<name>` (the only form the writer produces),
    else None. Anything else (absolute, `..`, a subfolder) could point outside the session."""
    name = rel[len(_FRAME_PREFIX) :] if rel.startswith(_FRAME_PREFIX) else ""
    if not name or name in (".", "..") or "/" in name or "\\" in name:
        return None
    return name


def frame_file(session_dir: Path | str, rel: str, where: str = "") -> Path:
    """The frame file a telemetry row names, or SessionError saying why it cannot be read.

    The one safe way from a row's `image` cell to bytes: the file must sit directly in the
    session's frames folder, and neither it nor that folder may be a symlink (a link to
    /etc/passwd would otherwise be copied into an export). `where` prefixes the message,
    e.g. "telemetry.csv: row 12".
    """
    prefix = f"{where}: " if where else ""
    name = _frame_name(rel)
    if name is None:
        raise SessionError(f"{prefix}image {rel!r} is not a file in the session's frames folder")
    frames = Path(session_dir) / FRAMES_DIR
    _check_not_link(frames, prefix, stat.S_ISDIR)
    return _check_not_link(frames / name, prefix, stat.S_ISREG)


def _check_not_link(p: Path, prefix: str, kind_ok: Any) -> Path:
    try:
        mode = os.lstat(p).st_mode
    except FileNotFoundError:
        raise SessionError(f"{prefix}{p} is missing") from None
    except OSError as e:
        raise SessionError(f"{prefix}{p} cannot be read ({e.strerror})") from None
    if stat.S_ISLNK(mode):
        raise SessionError(f"{prefix}{p} is a symlink: frames are only read from inside a session")
    if not kind_ok(mode):
        raise SessionError(
            f"{prefix}{p} is not a regular {'folder' if p.name == FRAMES_DIR else 'file'}"
        )
    return p


@dataclass(frozen=True)
class _FrameListing:
    """One directory read of the frames folder, so that every row's frame can be checked
    without opening a file."""

    regular: frozenset[str]  # regular files: safe to read
    present: frozenset[str]  # every entry, symlinks included
    linked_folder: bool  # the frames folder itself is a symlink: nothing in it is safe

    def debris(self, rel: str) -> bool:
        """Whether a row's frame is simply absent, as a crash leaves the newest ones; a
        symlink or a path outside frames/ is damage instead."""
        name = _frame_name(rel)
        return not self.linked_folder and name is not None and name not in self.present


def _listed_frames(session_dir: Path) -> _FrameListing:
    frames = session_dir / FRAMES_DIR
    if frames.is_symlink():
        return _FrameListing(frozenset(), frozenset(), True)
    try:
        with os.scandir(frames) as it:
            entries = [(e.name, e.is_file(follow_symlinks=False)) for e in it]
    except OSError:
        entries = []
    regular = frozenset(name for name, is_file in entries if is_file)
    return _FrameListing(regular, frozenset(name for name, _ in entries), False)


def _unusable_frames(images: np.ndarray, listing: _FrameListing) -> np.ndarray:
    """Rows whose image cell names a frame that is missing, a symlink or outside frames/."""
    # Listed names are directory entries (no "/", never "." or ".."), so a plain prefix test
    # is as strict as _frame_name and fast enough for 100k rows.
    good = {_FRAME_PREFIX + name for name in listing.regular}
    bad = [i for i, rel in enumerate(images.tolist()) if rel and rel not in good]
    return np.asarray(bad, dtype=np.int64)


def _bad_frames_message(path: Path, bad: np.ndarray, images: np.ndarray) -> str:
    return (
        f"{path}: {bad.size} frame(s) are missing, symlinks or outside {FRAMES_DIR}/ "
        f"({_describe_rows(bad)}, first {str(images[bad[0]])!r})"
    )


# What a recorder can write: commands within their travel, finite measurements of a car on a
# road of at most some km, and a clock that only moves forward.
_COMMAND_RANGES = {"steering": (-1.0, 1.0), "throttle": (0.0, 1.0), "brake": (0.0, 1.0)}
_MAX_ABS_VALUE = 1e7  # m, m/s, rad: anything larger is not a measurement
_MAX_SPEED_MPS = 150.0
_ALWAYS_KNOWN = frozenset({"t_s", "steering", "throttle", "brake", "speed_mps", "target_speed_mps"})


def _value_damage(csv_path: Path, data: dict[str, np.ndarray]) -> list[str]:
    """One line per kind of impossible value in the telemetry columns (policy columns may be
    NaN by design: a PB switched off has no output)."""
    out: list[str] = []
    for name in TELEMETRY_COLUMNS:
        if name in _TEXT_COLUMNS or name == "frame" or name not in data:
            continue
        v = data[name]
        # NaN is "not known" where an import could not derive a value (a station without a
        # track); the clock, the speeds and the commands are always known.
        unknown_ok = name not in _ALWAYS_KNOWN
        bad = np.flatnonzero(
            (np.isnan(v) & (not unknown_ok)) | np.isinf(v) | (np.abs(v) > _MAX_ABS_VALUE)
        )
        lo, hi = _COMMAND_RANGES.get(name, (None, None))
        if lo is not None:
            bad = np.union1d(bad, np.flatnonzero((v < lo - 1e-6) | (v > hi + 1e-6)))
        elif name == "speed_mps" or name == "target_speed_mps":
            bad = np.union1d(bad, np.flatnonzero((v < 0) | (v > _MAX_SPEED_MPS)))
        if bad.size:
            out.append(
                f"{csv_path}: column {name} has impossible values ({_describe_rows(bad)}, "
                f"first {v[bad[0]]!r})"
            )
    t = data.get("t_s")
    if t is not None and len(t) > 1:
        back = np.flatnonzero(~(np.diff(t) > 0)) + 1
        if back.size:
            out.append(
                f"{csv_path}: column t_s does not increase ({_describe_rows(back)}, "
                f"first {t[back[0] - 1]!r} then {t[back[0]]!r})"
            )
    return out


def _describe_rows(rows: np.ndarray) -> str:
    """'rows 100-199' / 'rows 3, 7-9 and 2 more ranges': short even for 100k rows."""
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    runs = [(int(r[0]), int(r[-1])) for r in np.split(rows, breaks)]
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:3])
    more = f" and {len(runs) - 3} more range(s)" if len(runs) > 3 else ""
    return f"row{'s' if rows.size > 1 else ''} {text}{more}"


class Session:
    """A recorded session, read into memory (numeric columns as float64 arrays).

    Reading tolerates what a crash leaves behind: a truncated last line, trailing rows whose
    image is missing or unreadable, a meta.json whose frame_count lags. Such rows are
    dropped, `meta.complete` is False, `meta.frame_count` and `meta.duration_s` describe the
    rows actually read, and `warnings` says what was dropped. Damage anywhere else raises
    SessionError naming the file, line and column.
    """

    def __init__(
        self,
        path: Path,
        meta: SessionMeta,
        columns: tuple[str, ...],
        data: dict[str, np.ndarray],
        warnings: tuple[str, ...] = (),
    ) -> None:
        self.path = path
        self.meta = meta
        self._columns = columns
        self._data = data
        self.warnings = warnings
        # Rows whose image cell names a frame that cannot be read safely (see frame_file).
        self.bad_frames: np.ndarray = np.zeros(0, dtype=np.int64)
        # What is wrong with the rows (bad frames, impossible values), one line each; such a
        # session is never complete and never trains a model.
        self.damage: tuple[str, ...] = ()
        self.impossible_values: tuple[str, ...] = ()  # the damage in the numbers alone

    @classmethod
    def open(cls, path: Path | str) -> Session:
        """Read the session folder `path` (or its meta.json)."""
        path = _session_dir(path)
        try:
            return cls._read(path)
        except (ArithmeticError, RecursionError, MemoryError) as e:
            # Hostile values the checks did not foresee still end as one line naming the folder.
            raise SessionError(f"{path}: cannot be read ({type(e).__name__}: {e})") from None

    @classmethod
    def _read(cls, path: Path) -> Session:
        meta = _read_meta(path / META_FILE)
        csv_path = path / TELEMETRY_FILE
        notes: list[str] = []
        try:
            raw = csv_path.read_bytes()
        except FileNotFoundError:
            if meta.complete:
                raise SessionError(f"{csv_path}: missing") from None
            raw = b""
        except OSError as e:
            raise SessionError(f"{csv_path}: cannot be read ({e})") from None

        body_bytes, newline, tail = raw.rpartition(b"\n")
        if tail.strip(b"\r\x00 "):
            notes.append(f"{csv_path}: dropped a truncated last line")
        if not newline:
            # Not even a complete header: only a recorder killed in its first instant does that.
            if meta.complete:
                raise SessionError(f"{csv_path}: no complete header line")
            notes.append(f"{csv_path}: no complete header line; read as 0 rows")
            data = _empty_columns(TELEMETRY_COLUMNS)
            return cls._finish(path, meta, TELEMETRY_COLUMNS, data, notes, dropped=True)

        # Invalid bytes only show up in crash garbage; they must fail as a row, not as a file.
        text = body_bytes.decode("utf-8", errors="replace")
        if "\r" in text:
            text = text.replace("\r\n", "\n")
        lines = text.split("\n")
        header = next(csv.reader([lines[0]]), [])
        problem = _header_problem(header)
        if problem is not None:
            raise SessionError(f"{csv_path}: {problem}")
        columns = tuple(header)
        body = lines[1:]
        while body and not body[-1].strip():
            body.pop()  # blank lines at the end are editor noise, not data loss

        dropped = False
        try:
            _check_field_counts(body, columns, csv_path)
            data = _parse_rows(body, columns, csv_path)
        except _BadRow as e:
            if not _damaged_to_end(body, columns, e.index):
                raise SessionError(str(e)) from None
            notes.append(f"dropped {len(body) - e.index} damaged trailing line(s): {e}")
            body = body[: e.index]
            data = _parse_rows(body, columns, csv_path)
            dropped = True

        # A crash can leave the newest rows' images missing; walk back to the first good one.
        images = data["image"]
        listing = _listed_frames(path)
        n = len(body)
        with_image = np.flatnonzero(images != "")
        for i in with_image[::-1]:
            rel = str(images[i])
            if not listing.debris(rel) and (
                _frame_name(rel) not in listing.regular or _jpeg_ok(path / rel)
            ):
                break
            n = int(i)
        if n < len(body):
            notes.append(
                f"{path}: dropped {len(body) - n} trailing row(s) whose image is missing "
                f"or unreadable (from {images[n]})"
            )
            data = {k: v[:n].copy() for k, v in data.items()}
            dropped = True
        # Damage in the middle is not crash debris: keep the rows, but say so and never
        # call the session complete (training takes complete sessions only).
        bad = _unusable_frames(data["image"], listing)
        values = _value_damage(csv_path, data)
        damage = ([_bad_frames_message(path, bad, data["image"])] if bad.size else []) + values
        if damage:
            notes.extend(damage)
            dropped = True
        session = cls._finish(path, meta, columns, data, notes, dropped)
        session.bad_frames = bad
        session.damage = tuple(damage)
        session.impossible_values = tuple(values)
        return session

    @classmethod
    def _finish(
        cls,
        path: Path,
        meta: SessionMeta,
        columns: tuple[str, ...],
        data: dict[str, np.ndarray],
        notes: list[str],
        dropped: bool,
    ) -> Session:
        n = len(data["frame"])
        complete = meta.complete
        if complete and (dropped or n != meta.frame_count):
            notes.append(
                f"{path / META_FILE}: says complete with {meta.frame_count} frames, "
                f"but {n} rows are readable; treated as incomplete"
            )
            complete = False
        if not complete:
            t = data["t_s"]
            duration = float(t[-1] - t[0] + 1.0 / meta.control_hz) if n else 0.0
            meta = dataclasses.replace(
                meta,
                frame_count=n,
                duration_s=max(0.0, round(duration, 6)),
                complete=False,
                telemetry_only=meta.telemetry_only or not bool(np.any(data["image"] != "")),
            )
        for arr in data.values():
            arr.flags.writeable = False  # columns are shared views; callers copy to modify
        for note in notes:
            log.info("%s", note)
        return cls(path, meta, columns, data, tuple(notes))

    def __len__(self) -> int:
        return len(self._data["frame"])

    def __repr__(self) -> str:
        state = "complete" if self.meta.complete else "incomplete"
        return f"Session({str(self.path)!r}, rows={len(self)}, {state})"

    @property
    def columns(self) -> tuple[str, ...]:
        """The CSV columns in file order (TELEMETRY_COLUMNS, then POLICY_COLUMNS if present)."""
        return self._columns

    @property
    def policy_columns(self) -> bool:
        return POLICY_COLUMNS[0] in self._data

    def column(self, name: str) -> np.ndarray:
        """A read-only array: float64 for numeric columns, str for `image` and `source`."""
        try:
            return self._data[name]
        except KeyError:
            raise KeyError(
                f"{self.path / TELEMETRY_FILE} has no column {name!r}; "
                f"columns: {', '.join(self._columns)}"
            ) from None

    def image_path(self, i: int) -> Path | None:
        """The file of row `i`'s image, or None if that row has none; SessionError if that
        file is missing, a symlink or outside the session's frames folder."""
        i = self._index(i)
        rel = str(self._data["image"][i])
        if not rel:
            return None
        return frame_file(self.path, rel, f"{self.path / TELEMETRY_FILE}: row {i}")

    @property
    def frames_problem(self) -> str | None:
        """One line naming the rows whose frame cannot be read safely, or None."""
        if not self.bad_frames.size:
            return None
        return _bad_frames_message(self.path, self.bad_frames, self._data["image"])

    def check_frames(self) -> None:
        """SessionError with `frames_problem`, if any: what an export or a viewer calls
        before it writes anything."""
        problem = self.frames_problem
        if problem is not None:
            raise SessionError(problem)

    def image(self, i: int) -> np.ndarray:
        """Row `i`'s camera image as RGB uint8 (H, W, 3); SessionError if it has none."""
        p = self.image_path(i)
        if p is None:
            frame = int(self._data["frame"][self._index(i)])
            where = self.path / TELEMETRY_FILE
            raise SessionError(f"{where}: row {i} (frame {frame}) has no image")
        try:
            buf = np.fromfile(p, dtype=np.uint8)
        except OSError as e:
            raise SessionError(f"{p}: cannot be read ({e})") from None
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if bgr is None:
            raise SessionError(f"{p}: not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def has_images(self) -> bool:
        """Whether any row has a usable image (False for telemetry-only sessions)."""
        return not self.meta.telemetry_only and bool(np.any(self._data["image"] != ""))

    def training_mask(self) -> np.ndarray:
        """Bool per row: False where `t_s` lies in an excluded range (ends included) or if
        the whole session is excluded. Rows without an image are not masked here."""
        t = self._data["t_s"]
        if self.meta.excluded_all:
            return np.zeros(len(t), dtype=bool)
        mask = np.ones(len(t), dtype=bool)
        for a, b in self.meta.excluded:
            mask &= ~((t >= a) & (t <= b))
        return mask

    def _index(self, i: int) -> int:
        n = len(self)
        i = operator.index(i)
        if not -n <= i < n:
            raise IndexError(f"row {i} out of range for a session of {n} rows")
        return i % n


def _empty_columns(columns: Sequence[str]) -> dict[str, np.ndarray]:
    return {c: np.zeros(0, dtype=str if c in _TEXT_COLUMNS else np.float64) for c in columns}


def _line_problem(line: str, columns: tuple[str, ...]) -> str | None:
    cells = line.split(",")
    if len(cells) != len(columns):
        return f"{len(cells)} fields, expected {len(columns)}"
    for c, v in zip(columns, cells, strict=True):
        if c == "source":
            if v not in SOURCES:
                return f"column source: {v!r} is not one of {', '.join(SOURCES)}"
        elif c not in _TEXT_COLUMNS:
            try:
                float(v)
            except ValueError:
                return f"column {c}: {v!r} is not a number"
    return None


class _BadRow(SessionError):
    def __init__(self, message: str, index: int) -> None:
        super().__init__(message)
        self.index = index


def _damaged_to_end(body: list[str], columns: tuple[str, ...], first_bad: int) -> bool:
    """Whether every row from `first_bad` on is damaged.

    Damaged rows are only forgiven as a contiguous tail (a crash leaves garbage at the end and
    nowhere else); a bad row followed by a good one is corruption.
    """
    return all(_line_problem(line, columns) is not None for line in body[first_bad:])


def _check_field_counts(body: list[str], columns: tuple[str, ...], csv_path: Path) -> None:
    n_commas = len(columns) - 1
    for i, line in enumerate(body):
        if line.count(",") != n_commas:
            raise _BadRow(f"{csv_path}: line {i + 2}: {_line_problem(line, columns)}", i)


def _parse_rows(body: list[str], columns: tuple[str, ...], csv_path: Path) -> dict[str, np.ndarray]:
    if not body:
        return _empty_columns(columns)
    numeric = [j for j, c in enumerate(columns) if c not in _TEXT_COLUMNS]
    textual = [j for j, c in enumerate(columns) if c in _TEXT_COLUMNS]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # np.loadtxt has a C parser: 100k rows take a fraction of a second.
            nums = np.loadtxt(
                body, delimiter=",", usecols=numeric, dtype=np.float64, ndmin=2, comments=None
            )
            texts = np.loadtxt(
                body, delimiter=",", usecols=textual, dtype=str, ndmin=2, comments=None
            )
    except ValueError as e:
        for i, line in enumerate(body):
            problem = _line_problem(line, columns)
            if problem is not None:
                raise _BadRow(f"{csv_path}: line {i + 2}: {problem}", i) from None
        raise SessionError(f"{csv_path}: cannot be parsed ({e})") from None
    data: dict[str, np.ndarray] = {}
    for k, j in enumerate(numeric):
        data[columns[j]] = np.ascontiguousarray(nums[:, k])
    for k, j in enumerate(textual):
        data[columns[j]] = np.ascontiguousarray(texts[:, k])
    bad_source = np.flatnonzero(~np.isin(data["source"], SOURCES))
    if bad_source.size:
        i = int(bad_source[0])
        raise _BadRow(
            f"{csv_path}: line {i + 2}: column source: {data['source'][i]!r} "
            f"is not one of {', '.join(SOURCES)}",
            i,
        )
    return data


# ----------------------------------------------------------------------------- listing


@dataclass(frozen=True)
class BrokenSession:
    """A folder with a meta.json that does not open; `error` says why."""

    path: Path
    error: str


def scan_sessions(
    sessions_dir: Path | str, driver: str | None = None
) -> tuple[list[Session], list[BrokenSession]]:
    """Every session under `sessions_dir` (or one driver's), sorted by driver then id, and
    the folders that have a meta.json but fail to open. Folders without meta.json (e.g. a
    session being created this instant, or stray folders) are skipped silently."""
    root = Path(sessions_dir)
    if driver is not None:
        driver_dirs = [root / validate_driver_name(driver)]
    elif root.is_dir():
        driver_dirs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    else:
        driver_dirs = []
    sessions: list[Session] = []
    broken: list[BrokenSession] = []
    for ddir in driver_dirs:
        if not ddir.is_dir():
            continue
        for sdir in sorted(ddir.iterdir()):
            if sdir.name.startswith(".") or not (sdir / META_FILE).is_file():
                continue
            try:
                sessions.append(Session.open(sdir))
            except (SessionError, OSError) as e:
                broken.append(BrokenSession(sdir, str(e)))
    return sessions, broken


def list_sessions(sessions_dir: Path | str, driver: str | None = None) -> list[Session]:
    """The sessions that open, sorted by driver then id. Broken ones are logged as warnings
    and left out; use `scan_sessions` to get them as a list too."""
    sessions, broken = scan_sessions(sessions_dir, driver)
    for b in broken:
        log.warning("skipping broken session %s: %s", b.path, b.error)
    return sessions


def resolve_session(sessions_dir: Path | str, ref: str) -> Path:
    """The folder of session `ref`: a path to a session folder (or its meta.json),
    "driver/session_id" under `sessions_dir`, or a session id unique under `sessions_dir`."""
    ref = os.fspath(ref)
    root = Path(sessions_dir)
    as_path = _session_dir(ref)
    if (as_path / META_FILE).is_file():
        return as_path
    parts = [p for p in ref.split("/") if p]
    try:
        if len(parts) == 2:
            candidate = root / validate_driver_name(parts[0]) / validate_session_id(parts[1])
            if (candidate / META_FILE).is_file():
                return candidate
        elif len(parts) == 1:
            sid = validate_session_id(parts[0])
            # Valid ids hold no glob metacharacters, so globbing on them is exact.
            matches = sorted(p.parent for p in root.glob(f"*/{sid}/{META_FILE}"))
            if len(matches) == 1:
                return matches[0]
            if len(matches) > 1:
                found = ", ".join(f"{m.parent.name}/{m.name}" for m in matches)
                raise SessionError(
                    f"session id {sid!r} is ambiguous under {root}: {found}; use driver/session_id"
                )
    except InvalidNameError:
        pass  # not a name, so it could only have been a path, which it is not
    raise SessionError(
        f"no session {ref!r}: not a session folder, nor driver/session_id or a session id "
        f"under {root}"
    )
