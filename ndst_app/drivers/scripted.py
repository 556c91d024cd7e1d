"""A parametric expert: pure-pursuit lane keeping plus a longitudinal style.

Every command is a function of what a network can observe (the road ahead, the speed, the
target speed) plus smooth jerk limiting of the previous acceleration command; there is no
integral term. A desired acceleration is turned into throttle and brake through the inverse
vehicle model, which is what makes the labels learnable: a prototype whose speed controller
integrated its error produced throttle labels that no image + speed network could predict.

Curve speed. The paper's drivers slowed from 20 to 15 m/s for 550 m-radius arcs, where the
lateral acceleration at 20 m/s is only 0.7 m/s^2: people slow for a curve as such, not just for
grip. So the speed a style accepts in a curve is the lower of `curve_speed_ratio` times the
target (15 of 20 m/s on the paper's tracks) and the speed at which the lateral acceleration
reaches `curve_ay` (which binds on the compact circuits' 60-300 m radii). Braking for a curve
starts where the style's planned deceleration just reaches that speed at the curve entry.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from ndst_app.config import VehicleConfig
from ndst_app.drivers.curves import curve_limited_speed
from ndst_app.drivers.noise import CorrelatedNoise
from ndst_app.drivers.specs import parse_params
from ndst_app.sim.track import Track
from ndst_app.sim.vehicle import throttle_brake_for_accel
from ndst_app.types import Control, Observation


@dataclass(frozen=True)
class Style:
    """How a driver speeds up, slows down and takes curves."""

    name: str = "custom"  # preset name, for metadata
    accel: float = 1.2  # typical peak acceleration, m/s^2 (at low and medium speed)
    accel_fade: float = 0.3  # fraction of `accel` given up from fade_start to fade_end speed
    fade_start_mps: float = 15.0  # speed where the acceleration starts to fade
    fade_end_mps: float = 30.0  # speed where the fade is complete
    decel: float = 2.5  # typical peak braking, m/s^2
    jerk: float = 2.0  # rate limit of the acceleration command, m/s^3
    curve_ay: float = 3.0  # lateral acceleration accepted in curves, m/s^2
    curve_speed_ratio: float = 0.75  # slows to at most this fraction of the target in curves
    speed_gain: float = 0.5  # 1/s: desired acceleration per m/s of speed error
    noise: float = 0.0  # human-like variability, 0 = none, 1 = strong
    lookahead_s: float = 0.6  # pure-pursuit look-ahead time
    lookahead_min_m: float = 6.0  # shortest pure-pursuit look-ahead distance
    offset_gain: float = 0.02  # rad of road-wheel angle per m of lane offset, on top of pursuit

    def accel_cap(self, speed_mps: float) -> float:
        span = max(self.fade_end_mps - self.fade_start_mps, 1e-6)
        fade = min(1.0, max(0.0, (speed_mps - self.fade_start_mps) / span))
        # Geometric fade: like a driver who holds the pedal while drag eats the margin.
        return self.accel * (1.0 - min(self.accel_fade, 0.99)) ** fade


PRESETS: dict[str, Style] = {
    # The baseline's standard: moderate rates, the curve rule above.
    "standard": Style(name="standard"),
    # Gentle (the paper's style A): 0 -> 30 m/s in about 2 km, about 0.5 m/s^2 after curves.
    "style-a": Style(
        name="style-a",
        accel=0.6,
        accel_fade=0.93,
        fade_start_mps=17.0,
        decel=1.0,
        jerk=0.6,
        curve_ay=2.0,
    ),
    # Brisk (style B): 0 -> 30 m/s within about 500 m, about 1.1 m/s^2 after curves.
    "style-b": Style(name="style-b", accel=1.15, accel_fade=0.6, decel=3.0, jerk=2.5, curve_ay=3.5),
}

_SPEC_KEYS = {f.name for f in fields(Style)} - {"name"}


def parse_style(spec: str) -> Style:
    """`PRESET` or `PRESET:key=value,...`, e.g. `style-b:accel=1.4,decel=2.5`."""
    preset, _, rest = spec.partition(":")
    if preset not in PRESETS:
        raise ValueError(f"unknown driver preset '{preset}' (known: {', '.join(PRESETS)})")
    style = PRESETS[preset]
    changes = parse_params(rest, _SPEC_KEYS, "style")
    for key in ("accel", "decel", "jerk", "curve_ay", "speed_gain", "lookahead_s"):
        if changes.get(key, 1.0) <= 0:
            raise ValueError(f"style parameter '{key}' must be > 0")
    return replace(style, **changes)


class ScriptedDriver:
    """Drives one car on a known track in its driving lane with a longitudinal style."""

    def __init__(
        self,
        track: Track,
        style: Style,
        vehicle: VehicleConfig | None = None,
        dt_s: float = 0.05,
        seed: int = 0,
    ) -> None:
        self.track = track
        self.style = style
        self.vehicle = vehicle or VehicleConfig()
        self.dt_s = dt_s
        self.seed = seed
        self._accel_noise = CorrelatedNoise(0.25 * style.noise, 2.0, dt_s, seed)
        self._steer_noise = CorrelatedNoise(0.01 * style.noise, 1.0, dt_s, seed + 1)
        self.reset()

    def reset(self) -> None:
        self._accel_cmd = 0.0
        self._accel_noise.reset()
        self._steer_noise.reset()

    def describe(self) -> dict:
        return {"kind": "scripted", "style": asdict(self.style), "seed": self.seed}

    # -- lateral ------------------------------------------------------------------------------
    def steering(self, obs: Observation) -> float:
        """Pure pursuit on the driving-lane centre, from the rear axle."""
        cfg = self.vehicle
        v = obs.speed_mps
        lookahead = max(self.style.lookahead_min_m, self.style.lookahead_s * v)
        rx = obs.x_m - cfg.cg_to_rear_m * math.cos(obs.yaw_rad)
        ry = obs.y_m - cfg.cg_to_rear_m * math.sin(obs.yaw_rad)
        tx, ty, _ = self.track.pose_at(obs.station_m + lookahead, self.track.lane_offset_m)
        dx, dy = float(tx) - rx, float(ty) - ry
        alpha = math.atan2(dy, dx) - obs.yaw_rad
        dist = math.hypot(dx, dy)
        delta = math.atan2(2.0 * cfg.wheelbase_m * math.sin(alpha), dist)
        delta -= self.style.offset_gain * obs.lateral_offset_m
        return delta / cfg.max_steer_rad

    # -- longitudinal -------------------------------------------------------------------------
    def curve_limited_speed(self, station_m: float, speed_mps: float, target_mps: float) -> float:
        """Highest speed from which the style can still slow for every curve ahead."""
        st = self.style
        # Plan below the peak so there is room for lag.
        return curve_limited_speed(
            self.track,
            station_m,
            speed_mps,
            target_mps,
            0.7 * st.decel,
            st.curve_speed_ratio,
            st.curve_ay,
        )

    def desired_accel(self, obs: Observation) -> float:
        st = self.style
        v = obs.speed_mps
        v_cmd = min(
            obs.target_speed_mps, self.curve_limited_speed(obs.station_m, v, obs.target_speed_mps)
        )
        return min(st.accel_cap(v), max(-st.decel, st.speed_gain * (v_cmd - v)))

    def act(self, obs: Observation) -> Control:
        st = self.style
        step = st.jerk * self.dt_s
        self._accel_cmd += min(step, max(-step, self.desired_accel(obs) - self._accel_cmd))
        accel = self._accel_cmd + self._accel_noise.sample()
        throttle, brake = throttle_brake_for_accel(self.vehicle, obs.speed_mps, accel)
        if obs.target_speed_mps < 0.5 and obs.speed_mps < 0.5:
            # Hold the car at a stop instead of creeping.
            throttle, brake = 0.0, max(brake, 0.3)
        steering = self.steering(obs) + self._steer_noise.sample()
        return Control(steering, throttle, brake).clipped()
