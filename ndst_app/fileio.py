"""Files that a reader or a crash never sees half-written, and values made strict JSON.

Every file the app replaces in place (meta.json, model cards and weights, metrics.json,
reports) goes through `atomic_write`: written beside the target under a name unique to the
writer, fsync'ed, renamed over the target, and the folder fsync'ed. Only the standard
library: every layer may import it.
"""

from __future__ import annotations

import json
import math
import os
import secrets
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "fsync_dir", "json_safe", "write_json", "write_text"]


def fsync_dir(path: Path) -> None:
    """Make a new or renamed entry of folder `path` survive power loss (best effort)."""
    # Some filesystems refuse to fsync a folder; the rename has still happened.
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


def atomic_write(path: Path | str, write: Callable[[Path], None]) -> Path:
    """Replace `path` by what `write(tmp)` writes to a temporary file beside it."""
    path = Path(path)
    # Unique per writer so the recorder and a GUI edit never share a temporary file.
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        # A full disk names the file the user asked for, not the temporary one.
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def write_text(path: Path | str, text: str) -> Path:
    """Replace `path` by `text` (UTF-8) atomically."""
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def json_safe(x: Any) -> Any:
    """`x` as strict JSON values: numpy scalars and arrays to Python, non-finite floats to
    null, paths to strings, mapping keys to strings."""
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    # numpy arrays and scalars (and tensors) without importing numpy here.
    if hasattr(x, "tolist") and not isinstance(x, str | bytes):
        return json_safe(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(
    path: Path | str,
    obj: Any,
    *,
    indent: int = 2,
    sort_keys: bool = False,
    safe: bool = True,
    ensure_ascii: bool = True,
) -> Path:
    """Replace `path` by `obj` as JSON atomically; `safe` first applies `json_safe` (else a
    NaN or a numpy value raises)."""
    value = json_safe(obj) if safe else obj
    text = (
        json.dumps(
            value, indent=indent, sort_keys=sort_keys, allow_nan=False, ensure_ascii=ensure_ascii
        )
        + "\n"
    )
    return write_text(path, text)
