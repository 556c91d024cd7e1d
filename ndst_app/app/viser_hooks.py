"""Every use of viser's private API, in one place, and the start-up check that it still fits.

The app needs two things viser has no public call for: running a script in one tab (the key
input and the uPlot axes fix) and the id of a GUI element (the injected script finds the hidden
text input by it). Both reach into viser's internals, which any release may change; the server
calls `check_viser_version()` first, so that a different viser fails at start-up with one line
instead of an AttributeError in a client callback.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from typing import Any

import viser

# The viser releases these hooks were written and tested against (inclusive), the same as the
# pin in pyproject.toml (tests/test_viser_hooks.py checks that the two agree).
TESTED_VISER = ("1.1.1", "1.1.1")
INSTALL_HINT = "install with `pip install -c constraints.txt -e .`"


class ViserMismatch(RuntimeError):
    """The installed viser is not one the private hooks fit."""


def _private_module(name: str) -> Any:
    """viser's private module `name`, or None: a release without it must still reach the
    check's one line, not fail this module's import."""
    try:
        return importlib.import_module(f"viser.{name}")
    except ImportError:
        return None


_messages = _private_module("_messages")
_gui_handles = _private_module("_gui_handles")


def _version_key(version: str) -> tuple[int, ...]:
    # The release numbers only, up to the first part that is not one: "1.1.1rc1" and
    # "1.1.1.post2" compare as 1.1.1, so a build of a tested release passes (the attribute
    # checks still run) without a dependency on `packaging`.
    out: list[int] = []
    for part in version.split("."):
        digits = part[: len(part) - len(part.lstrip("0123456789"))]
        if not digits:
            break
        out.append(int(digits))
        if digits != part:
            break
    return tuple(out)


def _tested_range() -> str:
    low, high = TESTED_VISER
    return low if low == high else f"{low}..{high}"


def _missing_hooks() -> list[str]:
    """The private names the hooks use that this viser lacks. Instance attributes are looked
    for in the names the constructors assign, so no server or client is needed to check."""

    def assigned_in_init(cls: Any) -> tuple[str, ...]:
        code = getattr(getattr(cls, "__init__", None), "__code__", None)
        return code.co_names if code is not None else ()

    missing = []
    message = getattr(_messages, "RunJavascriptMessage", None)
    if message is None:
        missing.append("viser._messages.RunJavascriptMessage")
    elif "source" not in getattr(message, "__annotations__", {}):
        missing.append("viser._messages.RunJavascriptMessage.source")
    if "_websock_connection" not in assigned_in_init(getattr(viser, "ClientHandle", None)):
        missing.append("viser.ClientHandle._websock_connection")
    if "_impl" not in assigned_in_init(getattr(_gui_handles, "_GuiHandle", None)):
        missing.append("viser._gui_handles._GuiHandle._impl")
    state = getattr(_gui_handles, "_GuiHandleState", None)
    if "uuid" not in getattr(state, "__dataclass_fields__", {}):
        missing.append("viser._gui_handles._GuiHandleState.uuid")
    return missing


def viser_problem() -> str | None:
    """Why the installed viser does not fit the hooks, as one line; None when it does."""
    try:
        installed = importlib.metadata.version("viser")
    except importlib.metadata.PackageNotFoundError:
        installed = getattr(viser, "__version__", "unknown")
    low, high = TESTED_VISER
    wrong_version = not (_version_key(low) <= _version_key(installed) <= _version_key(high))
    missing = _missing_hooks()
    if not wrong_version and not missing:
        return None
    lacks = f" (it lacks {', '.join(missing)})" if missing else ""
    return (
        f"viser {installed} is installed{lacks}; ndst-app's private hooks were written for "
        f"{_tested_range()}: {INSTALL_HINT}"
    )


def check_viser_version() -> None:
    """Raise ViserMismatch with one clear line when the installed viser does not fit."""
    problem = viser_problem()
    if problem is not None:
        raise ViserMismatch(problem)


def run_javascript(client: Any, source: str) -> None:
    """Run `source` in one tab (viser has no public call for it)."""
    client._websock_connection.queue_message(_messages.RunJavascriptMessage(source=source))


def element_uuid(handle: Any) -> str:
    """The id viser's page gives a GUI element, for a script to find it by."""
    return handle._impl.uuid
