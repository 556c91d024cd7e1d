"""Output folders of exports and reports: never clobber, publish only when complete.

An `--out` folder that already holds files is refused (the command would mix its files with
the user's, or overwrite them); a new folder is built under a hidden temporary name beside
it and renamed into place when the last file is written, so a failed or interrupted run
leaves no half folder that looks like a result.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path

from ndst_app.fileio import fsync_dir

__all__ = [
    "OutputError",
    "check_new_out",
    "check_new_out_file",
    "publishing",
    "publishing_file",
]


class OutputError(ValueError):
    """An `--out` that cannot be written as asked; the message is one line naming it."""


def check_new_out(out: Path, flag: str = "--out") -> None:
    """OutputError unless `out` is absent or an empty folder."""
    if not out.exists() and not out.is_symlink():
        return
    if out.is_symlink() or not out.is_dir():
        raise OutputError(f"{out} already exists and is not a folder: pick a new {flag}")
    try:
        occupied = any(out.iterdir())
    except OSError as e:
        raise OutputError(f"{out} cannot be read ({e.strerror}): pick a new {flag}") from None
    if occupied:
        raise OutputError(
            f"{out} already exists and is not an empty folder (it holds files this command did "
            f"not write): pick a new {flag} or empty it"
        )


def check_new_out_file(path: Path, flag: str) -> None:
    """OutputError if `path` exists: a file named on the command line is not overwritten."""
    if path.exists() or path.is_symlink():
        raise OutputError(f"{path} already exists: pick a new {flag} or remove it")


def _cannot(action: str, path: Path, e: OSError, flag: str) -> OutputError:
    return OutputError(f"cannot {action} {path} ({e.strerror or e}): pick another {flag}")


@contextlib.contextmanager
def publishing(out: Path, flag: str = "--out") -> Iterator[Path]:
    """Yield a temporary folder beside `out`; on success rename it to `out`, on any error
    (Ctrl-C included) delete it. `out` must be absent or empty (checked here too)."""
    out = Path(out)
    check_new_out(out, flag)
    tmp = out.absolute().parent / f".{out.name}.partial-{_unique()}"
    with _staged(tmp, out, flag, folder=True) as staged:
        yield staged


@contextlib.contextmanager
def publishing_file(path: Path, flag: str) -> Iterator[Path]:
    """Yield a temporary file name beside `path` (same suffix); on success rename it to
    `path`, on any error delete it. `path` must not exist (checked here too)."""
    path = Path(path)
    check_new_out_file(path, flag)
    tmp = path.absolute().parent / f".{path.stem}.partial-{_unique()}{path.suffix}"
    with _staged(tmp, path, flag, folder=False) as staged:
        yield staged


def _unique() -> str:
    return f"{os.getpid()}-{secrets.token_hex(4)}"


@contextlib.contextmanager
def _staged(tmp: Path, target: Path, flag: str, folder: bool) -> Iterator[Path]:
    """`tmp` (a folder, or a file name) while the caller writes, renamed to `target` after."""

    def remove() -> None:
        if folder:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)

    try:
        tmp.parent.mkdir(parents=True, exist_ok=True)
        if folder:
            tmp.mkdir()
    except OSError as e:
        raise _cannot("create", target if folder else tmp.parent, e, flag) from None
    try:
        yield tmp
        _publish(tmp, target, flag)
    except OSError as e:
        # Disk full, a read-only place: one line, and nothing half-written left behind.
        remove()
        raise _cannot("write", target, e, flag) from None
    except BaseException:
        remove()
        raise


def _publish(tmp: Path, out: Path, flag: str) -> None:
    # rename() replaces an empty folder atomically and fails on one that filled up meanwhile
    # (a file created meanwhile under the same name is replaced: the race is not worth a lock).
    try:
        os.replace(tmp, out)
    except OSError as e:
        raise _cannot("publish", out, e, flag) from None
    fsync_dir(out.absolute().parent)
