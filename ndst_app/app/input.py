"""Human input: browser keys and gamepads, a local wheel, turned into smooth commands.

Keys are binary, but a recorded session is training data: steering that jumps between -1, 0
and +1 teaches a network nothing about how this person steers. So held keys move analog
values at limited rates (the ramps), and keyboard steering is scaled to what the car can take
at its current speed (full lock only when slow), so a tap at 25 m/s is a lane change and not
a spin. A gamepad's stick and triggers are analog already and pass through a dead zone.

Silence is release: the browser sends a heartbeat, and input older than the timeout (a
hidden tab, a lost connection) reads as None, which the human driver turns into braking.

Pure Python and numpy, no viser: the parts here are unit-tested without a browser.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from ndst_app.config import VehicleConfig
from ndst_app.types import Control

# KeyboardEvent.code values the app takes from the browser (and hides from viser's camera).
THROTTLE_CODES = frozenset({"KeyW", "ArrowUp"})
BRAKE_CODES = frozenset({"KeyS", "ArrowDown", "Space"})
LEFT_CODES = frozenset({"KeyA", "ArrowLeft"})
RIGHT_CODES = frozenset({"KeyD", "ArrowRight"})
DRIVE_CODES = THROTTLE_CODES | BRAKE_CODES | LEFT_CODES | RIGHT_CODES


@dataclass(frozen=True)
class Keys:
    """Which driving keys are held."""

    throttle: bool = False
    brake: bool = False
    left: bool = False
    right: bool = False

    @property
    def any(self) -> bool:
        return self.throttle or self.brake or self.left or self.right


NO_KEYS = Keys()


def keys_from_codes(codes: Iterable[str]) -> Keys:
    held = set(codes)
    return Keys(
        throttle=bool(held & THROTTLE_CODES),
        brake=bool(held & BRAKE_CODES),
        left=bool(held & LEFT_CODES),
        right=bool(held & RIGHT_CODES),
    )


@dataclass(frozen=True)
class RampConfig:
    """How fast held keys move the analog commands (per second, in command units)."""

    steer_rate_per_s: float = 2.0  # normalised steering toward full while held (0 -> 1: 0.5 s)
    steer_return_per_s: float = 3.0  # back toward centre when released
    throttle_rise_per_s: float = 1.5  # 0 -> full throttle in about 0.7 s
    throttle_fall_per_s: float = 4.0  # release
    brake_rise_per_s: float = 2.5  # 0 -> full brake in 0.4 s
    brake_fall_per_s: float = 5.0  # release
    steer_ay_limit_mps2: float = 7.0  # full keyboard steering gives about this much at speed
    gamepad_deadzone: float = 0.08  # stick and trigger values below this read as 0


def steer_limit(speed_mps: float, cfg: RampConfig, vehicle: VehicleConfig) -> float:
    """Largest steering command (fraction of full lock) for keys and sticks at this speed.

    Kinematic bicycle: ay = v^2 tan(delta) / L, so delta_max = atan(ay_max L / v^2); full
    lock below the speed where that exceeds it.
    """
    v2 = max(float(speed_mps), 0.1) ** 2
    delta = math.atan(cfg.steer_ay_limit_mps2 * vehicle.wheelbase_m / v2)
    return min(1.0, delta / vehicle.max_steer_rad)


def _toward(value: float, goal: float, rate: float, dt_s: float) -> float:
    step = rate * dt_s
    return value + max(-step, min(step, goal - value))


class KeyRamp:
    """Analog (steering, throttle, brake) from held keys, one update per control step."""

    def __init__(self, cfg: RampConfig | None = None, vehicle: VehicleConfig | None = None):
        self.cfg = cfg or RampConfig()
        self.vehicle = vehicle or VehicleConfig()
        self.reset()

    def reset(self, start: Control | None = None, speed_mps: float = 0.0) -> None:
        """Start from rest, or from a command in force (a takeover must not jerk the wheel)."""
        start = start or Control(0.0, 0.0, 0.0)
        limit = steer_limit(speed_mps, self.cfg, self.vehicle)
        self.steer_norm = max(-1.0, min(1.0, start.steering / limit))
        self.throttle = start.throttle
        self.brake = start.brake

    def update(self, keys: Keys, dt_s: float, speed_mps: float) -> Control:
        c = self.cfg
        goal = float(keys.left) - float(keys.right)  # left positive, both held cancel
        if goal == 0.0:
            rate = c.steer_return_per_s
        elif self.steer_norm * goal < 0.0:
            # Counter-steering passes the centre faster than a fresh turn-in.
            rate = c.steer_rate_per_s + c.steer_return_per_s
        else:
            rate = c.steer_rate_per_s
        self.steer_norm = _toward(self.steer_norm, goal, rate, dt_s)
        braking = keys.brake
        if braking:
            self.brake = _toward(self.brake, 1.0, c.brake_rise_per_s, dt_s)
            self.throttle = _toward(self.throttle, 0.0, c.throttle_fall_per_s, dt_s)
        else:
            self.brake = _toward(self.brake, 0.0, c.brake_fall_per_s, dt_s)
            if keys.throttle:
                self.throttle = _toward(self.throttle, 1.0, c.throttle_rise_per_s, dt_s)
            else:
                self.throttle = _toward(self.throttle, 0.0, c.throttle_fall_per_s, dt_s)
        limit = steer_limit(speed_mps, c, self.vehicle)
        return Control(self.steer_norm * limit, self.throttle, self.brake)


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

    @property
    def keys(self) -> Keys:
        return keys_from_codes(self.codes)


def parse_browser_input(text: str) -> BrowserInput:
    """Validate a message; ValueError for anything a well-behaved page would not send."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"input message is not JSON: {e}") from None
    if not isinstance(d, dict):
        raise ValueError("input message must be a JSON object")

    def number(key: str, default: float = 0.0) -> float:
        v = d.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"input message: {key} must be a finite number")
        return float(v)

    codes = d.get("keys", [])
    if not isinstance(codes, list) or not all(isinstance(c, str) for c in codes):
        raise ValueError("input message: keys must be a list of strings")
    gp = d.get("gp")
    gamepad = None
    if gp is not None:
        if (
            not isinstance(gp, list)
            or len(gp) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in gp)
        ):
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
    )


