"""The session writer used while driving.

Crash safety: a session killed while recording loses at most about the last second of rows
and still opens, marked incomplete. That holds because the image of a row is written before
the row, rows are flushed and fsync'ed every `control_hz` rows, `meta.json` is only ever
replaced atomically, and the reader drops a truncated tail instead of failing on it.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import os
import shutil
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from ndst_app import __version__
from ndst_app.data.frames import JPEG_QUALITY, encode_jpeg
from ndst_app.data.ids import new_id_dir
from ndst_app.data.meta import SessionMeta
from ndst_app.data.names import validate_driver_name, validate_session_id
from ndst_app.data.schema import (
    CELL_FORMATS,
    DEFAULT_CELL_FORMAT,
    FRAMES_DIR,
    META_FILE,
    META_INTERVAL_S,
    POLICY_COLUMNS,
    SOURCES,
    TELEMETRY_COLUMNS,
    TELEMETRY_FILE,
    TEXT_COLUMNS,
    WRITER_COLUMNS,
    is_int,
)
from ndst_app.fileio import fsync_dir, write_json

log = logging.getLogger(__name__)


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
        if not is_int(jpeg_quality) or not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be an integer in 1..100, got {jpeg_quality!r}")
        self._jpeg_quality = int(jpeg_quality)
        self._camera = _json_object("camera", camera)
        self._vehicle = _json_object("vehicle", vehicle)
        self._extra = _json_object("extra", extra)
        self.columns: tuple[str, ...] = TELEMETRY_COLUMNS + (
            POLICY_COLUMNS if policy_columns else ()
        )
        self._row_columns = [c for c in self.columns if c not in WRITER_COLUMNS]
        self._numeric = [c for c in self._row_columns if c not in TEXT_COLUMNS]
        self._accepted = frozenset(self._row_columns)
        self._cell_formats = [(c, CELL_FORMATS.get(c, DEFAULT_CELL_FORMAT)) for c in self.columns]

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
            hint = " (the writer fills frame and image)" if WRITER_COLUMNS & set(unknown) else ""
            raise ValueError(f"unknown telemetry column(s) {', '.join(unknown)}{hint}")
        missing = [c for c in self._numeric if c not in row]
        if missing:
            raise ValueError(f"telemetry row is missing column(s) {', '.join(missing)}")
        cells: dict[str, str] = {}
        for c, fmt in self._cell_formats:
            if c in WRITER_COLUMNS:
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
        write_json(self.path / META_FILE, meta, safe=False)
        self._meta_frames = self._synced


# ----------------------------------------------------------------------------- reader
