"""Human input: browser keys and gamepads, a local wheel, turned into smooth commands.

Held keys move analog values at limited rates, scaled to what the car can take at its
current speed: the ramps of drivers.keyboard, re-exported here, so that the scripted keyboard
persona goes through the same code. A gamepad's stick and triggers are analog already and
pass through a dead zone.

Silence is release: the browser sends a heartbeat on a timer, and a hidden tab, a closed
socket or no message for longer than the timeout reads as None, which the human driver turns
into braking. The timeout adapts to how often the tab's messages actually arrive: a page whose
main thread is held by software WebGL sends its heartbeat late, and a slow page is not a
silent one (`InputStatus` says which silence it was, for the HUD).

Pure Python and numpy, no viser: the parts here are unit-tested without a browser.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from ndst_app.config import VehicleConfig
from ndst_app.drivers.keyboard import (  # noqa: F401 (re-exported: the app's keyboard API)
    BRAKE_CODES,
    DRIVE_CODES,
    LEFT_CODES,
    NO_KEYS,
    RIGHT_CODES,
    THROTTLE_CODES,
    KeyRamp,
    Keys,
    RampConfig,
    _toward,
    keys_from_codes,
    steer_limit,
)
from ndst_app.types import Control


def _dead(v: float, zone: float) -> float:
    if not math.isfinite(v) or abs(v) < zone:
        return 0.0
    # Rescaled so the output still spans the whole range past the dead zone.
    return math.copysign((abs(v) - zone) / (1.0 - zone), v)


def gamepad_control(
    gamepad: tuple[float, float, float],
    speed_mps: float,
    cfg: RampConfig,
    vehicle: VehicleConfig,
) -> Control:
    """A browser gamepad's (stick x, right trigger, left trigger) as a command.

    The stick's x axis is +1 to the right in the Gamepad API; steering is +1 to the left.
    """
    stick, rt, lt = gamepad
    limit = steer_limit(speed_mps, cfg, vehicle)
    zone = cfg.gamepad_deadzone
    steering = -_dead(float(stick), zone) * limit
    throttle = max(0.0, _dead(float(rt), zone))
    brake = max(0.0, _dead(float(lt), zone))
    return Control(steering, throttle, brake).clipped()


def gamepad_active(gamepad: tuple[float, float, float] | None, cfg: RampConfig) -> bool:
    if gamepad is None:
        return False
    return any(abs(_dead(float(v), cfg.gamepad_deadzone)) > 0.0 for v in gamepad)


def combine(keys: Control, pad: Control | None, keys_held: Keys) -> Control:
    """Keys and gamepad together: pedals take the larger, steering the one in use."""
    if pad is None:
        return keys
    steering_by_keys = keys_held.left or keys_held.right or pad.steering == 0.0
    return Control(
        keys.steering if steering_by_keys else pad.steering,
        max(keys.throttle, pad.throttle),
        max(keys.brake, pad.brake),
    ).clipped()


# ----------------------------------------------------------------------------- browser input


@dataclass(frozen=True)
class BrowserInput:
    """One message of the injected input script (see input_js.py)."""

    seq: int  # message counter of this page
    codes: frozenset[str]  # driving keys held (KeyboardEvent.code)
    gamepad: tuple[float, float, float] | None  # stick x, right trigger, left trigger
    hidden: bool  # document.hidden: a hidden tab cannot drive
    ev_seq: int  # key-event counter (changes on every driving key down or up)
    ev_ms: float  # epoch ms when the last key event happened (the clock of time.time())
    sent_ms: float  # Date.now() when this message was sent, ms
    typing: bool = False  # focus is in a text field: the drive keys go there
    focused: bool = True  # document.hasFocus(): without it no key reaches the page

    @property
    def keys(self) -> Keys:
        return keys_from_codes(self.codes)


# The page's messages are about 200 characters; anything far longer is not from it, and is
# refused before parsing (deep nesting would otherwise reach the JSON parser's recursion).
MAX_MESSAGE_CHARS = 4096
MAX_KEYS = 64  # keys held at once in one message


def _finite(v: object) -> bool:
    """A JSON number a float holds (a 400-digit integer does not: OverflowError)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def parse_browser_input(text: str) -> BrowserInput:
    """Validate a message; ValueError for anything a well-behaved page would not send."""
    if not isinstance(text, str) or len(text) > MAX_MESSAGE_CHARS:
        raise ValueError(f"input message must be a string of at most {MAX_MESSAGE_CHARS} chars")
    try:
        d = json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError, int digit limit, nesting
        raise ValueError(f"input message is not JSON: {type(e).__name__}") from None
    if not isinstance(d, dict):
        raise ValueError("input message must be a JSON object")

    def number(key: str, default: float = 0.0) -> float:
        v = d.get(key, default)
        if not _finite(v):
            raise ValueError(f"input message: {key} must be a finite number")
        return float(v)

    codes = d.get("keys", [])
    if (
        not isinstance(codes, list)
        or len(codes) > MAX_KEYS
        or not all(isinstance(c, str) for c in codes)
    ):
        raise ValueError(f"input message: keys must be a list of at most {MAX_KEYS} strings")
    gp = d.get("gp")
    gamepad = None
    if gp is not None:
        if not isinstance(gp, list) or len(gp) != 3 or not all(_finite(v) for v in gp):
            raise ValueError("input message: gp must be null or three numbers")
        gamepad = (float(gp[0]), float(gp[1]), float(gp[2]))
    return BrowserInput(
        seq=int(number("seq")),
        codes=frozenset(c for c in codes if c in DRIVE_CODES),
        gamepad=gamepad,
        hidden=bool(d.get("hidden", False)),
        ev_seq=int(number("ev_seq")),
        ev_ms=number("ev_ms"),
        sent_ms=number("ms"),
        typing=bool(d.get("typing", False)),
        focused=bool(d.get("focus", True)),
    )


