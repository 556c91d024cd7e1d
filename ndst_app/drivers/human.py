"""The human driver: whatever an input device commands now, and a dead-man brake.

The device is a function of the observation (keyboard ramps scale steering with speed) that
returns None when it has gone silent: a hidden tab, a lost connection, an unplugged wheel.
Silence must never leave the last throttle applied, so it becomes braking, with the last
steering held so that a car in a curve slows on its arc instead of running straight off.
`silent` tells the recorder to pause: rows of a car nobody drives are not the person's style.
"""

from __future__ import annotations

from collections.abc import Callable

from ndst_app.types import Control, Observation

DeviceRead = Callable[[Observation], Control | None]


class HumanDriver:
    """A Driver (reset, act) fed by an input device."""

    def __init__(self, read: DeviceRead, silent_brake: float = 0.6) -> None:
        if not 0.0 < silent_brake <= 1.0:
            raise ValueError(f"silent_brake must be in (0, 1], got {silent_brake}")
        self._read = read
        self.silent_brake = silent_brake
        self.reset()

    def reset(self) -> None:
        self.silent = True
        self.last = Control(0.0, 0.0, 0.0)

    def act(self, obs: Observation) -> Control:
        command = self._read(obs)
        self.silent = command is None
        if command is None:
            command = Control(self.last.steering, 0.0, self.silent_brake)
        self.last = command.clipped()
        return self.last
