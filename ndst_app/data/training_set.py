"""Which of a driver's sessions a PB learns from: the one rule, for `personalize` and for the
app's session list (which must say "used" of exactly the sessions Personalize takes).

Here and not in `ndst_app.personalize`, which imports torch: the app lists sessions at
start-up, long before anything trains.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ndst_app.data.names import validate_driver_name
from ndst_app.data.session import Session, SessionError, list_sessions

__all__ = [
    "DAMAGED",
    "EXCLUDED",
    "INCOMPLETE",
    "NOT_OWN",
    "NO_IMAGES",
    "OWN_SOURCES",
    "left_out",
    "left_out_line",
    "training_sessions",
]

# The sources whose rows are a driver's own driving (an autopilot's drive is the model's).
OWN_SOURCES = ("human", "scripted")

# Why a session is left out, as the app's session list names it.
DAMAGED = "damaged"
INCOMPLETE = "incomplete"
NO_IMAGES = "no images"
EXCLUDED = "excluded"
NOT_OWN = "not own driving"

# The same reasons as `personalize` logs them and stores them in a PB's card.
_LONG = {
    INCOMPLETE: "incomplete",
    NO_IMAGES: "telemetry only (no camera frames)",
    EXCLUDED: "excluded from training",
    NOT_OWN: "an autopilot drive, not the driver's own",
}


def left_out(s: Session) -> str | None:
    """Why Personalize leaves the session out (one of the reasons above, the first that
    applies), or None when it learns from it. Excluded ranges only drop rows: still used."""
    m = s.meta
    if s.damage:
        return DAMAGED
    if not m.complete:
        return INCOMPLETE
    if m.telemetry_only:
        return NO_IMAGES
    if m.excluded_all:
        return EXCLUDED
    if m.source not in OWN_SOURCES:
        return NOT_OWN
    return None


def left_out_line(s: Session) -> str:
    """The line "<session id>: <why>" for a session that `left_out` leaves out."""
    why = left_out(s)
    if why is None:
        raise ValueError(f"session {s.meta.session_id} is used for training")
    text = f"damaged ({s.damage[0]})" if why == DAMAGED else _LONG[why]
    return f"{s.meta.session_id}: {text}"


def training_sessions(
    sessions_dir: Path, driver: str, session_ids: Sequence[str] | None = None
) -> tuple[list[Session], list[str]]:
    """The driver's sessions a PB may learn from, and why the others were left out."""
    driver = validate_driver_name(driver)
    chosen, skipped = [], []
    for s in list_sessions(sessions_dir, driver):
        if session_ids and s.meta.session_id not in session_ids:
            continue
        if left_out(s) is None:
            chosen.append(s)
        else:
            skipped.append(left_out_line(s))
    if session_ids:
        missing = (
            set(session_ids)
            - {s.meta.session_id for s in chosen}
            - {line.split(":")[0] for line in skipped}
        )
        if missing:
            raise SessionError(f"driver '{driver}' has no session {', '.join(sorted(missing))}")
    return chosen, skipped
