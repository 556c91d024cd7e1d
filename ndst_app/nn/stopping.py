"""Stopping a long run between two pieces of work: decoding frames, caching features, training.

A stop event (threading.Event or multiprocessing.Event) is polled per batch, so a Cancel in the
app is acted on within one batch in every stage, not when the stage ends.
"""

from __future__ import annotations

from typing import Protocol


class StopEvent(Protocol):
    """Anything with is_set(): threading.Event, multiprocessing.Event."""

    def is_set(self) -> bool: ...


class Stopped(Exception):
    """The run was asked to stop before it finished; nothing of it is kept."""


def check_stop(stop: StopEvent | None, where: str) -> None:
    """Raise Stopped if `stop` is set; `where` names the stage for the log."""
    if stop is not None and stop.is_set():
        raise Stopped(f"stopped while {where}")
