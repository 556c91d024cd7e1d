"""Inspection and interchange of sessions: Rerun recordings, the NDST authors' CSV, a
LeRobotDataset-style export, and cleaning marks (excluded time ranges or sessions).

Nothing here imports torch, viser or the app: these run from the command line, from tests,
and from the app's worker threads alike. `rerun` is imported only inside `rerun_view`, and
`pyarrow` only inside `lerobot`, so reading the authors' CSV needs neither.
"""

from __future__ import annotations

__all__ = ["EXPORT_FORMATS", "IMPORT_FORMATS", "InteropError", "check_format"]

EXPORT_FORMATS: tuple[str, ...] = ("oscar", "lerobot")
IMPORT_FORMATS: tuple[str, ...] = ("oscar",)


class InteropError(ValueError):
    """A file or option that cannot be converted; the message is one line naming the cause."""


def check_format(fmt: str, allowed: tuple[str, ...], verb: str) -> str:
    """`fmt` normalised to lower case, or InteropError naming the formats `verb` knows."""
    name = fmt.strip().lower()
    if name not in allowed:
        raise InteropError(f"unknown {verb} format {fmt!r}: use {' or '.join(allowed)}")
    return name
