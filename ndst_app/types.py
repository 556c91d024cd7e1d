"""Plain value types shared by the simulator, the drivers, the data layer and the networks.

Only the standard library and numpy: every layer may import this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Control:
    """One driver command, the paper's action A_t = (S_t, T_t, B_t)."""

    steering: float  # [-1, 1], +1 = full left (road-wheel angle = steering * max_steer_rad)
    throttle: float  # [0, 1]
    brake: float  # [0, 1]

    def clipped(self) -> Control:
        """The same command with every channel inside its legal range (NaN becomes 0)."""

        def clip(v: float, lo: float, hi: float) -> float:
            return lo if not np.isfinite(v) else min(hi, max(lo, float(v)))

        return Control(
            clip(self.steering, -1.0, 1.0),
            clip(self.throttle, 0.0, 1.0),
            clip(self.brake, 0.0, 1.0),
        )


NEUTRAL = Control(0.0, 0.0, 0.0)
FULL_BRAKE = Control(0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Observation:
    """What one car reports at one control step.

    Drivers see all of it; a neural driver uses only `image`, `speed_mps` and
    `target_speed_mps`, which is what a camera, a speedometer and a set-speed knob give.
    """

    frame: int  # control step index since the last reset
    t_s: float  # simulated time since the last reset
    image: np.ndarray | None  # (H, W, 3) uint8 RGB forward camera, None when not rendered
    speed_mps: float  # |velocity|
    vx_mps: float  # body-frame longitudinal velocity
    vy_mps: float  # body-frame lateral velocity, left positive
    ax_mps2: float  # body-frame longitudinal acceleration
    ay_mps2: float  # body-frame lateral acceleration, left positive
    yaw_rate_rps: float  # counter-clockwise positive
    x_m: float  # world position of the reference point (centre of gravity)
    y_m: float
    yaw_rad: float  # heading, counter-clockwise from +x
    station_m: float  # distance along the track centreline
    lateral_offset_m: float  # signed offset from the driving-lane centre, left positive
    road_offset_m: float  # signed offset from the road centreline, left positive
    target_speed_mps: float  # set speed in force here (speed zones or the user's setting)
    lap: int  # completed laps (closed tracks)
    off_road: bool  # a wheel is beyond the road edge
    steer_angle_rad: float  # actual road-wheel angle after the steering-rate limit
    progress_m: float = 0.0  # distance driven along the track since the last reset
