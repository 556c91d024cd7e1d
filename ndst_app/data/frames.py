"""Camera frames of a session: JPEG encoding, and the safe way from a row's `image` cell to
a file inside the session's frames folder."""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ndst_app.data.schema import FRAMES_DIR, SessionError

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


def jpeg_ok(path: Path) -> bool:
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


FRAME_PREFIX = FRAMES_DIR + "/"


def frame_name(rel: str) -> str | None:
    """The file name if `rel` is exactly `frames/<name>` (the only form the writer produces),
    else None. Anything else (absolute, `..`, a subfolder) could point outside the session."""
    name = rel[len(FRAME_PREFIX) :] if rel.startswith(FRAME_PREFIX) else ""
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
    name = frame_name(rel)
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
class FrameListing:
    """One directory read of the frames folder, so that every row's frame can be checked
    without opening a file."""

    regular: frozenset[str]  # regular files: safe to read
    present: frozenset[str]  # every entry, symlinks included
    linked_folder: bool  # the frames folder itself is a symlink: nothing in it is safe

    def debris(self, rel: str) -> bool:
        """Whether a row's frame is simply absent, as a crash leaves the newest ones; a
        symlink or a path outside frames/ is damage instead."""
        name = frame_name(rel)
        return not self.linked_folder and name is not None and name not in self.present


def listed_frames(session_dir: Path) -> FrameListing:
    frames = session_dir / FRAMES_DIR
    if frames.is_symlink():
        return FrameListing(frozenset(), frozenset(), True)
    try:
        with os.scandir(frames) as it:
            entries = [(e.name, e.is_file(follow_symlinks=False)) for e in it]
    except OSError:
        entries = []
    regular = frozenset(name for name, is_file in entries if is_file)
    return FrameListing(regular, frozenset(name for name, _ in entries), False)


def unusable_frames(images: np.ndarray, listing: FrameListing) -> np.ndarray:
    """Rows whose image cell names a frame that is missing, a symlink or outside frames/."""
    # Listed names are directory entries (no "/", never "." or ".."), so a plain prefix test
    # is as strict as frame_name and fast enough for 100k rows.
    good = {FRAME_PREFIX + name for name in listing.regular}
    bad = [i for i, rel in enumerate(images.tolist()) if rel and rel not in good]
    return np.asarray(bad, dtype=np.int64)


def bad_frames_message(path: Path, bad: np.ndarray, images: np.ndarray) -> str:
    return (
        f"{path}: {bad.size} frame(s) are missing, symlinks or outside {FRAMES_DIR}/ "
        f"({describe_rows(bad)}, first {str(images[bad[0]])!r})"
    )


def describe_rows(rows: np.ndarray) -> str:
    """'rows 100-199' / 'rows 3, 7-9 and 2 more ranges': short even for 100k rows."""
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    runs = [(int(r[0]), int(r[-1])) for r in np.split(rows, breaks)]
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:3])
    more = f" and {len(runs) - 3} more range(s)" if len(runs) > 3 else ""
    return f"row{'s' if rows.size > 1 else ''} {text}{more}"
