"""The `key=value,...` part of a driver spec (`style-b:accel=1.4`, `persona:calm:tap_period_s=1`):
one parser, so every scripted driver refuses bad parameters with the same one-line messages."""

from __future__ import annotations

import math
from collections.abc import Collection


def parse_params(
    text: str, known: Collection[str], what: str, signed: Collection[str] = ()
) -> dict[str, float]:
    """`key=value,...` -> {key: value}; ValueError naming the parameter for anything else.
    Values are finite numbers, >= 0 unless the key is in `signed`."""
    changes: dict[str, float] = {}
    for item in filter(None, text.split(",")):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or key not in known:
            raise ValueError(f"bad {what} parameter '{item}' (known: {', '.join(sorted(known))})")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"{what} parameter '{key}' needs a number, got '{value}'") from None
        if not math.isfinite(v) or (v < 0 and key not in signed):
            raise ValueError(f"{what} parameter '{key}' must be a finite number >= 0, got {v}")
        changes[key] = v
    return changes
