"""What the GUI's widgets may send, checked at one point before any value becomes a command.

viser takes a widget's new value from the websocket as the client sent it: a hand-written
client can set the Set speed slider to NaN, 1e308 or -50, or the Track dropdown to any path
on the server. A widget's own range and options are the server's (a client cannot change
them), so each value is held to those: a number is clamped into the widget's range, a choice
not among its options, a checkbox that is not a bool or an overlong text is put back to the
last accepted value.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

# A number widget without a bound of its own gets this one: nothing here means more.
UNBOUNDED = 1e9
MAX_TEXT_CHARS = 200  # a driver name is far shorter; a megabyte of text is not a name


def checked(handle: Any, value: Any, low: float | None = None, high: float | None = None) -> Any:
    """`value` as `handle` may hold it, or None when the widget could never have sent it.

    The kind of widget comes from its server-side state: `options` makes a dropdown, a bool
    value a checkbox, a str value a text field, a number a slider or number field whose
    `min`/`max` (or `low`/`high`, which narrow them) bound it.
    """
    current = handle.value
    options = getattr(handle, "options", None)
    if options is not None and isinstance(current, str):
        return value if isinstance(value, str) and value in tuple(options) else None
    if isinstance(current, bool):
        return value if isinstance(value, bool) else None
    if isinstance(current, str):
        return value if isinstance(value, str) and len(value) <= MAX_TEXT_CHARS else None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        v = float(value)
    except OverflowError:  # an integer beyond float
        v = math.inf if value > 0 else -math.inf
    if math.isnan(v):
        return None
    lo = _bound(getattr(handle, "min", None), low, -UNBOUNDED, max)
    hi = _bound(getattr(handle, "max", None), high, UNBOUNDED, min)
    v = min(max(v, lo), hi)
    return int(round(v)) if isinstance(current, int) else v


def _bound(own: float | None, given: float | None, default: float, tighter: Any) -> float:
    bounds = [b for b in (own, given) if b is not None]
    return float(tighter(bounds)) if bounds else default


class GuiValues:
    """The registered widgets, each with its last accepted value."""

    def __init__(self) -> None:
        self._widgets: dict[int, tuple[Any, float | None, float | None]] = {}
        self._last: dict[int, Any] = {}

    def register(self, handle: Any, low: float | None = None, high: float | None = None) -> None:
        """Watch `handle`; `low`/`high` narrow a number widget without bounds of its own."""
        self._widgets[id(handle)] = (handle, low, high)
        self._last[id(handle)] = handle.value

    def register_all(self, handles: Iterable[Any]) -> None:
        for handle in handles:
            self.register(handle)

    def accept(self, handle: Any) -> bool:
        """Hold `handle` to its range and options. True when its value is usable (as sent,
        or clamped into range); False when it was put back to the last accepted value."""
        key = id(handle)
        if key not in self._widgets:
            return True
        _, low, high = self._widgets[key]
        value = checked(handle, handle.value, low, high)
        if value is None:
            back = self._last[key]
            options = tuple(getattr(handle, "options", None) or ())
            if options and back not in options:  # the server changed the options since
                back = options[0]
            handle.value = back
            return False
        if _differs(value, handle.value):
            handle.value = value
        self._last[key] = value
        return True

    def accept_all(self) -> None:
        """Before an action reads several widgets: every one within its range and options."""
        for handle, _, _ in list(self._widgets.values()):
            self.accept(handle)


def _differs(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return True
    try:
        return bool(a != b)
    except (TypeError, ValueError):
        return True