@dataclass(frozen=True)
class Reading:
    """The controlling tab's input as the loop sees it at one instant."""

    keys: Keys
    gamepad: tuple[float, float, float] | None
    ev_seq: int
    ev_ms: float


@dataclass(frozen=True)
class TimeoutConfig:
    """How long the controlling tab may stay quiet before its input reads as silence."""

    floor_s: float = 0.35  # never less than this (`serve --input-timeout`)
    interval_factor: float = 4.0  # and at least this many times the p95 message interval
    longest_factor: float = 1.5  # and this many times the longest interval kept
    ceiling_s: float = 3.0  # but the adaptive part never waits longer than this
    intervals_kept: int = 100  # message intervals the p95 is taken over (5 s at 20 Hz)


# Why the controlling tab's input reads as silence (or "ok"), for the HUD.
OK = "ok"
NOBODY = "nobody"  # no tab drives
CLOSED = "closed"  # the driving tab closed or lost its connection
WAITING = "waiting"  # the driving tab has not sent anything yet
HIDDEN = "hidden"  # the driving tab is hidden (another tab or a minimised window)
STALE = "stale"  # no message for longer than the timeout


@dataclass(frozen=True)
class InputStatus:
    """The controlling tab's input as the HUD describes it."""

    kind: str  # OK or one of the silences above
    quiet_s: float = 0.0  # time since its last message
    timeout_s: float = 0.0  # the timeout in force for it
    typing: bool = False  # focus is in a text field
    focused: bool = True  # the page has the keyboard focus
    pressed: bool = False  # a drive key was pressed on this page since it loaded

    @property
    def silent(self) -> bool:
        return self.kind != OK


def p95(values: Sequence[float]) -> float:
    """The 95th percentile (nearest rank) of a non-empty sequence."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(0.95 * len(ordered)) - 1)]


def adaptive_timeout(intervals_s: Sequence[float], cfg: TimeoutConfig) -> float:
    """The timeout for a tab whose last messages came `intervals_s` apart: the floor, or
    interval_factor times their p95 or longest_factor times the longest, up to the ceiling
    (a floor above it wins). A busy page's gaps have a long tail (p95 0.4 s with single gaps
    of 2 s), so the longest counts as well as the p95."""
    if not intervals_s:
        return cfg.floor_s
    wanted = max(cfg.interval_factor * p95(intervals_s), cfg.longest_factor * max(intervals_s))
    adapted = min(cfg.ceiling_s, wanted)
    return max(cfg.floor_s, adapted)


class _Tab:
    """One tab's newest message and its message intervals."""

    def __init__(self, msg: BrowserInput, received: float, kept: int) -> None:
        self.msg = msg
        self.received = received
        self.intervals: deque[float] = deque(maxlen=kept)
        self.timeout_s = 0.0


