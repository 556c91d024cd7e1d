"""A local wheel or joystick through pygame-ce, headless (SDL's dummy video driver).

A wheel plugged into the machine that runs the app reaches it without the browser. A thread
polls the first joystick SDL finds and keeps its latest (steering, throttle, brake); unplugging
it, or finding none, reads as None, which the human driver treats as silence (braking).
Wheels differ in how they report pedals, so the axis mapping is configuration.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class JoystickConfig:
    """Which axes are which. Defaults: an Xbox-style pad or a wheel as SDL maps them."""

    steer_axis: int = 0  # -1 full left .. +1 full right
    throttle_axis: int = 5  # a trigger or pedal
    brake_axis: int = 4  # a trigger or pedal
    pedal_rest: float = -1.0  # axis value of a released pedal (SDL triggers rest at -1)
    deadzone: float = 0.05  # steering values below this read as 0
    poll_hz: float = 100.0  # polling rate of the thread


def axis_to_pedal(value: float, rest: float) -> float:
    """A pedal axis (resting at `rest`, -1 or 0) as 0..1."""
    if not math.isfinite(value):
        return 0.0
    span = 1.0 - rest
    return min(1.0, max(0.0, (value - rest) / span)) if span > 0 else 0.0


def joystick_command(axes: list[float], cfg: JoystickConfig) -> tuple[float, float, float]:
    """(steering, throttle, brake) from raw axes; steering +1 is left, as in Control."""

    def axis(i: int, default: float) -> float:
        return float(axes[i]) if 0 <= i < len(axes) else default

    steer = axis(cfg.steer_axis, 0.0)
    steer = 0.0 if abs(steer) < cfg.deadzone else steer
    return (
        max(-1.0, min(1.0, -steer)),
        axis_to_pedal(axis(cfg.throttle_axis, cfg.pedal_rest), cfg.pedal_rest),
        axis_to_pedal(axis(cfg.brake_axis, cfg.pedal_rest), cfg.pedal_rest),
    )


class LocalJoystick:
    """Polls the first joystick in a daemon thread; `reading()` is thread-safe."""

    def __init__(self, cfg: JoystickConfig | None = None) -> None:
        self.cfg = cfg or JoystickConfig()
        self._lock = threading.Lock()
        self._reading: tuple[float, float, float] | None = None
        self.name: str | None = None
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="ndst-joystick", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def reading(self) -> tuple[float, float, float] | None:
        with self._lock:
            return self._reading

    def _run(self) -> None:
        # Headless: no window, no sound device; set before pygame initialises SDL.
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame

            pygame.display.init()
            pygame.joystick.init()
        except Exception as e:  # no SDL, no joystick subsystem: the source is unavailable
            self.error = f"pygame could not start: {e}"
            return
        stick = None
        period = 1.0 / self.cfg.poll_hz
        try:
            while not self._stop.is_set():
                pygame.event.pump()
                if stick is None or not stick.get_init():
                    stick = None
                    self.name = None
                    if pygame.joystick.get_count() > 0:
                        stick = pygame.joystick.Joystick(0)
                        stick.init()
                        self.name = stick.get_name()
                if stick is None:
                    value = None
                else:
                    try:
                        axes = [stick.get_axis(i) for i in range(stick.get_numaxes())]
                        value = joystick_command(axes, self.cfg)
                    except pygame.error:  # unplugged between the check and the read
                        stick, value = None, None
                with self._lock:
                    self._reading = value
                time.sleep(period if stick is not None else 0.5)
        finally:
            with self._lock:
                self._reading = None
            with contextlib.suppress(Exception):
                pygame.joystick.quit()
                pygame.display.quit()
