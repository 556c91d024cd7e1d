"""`meta.json`: the session metadata, validated on read and replaced atomically on change."""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from datetime import datetime
from pathlib import Path
from typing import Any

from ndst_app import __version__
from ndst_app.data.names import InvalidNameError, validate_driver_name, validate_session_id
from ndst_app.data.schema import (
    MAX_CONTROL_HZ,
    META_FILE,
    SCHEMA_VERSION,
    SOURCES,
    SessionError,
    is_int,
)
from ndst_app.fileio import write_json
from ndst_app.jsonvalues import finite_number, short_repr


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
        # repr: a key may hold a newline or be a page long, and the error is one short line.
        unknown = sorted(short_repr(str(k)) for k in d if k not in known)
        if unknown:
            raise fail(f"unknown key(s) {', '.join(unknown)}")
        optional = {"excluded", "excluded_all", "extra"}
        missing = [k for k in META_KEY_ORDER if k not in d and k not in optional]
        if missing:
            raise fail(f"missing key(s) {', '.join(missing)}")

        version = d["schema_version"]
        if not is_int(version):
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
        if not is_int(frame_count) or frame_count < 0:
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


META_KEY_ORDER = (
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


def read_meta(meta_path: Path) -> SessionMeta:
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


def session_dir(path: Path | str) -> Path:
    p = Path(path)
    return p.parent if p.name == META_FILE else p


def update_meta(path: Path | str, **changes: Any) -> SessionMeta:
    """Change fields of a session's `meta.json` atomically and return the new metadata.

    `path` is the session folder (or its meta.json). Used for exclusions, e.g.
    `update_meta(p, excluded=[(12.0, 15.5)])` or `update_meta(p, excluded_all=True)`.
    The identity fields (schema_version, session_id, driver) cannot change. A session that is
    still being recorded rewrites its meta.json every few seconds, so edit it after closing.
    """
    meta_path = session_dir(path) / META_FILE
    current = read_meta(meta_path)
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
    write_json(meta_path, new.to_dict(), safe=False)
    return new


# ----------------------------------------------------------------------------- writer
