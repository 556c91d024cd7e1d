"""Frozen configuration dataclasses. Units are in the field names; one comment per field."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class VehicleConfig:
    """A mid-size sedan (the paper's Ford Fusion, mass and steering from the NDST paper)."""

    mass_kg: float = 1600.0  # with driver; the paper's model is about 1410 kg dry
    yaw_inertia_kgm2: float = 2600.0  # about m * a * b for a sedan
    wheelbase_m: float = 2.85  # front to rear axle
    cg_to_front_m: float = 1.25  # centre of gravity to front axle (front-heavy, like a sedan)
    cg_height_m: float = 0.55  # for longitudinal load transfer
    max_steer_rad: float = 0.6458  # road-wheel angle at steering = +-1 (37 deg, the paper's)
    steer_rate_radps: float = 0.8  # road-wheel angle slew limit (about 1.5 turns/s at the wheel)
    mu: float = 0.9  # tyre-road friction coefficient
    cornering_stiffness_front_npr: float = 95000.0  # per axle, N per rad of slip
    cornering_stiffness_rear_npr: float = 110000.0  # per axle, N per rad of slip
    max_power_w: float = 110000.0  # engine power at the wheels (0-100 km/h in about 9 s)
    max_drive_force_n: float = 5500.0  # traction-limited launch force
    max_brake_force_n: float = 15000.0  # at brake = 1, before the friction limit
    brake_front_share: float = 0.75  # share of the brake force on the front axle
    front_grip_factor: float = 0.92  # front mu / mu, lost to lateral load transfer: understeer
    tyre_load_sensitivity: float = 0.3  # relative grip lost per relative axle load gained
    drag_coeff_nps2pm2: float = 0.63  # aerodynamic drag F = c * v^2, the paper's (top speed 54 m/s)
    rolling_resistance: float = 0.012  # rolling resistance coefficient (times m * g)
    kinematic_blend_low_mps: float = 1.5  # below this the kinematic model is used alone
    kinematic_blend_high_mps: float = 4.0  # above this the dynamic model is used alone
    length_m: float = 4.9  # body length, for drawing and the off-road test
    width_m: float = 1.85  # body width (track width for the wheels is a bit less)
    track_width_m: float = 1.6  # distance between left and right wheels

    @property
    def cg_to_rear_m(self) -> float:
        return self.wheelbase_m - self.cg_to_front_m


@dataclass(frozen=True)
class CameraConfig:
    """The forward camera, mounted like the paper's (1.75 m high, 0.05 rad down, 80 deg)."""

    width_px: int = 320  # rendered image width
    height_px: int = 160  # rendered image height
    hfov_deg: float = 80.0  # horizontal field of view
    height_m: float = 1.75  # lens height above the road
    pitch_down_rad: float = 0.05  # downward pitch of the optical axis
    forward_m: float = 0.5  # lens position ahead of the centre of gravity
    near_m: float = 0.3  # near clip plane
    far_m: float = 400.0  # far clip plane (what lies beyond is sky or fog colour)

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view, which is what pybullet's projection matrix takes."""
        half_h = math.tan(math.radians(self.hfov_deg) / 2.0) * self.height_px / self.width_px
        return math.degrees(2.0 * math.atan(half_h))

    @property
    def horizon_row_px(self) -> float:
        """Image row of the horizon on flat ground (above the centre because of the pitch)."""
        focal_px = (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        return self.height_px / 2.0 - focal_px * math.tan(self.pitch_down_rad)


@dataclass(frozen=True)
class WorldConfig:
    """Timing of the simulation loop."""

    control_hz: float = 20.0  # driver decisions and recorded rows per second
    physics_substeps: int = 10  # physics steps per control step (200 Hz at 20 Hz control)
    render: bool = True  # render the camera image each control step
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)  # the car
    camera: CameraConfig = field(default_factory=CameraConfig)  # its forward camera

    @property
    def dt_s(self) -> float:
        return 1.0 / self.control_hz

    @property
    def physics_dt_s(self) -> float:
        return self.dt_s / self.physics_substeps
