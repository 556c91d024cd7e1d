"""Whether `serve` can listen where it is told to: checked before viser starts.

Kept apart from `server` so that the command line can check a bad --host in a fraction of a
second, before importing viser and the simulator.
"""

from __future__ import annotations

import ipaddress
import socket
import threading

__all__ = ["bind_problem", "is_loopback", "listening_on"]

# What viser binds for these: every address, which a URL cannot show.
_EVERY_ADDRESS = {
    "": "every IPv4 and IPv6 address",
    "0.0.0.0": "every IPv4 address (0.0.0.0)",
    "::": "every IPv6 address (::)",
}

# getaddrinfo has no timeout of its own; a resolver that never answers must not hang serve.
RESOLVE_TIMEOUT_S = 3.0


def _resolve(host: str, port: int) -> tuple | str:
    """The first address `host` resolves to, or one line saying why it does not."""
    found: list = []

    def lookup() -> None:
        try:
            found.append(
                socket.getaddrinfo(
                    host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
                )[0]
            )
        except (OSError, UnicodeError) as e:
            found.append(f"cannot resolve host {host!r}: {getattr(e, 'strerror', None) or e}")

    worker = threading.Thread(target=lookup, daemon=True)
    worker.start()
    worker.join(RESOLVE_TIMEOUT_S)
    if not found:
        return f"cannot resolve host {host!r}: no answer within {RESOLVE_TIMEOUT_S:.0f} s"
    return found[0]


def bind_problem(host: str, port: int) -> str | None:
    """None if the server can listen on `host`, else one line naming the problem.

    Checked before viser starts: viser's server thread dies on a bad address while the main
    thread waits forever for it to become ready. The port itself is only range-checked (a
    taken port is not an error: viser moves to the next free one).
    """
    if not 0 <= port <= 65535:
        return f"port {port} is outside 0-65535"
    info = _resolve(host, port)
    if isinstance(info, str):
        return info
    family, kind, proto, _, addr = info
    try:
        with socket.socket(family, kind, proto) as probe:
            probe.bind((addr[0], 0, *addr[2:]))
    except OSError as e:
        return f"cannot listen on {host!r} ({addr[0]}): {e.strerror or e}"
    return None


def is_loopback(host: str) -> bool:
    """Only this machine can connect: localhost or any address of 127.0.0.0/8 or ::1."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def listening_on(host: str, port: int) -> str:
    """Where the server really listens, for the ready line (a URL shows one address only)."""
    every = _EVERY_ADDRESS.get(host)
    if every is not None:
        return f"{every}, port {port}"
    shown = f"[{host}]" if ":" in host and not host.startswith("[") else host
    return f"{shown}:{port}"