@dataclass(frozen=True)
class Reading:
    """The controlling tab's input as the loop sees it at one instant."""

    keys: Keys
    gamepad: tuple[float, float, float] | None
    ev_seq: int
    ev_ms: float


class InputHub:
    """Latest input of every tab and which tab drives; written by viser callbacks.

    Thread-safe: callbacks run on viser's event loop, the simulation loop reads.
    """

    def __init__(self, timeout_s: float, clock: Callable[[], float]) -> None:
        self.timeout_s = timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[int, tuple[BrowserInput, float]] = {}
        self._controller: int | None = None
        self.rejected = 0  # malformed messages (counted, never raised into viser)
        self.transit_ms: deque[float] = deque(maxlen=500)  # key event -> message here

    def update(self, client_id: int, text: str) -> None:
        try:
            msg = parse_browser_input(text)
        except ValueError:
            self.rejected += 1
            return
        now = self._clock()
        with self._lock:
            old = self._latest.get(client_id)
            # A heartbeat can overtake nothing on one websocket, but a reloaded page restarts
            # its counter; only a lower seq from the same page generation is stale.
            if old is not None and msg.seq < old[0].seq and msg.sent_ms <= old[0].sent_ms:
                return
            self._latest[client_id] = (msg, now)
            if old is not None and msg.ev_seq != old[0].ev_seq and msg.ev_ms > 0:
                self.transit_ms.append(time.time() * 1000.0 - msg.ev_ms)

    def forget(self, client_id: int) -> None:
        with self._lock:
            self._latest.pop(client_id, None)
            if self._controller == client_id:
                self._controller = None

    @property
    def controller(self) -> int | None:
        with self._lock:
            return self._controller

    def set_controller(self, client_id: int | None) -> None:
        with self._lock:
            self._controller = client_id

    def reading(self) -> Reading | None:
        """The controller's input now, or None when it is silent (hidden, stale, absent)."""
        now = self._clock()
        with self._lock:
            cid = self._controller
            entry = self._latest.get(cid) if cid is not None else None
        if entry is None:
            return None
        msg, received = entry
        if msg.hidden or now - received > self.timeout_s:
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
