"""Finding sessions on disk: listing a sessions folder and resolving a session reference."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from ndst_app.data.meta import session_dir
from ndst_app.data.names import InvalidNameError, validate_driver_name, validate_session_id
from ndst_app.data.reader import Session
from ndst_app.data.schema import META_FILE, SessionError

log = logging.getLogger(__name__)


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
    as_path = session_dir(ref)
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
