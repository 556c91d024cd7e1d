"""Cleaning marks: leave a time range or a whole session out of training without deleting it.

The marks live in the session's meta.json (`excluded`: [{"from_s", "to_s"}], ends included,
and `excluded_all`), so they travel with the session and every reader sees them:
`Session.training_mask()` drops the rows, `personalize` skips excluded sessions and reports
the rows it left out, and the LeRobot export splits episodes at excluded ranges. The
functions here are what the CLI's `exclude` and the app's session list call.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ndst_app.data.session import TELEMETRY_FILE, Session, update_meta
from ndst_app.interop import InteropError

__all__ = [
    "ExclusionState",
    "clear_exclusions",
    "exclude_range",
    "exclude_session",
    "exclusion_state",
    "include_range",
    "merge_ranges",
]

# A session whose rows changed this recently may still be recording; its writer rewrites
# meta.json every few seconds from its own state and would silently undo an edit.
_RECORDING_QUIET_S = 5.0

Range = tuple[float, float]


@dataclass(frozen=True)
class ExclusionState:
    """A session's cleaning marks and what they leave out."""

    label: str  # driver/session_id
    ranges: tuple[Range, ...]
    excluded_all: bool
    rows: int
    rows_left_out: int
    span_s: Range  # first and last t_s

    def describe(self) -> str:
        if self.excluded_all:
            return f"{self.label}: whole session excluded from training ({self.rows} rows)"
        if not self.ranges:
            return f"{self.label}: no exclusions ({self.rows} rows used for training)"
        spans = ", ".join(f"{a:g}-{b:g} s" for a, b in self.ranges)
        return (
            f"{self.label}: excluded {spans}; {self.rows_left_out} of {self.rows} rows left out "
            "of training"
        )


def merge_ranges(ranges: list[Range] | tuple[Range, ...]) -> tuple[Range, ...]:
    """Sorted, with overlapping or touching ranges joined."""
    out: list[list[float]] = []
    for a, b in sorted((float(a), float(b)) for a, b in ranges):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return tuple((a, b) for a, b in out)


def _subtract(ranges: tuple[Range, ...], a: float, b: float) -> tuple[Range, ...]:
    out: list[Range] = []
    for lo, hi in ranges:
        if hi < a or lo > b:
            out.append((lo, hi))
            continue
        if lo < a:
            out.append((lo, a))
        if hi > b:
            out.append((b, hi))
    return tuple(out)


def exclusion_state(session: Session) -> ExclusionState:
    t = session.column("t_s")
    span = (float(t[0]), float(t[-1])) if len(t) else (0.0, 0.0)
    mask = session.training_mask()
    m = session.meta
    return ExclusionState(
        label=f"{m.driver}/{m.session_id}",
        ranges=m.excluded,
        excluded_all=m.excluded_all,
        rows=len(session),
        rows_left_out=int(len(mask) - mask.sum()),
        span_s=span,
    )


def _open_for_edit(path: Path | str) -> Session:
    session = Session.open(path)
    if not session.meta.complete:
        csv = session.path / TELEMETRY_FILE
        try:
            age = time.time() - csv.stat().st_mtime
        except OSError:
            age = math.inf
        if age < _RECORDING_QUIET_S:
            raise InteropError(
                f"{session.path} is still being recorded: mark it after the recording stops"
            )
    return session


def _check_range(from_s: float, to_s: float) -> None:
    if not (math.isfinite(from_s) and math.isfinite(to_s)):
        raise InteropError(f"--from and --to must be finite numbers, got {from_s} and {to_s}")
    if from_s >= to_s:
        raise InteropError(f"--from {from_s:g} must be before --to {to_s:g}")


def _write(session: Session, **changes: object) -> ExclusionState:
    update_meta(session.path, **changes)
    # Read back rather than recompute: the mask is Session.training_mask()'s, the one truth.
    return exclusion_state(Session.open(session.path))


def exclude_range(path: Path | str, from_s: float, to_s: float) -> ExclusionState:
    """Leave the rows with from_s <= t_s <= to_s out of training (merged with earlier marks)."""
    _check_range(from_s, to_s)
    session = _open_for_edit(path)
    t = session.column("t_s")
    if not np.any((t >= from_s) & (t <= to_s)):
        span = f"{t[0]:g}-{t[-1]:g} s" if len(t) else "no rows"
        raise InteropError(
            f"{from_s:g}-{to_s:g} s matches no row of {session.path.name} (its t_s spans {span})"
        )
    ranges = merge_ranges([*session.meta.excluded, (from_s, to_s)])
    return _write(session, excluded=[list(r) for r in ranges])


def include_range(path: Path | str, from_s: float, to_s: float) -> ExclusionState:
    """Take from_s..to_s back out of the excluded ranges (the rest of each range stays)."""
    _check_range(from_s, to_s)
    session = _open_for_edit(path)
    ranges = _subtract(session.meta.excluded, from_s, to_s)
    return _write(session, excluded=[list(r) for r in ranges])


def exclude_session(path: Path | str, excluded: bool = True) -> ExclusionState:
    """Mark (or unmark) the whole session as excluded from training; its ranges stay."""
    return _write(_open_for_edit(path), excluded_all=bool(excluded))


def clear_exclusions(path: Path | str) -> ExclusionState:
    """Remove every mark: the session is used for training in full again."""
    return _write(_open_for_edit(path), excluded=[], excluded_all=False)
