"""Recorded driving sessions on disk: one import for the writer used while driving and the
reader used by training, analysis and the GUI.

The format is a user-facing contract (docs/formats.md describes it); the modules behind this
one are its only writer and reader: `schema` (file and column names), `meta` (meta.json),
`frames` (JPEG frames), `ids`, `writer`, `reader` and `catalog` (listing, resolving).

Only the standard library, numpy and cv2: this layer must stay importable without torch,
viser or pybullet.
"""

from __future__ import annotations

from ndst_app.data.catalog import BrokenSession, list_sessions, resolve_session, scan_sessions
from ndst_app.data.frames import JPEG_QUALITY, as_stored, encode_jpeg, frame_file
from ndst_app.data.ids import new_id_dir, new_session_id
from ndst_app.data.meta import SessionMeta, update_meta
from ndst_app.data.reader import Session
from ndst_app.data.schema import (
    FRAMES_DIR,
    META_FILE,
    POLICY_COLUMNS,
    SCHEMA_VERSION,
    SOURCES,
    TELEMETRY_COLUMNS,
    TELEMETRY_FILE,
    SessionError,
)
from ndst_app.data.writer import SessionWriter
from ndst_app.fileio import fsync_dir

__all__ = [
    "FRAMES_DIR",
    "JPEG_QUALITY",
    "META_FILE",
    "POLICY_COLUMNS",
    "SCHEMA_VERSION",
    "SOURCES",
    "TELEMETRY_COLUMNS",
    "TELEMETRY_FILE",
    "BrokenSession",
    "Session",
    "SessionError",
    "SessionMeta",
    "SessionWriter",
    "as_stored",
    "encode_jpeg",
    "frame_file",
    "fsync_dir",
    "list_sessions",
    "new_id_dir",
    "new_session_id",
    "resolve_session",
    "scan_sessions",
    "update_meta",
]
