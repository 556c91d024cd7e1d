"""The keyboard as a driver feels it: held keys, and the ramps that turn them into commands.

Keys are binary, but a recorded session is training data: steering that jumps between -1, 0
and +1 teaches a network nothing about how this person steers. So held keys move analog
values at limited rates (the ramps), and keyboard steering is scaled to what the car can take
at its current speed (full lock only when slow), so a tap at 25 m/s is a lane change and not
a spin.

Here and not in the app so that a scripted keyboard driver (drivers.persona) goes through
the very code a person's keys go through, without importing the app or viser.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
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


def codes_of(keys: Keys) -> list[str]:
    """KeyboardEvent codes (WASD) a browser would report for these keys."""
    held = (
        (keys.throttle, "KeyW"),
        (keys.left, "KeyA"),
        (keys.brake, "KeyS"),
        (keys.right, "KeyD"),
    )
    return [code for down, code in held if down]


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
