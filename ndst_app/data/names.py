"""Validation of the names that become folder names on disk (drivers, session ids).

A name is used verbatim as a path component under `sessions/`, so the rule is strict enough
that no name can escape that folder, hide itself, or mean different things on different
filesystems.
"""

from __future__ import annotations

import re

__all__ = ["NAME_RULE", "InvalidNameError", "validate_driver_name", "validate_session_id"]

MAX_NAME_LENGTH = 64
NAME_RULE = (
    f"1-{MAX_NAME_LENGTH} characters from A-Z a-z 0-9 _ . -, "
    "starting with a letter or a digit, without '..'"
)
_ALLOWED = re.compile(r"[A-Za-z0-9_.-]+")


class InvalidNameError(ValueError):
    """A driver name or session id that cannot be used as a folder name."""


def _problem(name: str) -> str | None:
    if not name:
        return "it is empty"
    if len(name) > MAX_NAME_LENGTH:
        return f"it is {len(name)} characters long"
    if not _ALLOWED.fullmatch(name):
        bad = sorted({c for c in name if not _ALLOWED.fullmatch(c)})
        return "it contains " + " ".join(repr(c) for c in bad)
    if not name[0].isalnum():
        # A leading '.' would hide the folder and a leading '-' reads as a CLI option.
        return f"it starts with {name[0]!r}"
    if ".." in name:
        return "it contains '..'"
    return None


def _validate(kind: str, name: object) -> str:
    if not isinstance(name, str):
        raise InvalidNameError(f"invalid {kind} {name!r}: must be a string ({NAME_RULE})")
    problem = _problem(name)
    if problem is not None:
        raise InvalidNameError(f"invalid {kind} {name!r}: {problem}; use {NAME_RULE}")
    return name


def validate_driver_name(name: str) -> str:
    """Return `name` if it is a legal driver name, else raise InvalidNameError saying why."""
    return _validate("driver name", name)


def validate_session_id(sid: str) -> str:
    """Return `sid` if it is a legal session id, else raise InvalidNameError saying why."""
    return _validate("session id", sid)