class InputHub:
    """Latest input of every tab and which tab drives; written by viser callbacks.

    Thread-safe: callbacks run on viser's event loop, the simulation loop reads.
    """

    def __init__(
        self,
        timeout_s: float | TimeoutConfig,
        clock: Callable[[], float],
    ) -> None:
        cfg = timeout_s if isinstance(timeout_s, TimeoutConfig) else TimeoutConfig(timeout_s)
        if not (math.isfinite(cfg.floor_s) and cfg.floor_s > 0):
            raise ValueError(f"input timeout must be a positive number of seconds: {cfg.floor_s}")
        self.timeouts = cfg
        self._clock = clock
        self._lock = threading.Lock()
        self._tabs: dict[int, _Tab] = {}
        self._controller: int | None = None
        self._controller_closed = False  # the driving tab went away (until one takes over)
        self.rejected = 0  # malformed messages (counted, never raised into viser)
        self.transit_ms: deque[float] = deque(maxlen=500)  # key event -> message here

    @property
    def timeout_s(self) -> float:
        """The configured (floor) timeout."""
        return self.timeouts.floor_s

    def update(self, client_id: int, text: str) -> None:
        try:
            msg = parse_browser_input(text)
        except ValueError:
            self.rejected += 1
            return
        now = self._clock()
        with self._lock:
            tab = self._tabs.get(client_id)
            if tab is None:
                tab = self._tabs[client_id] = _Tab(msg, now, self.timeouts.intervals_kept)
                tab.timeout_s = adaptive_timeout((), self.timeouts)
                return
            old = tab.msg
            # A heartbeat can overtake nothing on one websocket, but a reloaded page restarts
            # its counter; only a lower seq from the same page generation is stale.
            if msg.seq < old.seq and msg.sent_ms <= old.sent_ms:
                return
            # A hidden page's timers are throttled to one a second by the browser: those gaps
            # say nothing about how late a visible page's heartbeat comes.
            if not (old.hidden or msg.hidden):
                tab.intervals.append(now - tab.received)
                tab.timeout_s = adaptive_timeout(tab.intervals, self.timeouts)
            tab.msg, tab.received = msg, now
            if msg.ev_seq != old.ev_seq and msg.ev_ms > 0:
                self.transit_ms.append(time.time() * 1000.0 - msg.ev_ms)

    def forget(self, client_id: int) -> None:
        with self._lock:
            self._tabs.pop(client_id, None)
            if self._controller == client_id:
                self._controller = None
                self._controller_closed = True

    @property
    def controller(self) -> int | None:
        with self._lock:
            return self._controller

    def set_controller(self, client_id: int | None) -> None:
        with self._lock:
            self._controller = client_id
            self._controller_closed = False

    def status(self) -> InputStatus:
        """The controller's input now: ok, or which silence it is."""
        now = self._clock()
        with self._lock:
            cid = self._controller
            if cid is None:
                return InputStatus(CLOSED if self._controller_closed else NOBODY)
            tab = self._tabs.get(cid)
            if tab is None:
                return InputStatus(WAITING)
            msg, quiet, timeout = tab.msg, now - tab.received, tab.timeout_s
        kind = HIDDEN if msg.hidden else STALE if quiet > timeout else OK
        return InputStatus(kind, quiet, timeout, msg.typing, msg.focused, msg.ev_seq > 0)

    def timeout_for(self, client_id: int) -> float:
        """The timeout in force for a tab (the floor before it has sent twice)."""
        with self._lock:
            tab = self._tabs.get(client_id)
            return tab.timeout_s if tab is not None else self.timeouts.floor_s

    def reading(self) -> Reading | None:
        """The controller's input now, or None when it is silent (hidden, stale, absent)."""
        now = self._clock()
        with self._lock:
            cid = self._controller
            tab = self._tabs.get(cid) if cid is not None else None
            if tab is None:
                return None
            msg, quiet, timeout = tab.msg, now - tab.received, tab.timeout_s
        if msg.hidden or quiet > timeout:
            return None
        return Reading(msg.keys, msg.gamepad, msg.ev_seq, msg.ev_ms)


class HumanInput:
    """The human's command each control step, from the chosen device.

    `source` is "browser" (the controlling tab's keys and gamepad) or "joystick" (a local
    wheel through pygame). `command` returns None when the device is silent. Key-down to
    applied command latencies are kept for the stats panel and the bench.
    """

    def __init__(
        self,
        hub: InputHub,
        dt_s: float,
        ramps: RampConfig | None = None,
        vehicle: VehicleConfig | None = None,
        wall_clock: Callable[[], float] | None = None,
    ) -> None:
        self.hub = hub
        self.dt_s = dt_s
        self.cfg = ramps or RampConfig()
        self.vehicle = vehicle or VehicleConfig()
        self.ramp = KeyRamp(self.cfg, self.vehicle)
        self.source = "browser"
        self.joystick = None  # an object with reading() -> (steer, throttle, brake) | None
        self._wall = wall_clock or time.time
        self._last_ev_seq: int | None = None
        self.latencies_ms: deque[float] = deque(maxlen=500)

    def reset(self, start: Control | None = None, speed_mps: float = 0.0) -> None:
        self.ramp.reset(start, speed_mps)

    def active(self) -> bool:
        """Whether the human is asking for something now (a takeover from the autopilot)."""
        if self.source == "joystick":
            r = self.joystick.reading() if self.joystick is not None else None
            return r is not None and any(abs(v) > self.cfg.gamepad_deadzone for v in r)
        reading = self.hub.reading()
        return reading is not None and (
            reading.keys.any or gamepad_active(reading.gamepad, self.cfg)
        )

    def command(self, speed_mps: float) -> Control | None:
        if self.source == "joystick":
            r = self.joystick.reading() if self.joystick is not None else None
            return None if r is None else Control(*r).clipped()
        reading = self.hub.reading()
        if reading is None:
            self.ramp.reset(None, speed_mps)
            self._last_ev_seq = None
            return None
        if self._last_ev_seq is not None and reading.ev_seq != self._last_ev_seq:
            self.latencies_ms.append(self._wall() * 1000.0 - reading.ev_ms)
        self._last_ev_seq = reading.ev_seq
        keys = self.ramp.update(reading.keys, self.dt_s, speed_mps)
        pad = None
        if reading.gamepad is not None:
            pad = gamepad_control(reading.gamepad, speed_mps, self.cfg, self.vehicle)
        return combine(keys, pad, reading.keys)
