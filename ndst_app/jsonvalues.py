"""Numbers read from JSON files (session meta, tracks, cards): finite or refused, and printed
short in error messages. JSON integers are unbounded and its nesting is not limited, so a
hostile file must end in one readable line, never an OverflowError or a page of digits."""

from __future__ import annotations

import math
import sys


def finite_number(v: object) -> float | None:
    """`v` as a finite float, or None (bools are not numbers; float(10**400) overflows)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def short_repr(v: object, limit: int = 60) -> str:
    """repr(v), cut to `limit` characters (a 400-digit number must not fill the error line)."""
    try:
        text = repr(v)
    except ValueError:  # an int beyond Python's str-conversion limit
        return f"an integer of more than {sys.get_int_max_str_digits()} digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."
