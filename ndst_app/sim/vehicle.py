"""Dynamic bicycle model of a front-wheel-drive mid-size sedan.

The car is a rigid body in the plane with one lumped tyre per axle. Each tyre makes a
longitudinal force (drive on the front axle, brakes on both) and a lateral force from its slip
angle on a saturating tanh curve; the two share a friction circle whose radius is mu times the
axle load (less per newton on a heavier axle), and the loads shift with longitudinal
acceleration. Aerodynamic drag, rolling resistance and an engine power limit complete the
longitudinal side. A slightly weaker front axle and a stability-first rear ABS make it a
forgiving, understeering road car. Below a few m/s slip angles are ill-conditioned, so the
state blends into a kinematic bicycle model there, which is also what stops and holds the car:
there is no reverse gear.

Everything is scalar `math` on purpose: the world steps several cars at 200 Hz in CPython."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ndst_app.config import VehicleConfig
from ndst_app.types import Control

G_MPS2 = 9.81
# Explicit Euler on the slip dynamics is stable at the blend speed up to about this step.
_MAX_SUBSTEP_S = 0.01
# A wheel's load never drops below this share of the weight, so its grip never reaches zero.
_MIN_AXLE_LOAD_SHARE = 0.05


@dataclass(frozen=True, slots=True)
class VehicleState:
    """The car at one instant; every quantity refers to the centre of gravity (CG)."""

    x_m: float  # world position of the CG
    y_m: float
    yaw_rad: float  # heading, counter-clockwise from +x, wrapped to [-pi, pi]
    vx_mps: float  # body-frame longitudinal velocity; < 0 only sliding backwards in a spin
    vy_mps: float  # body-frame lateral velocity, left positive
    yaw_rate_rps: float  # counter-clockwise positive
    steer_rad: float  # actual road-wheel angle, after the steering-rate limit
    ax_mps2: float = 0.0  # body-frame longitudinal acceleration of the CG over the last step
    ay_mps2: float = 0.0  # body-frame lateral acceleration of the CG, left positive

    @property
    def speed_mps(self) -> float:
        return math.hypot(self.vx_mps, self.vy_mps)


def initial_state(x_m: float, y_m: float, yaw_rad: float, speed_mps: float = 0.0) -> VehicleState:
    """A car driving straight ahead (or standing) at the given pose."""
    return VehicleState(x_m, y_m, yaw_rad, max(0.0, speed_mps), 0.0, 0.0, 0.0)


def _clip(v: float, lo: float, hi: float) -> float:
    # `v != v` is the cheap NaN test; infinities are caught by the bounds.
    return 0.0 if v != v else (lo if v < lo else (hi if v > hi else v))


def _axle_grips_n(cfg: VehicleConfig, ax_mps2: float) -> tuple[float, float]:
    """Front and rear friction-circle radii, with the load transfer that ax_mps2 causes."""
    weight = cfg.mass_kg * G_MPS2
    wheelbase = cfg.wheelbase_m
    transfer = cfg.mass_kg * ax_mps2 * cfg.cg_height_m / wheelbase
    static_f = weight * cfg.cg_to_rear_m / wheelbase
    static_r = weight - static_f
    # Tyres grip less per newton as the load grows, which softens lift-off and brake oversteer.
    k = cfg.tyre_load_sensitivity
    floor = _MIN_AXLE_LOAD_SHARE * weight
    fz_f = max(static_f - transfer, floor)
    fz_r = max(static_r + transfer, floor)
    grip_f = cfg.mu * cfg.front_grip_factor * fz_f * max(1.0 - k * (fz_f / static_f - 1.0), 0.5)
    grip_r = cfg.mu * fz_r * max(1.0 - k * (fz_r / static_r - 1.0), 0.5)
    return grip_f, grip_r


def _drive_force_n(cfg: VehicleConfig, throttle: float, vx_mps: float) -> float:
    # Constant force (traction, gearing) up to the speed where the power limit takes over.
    return throttle * min(cfg.max_drive_force_n, cfg.max_power_w / max(vx_mps, 0.1))


def _resistance_n(cfg: VehicleConfig, speed_mps: float) -> float:
    """Drag plus rolling resistance when driving straight at speed_mps."""
    return cfg.drag_coeff_nps2pm2 * speed_mps * speed_mps + cfg.rolling_resistance * (
        cfg.mass_kg * G_MPS2
    )


def _brake_forces_n(cfg: VehicleConfig, brake: float) -> tuple[float, float]:
    brake_n = brake * cfg.max_brake_force_n
    return brake_n * cfg.brake_front_share, brake_n * (1.0 - cfg.brake_front_share)


def _tyre(fx_n: float, stiffness_npr: float, slip_rad: float, grip_n: float) -> tuple[float, float]:
    """Longitudinal and lateral force of one axle inside its friction circle of radius grip_n."""
    fx_n = _clip(fx_n, -grip_n, grip_n)
    # tanh: slope stiffness_npr at small slip, saturating at the full grip.
    fy_n = -grip_n * math.tanh(stiffness_npr * slip_rad / grip_n)
    total = math.hypot(fx_n, fy_n)
    if total > grip_n:
        # Shrink both like an ABS/traction control would, so braking hard still steers a bit.
        k = grip_n / total
        return fx_n * k, fy_n * k
    return fx_n, fy_n


def step(cfg: VehicleConfig, state: VehicleState, control: Control, dt_s: float) -> VehicleState:
    """The state dt_s later with the control held (pure). Bad input is clipped (NaN -> 0).

    Steps longer than 10 ms are split so the explicit integration stays stable.
    """
    if not dt_s > 0.0:
        return state
    steering = _clip(control.steering, -1.0, 1.0)
    throttle = _clip(control.throttle, 0.0, 1.0)
    brake = _clip(control.brake, 0.0, 1.0)
    n = math.ceil(dt_s / _MAX_SUBSTEP_S)
    for _ in range(n):
        state = _substep(cfg, state, steering, throttle, brake, dt_s / n)
    return state


def _substep(
    cfg: VehicleConfig, st: VehicleState, steering: float, throttle: float, brake: float, dt: float
) -> VehicleState:
    m = cfg.mass_kg
    a = cfg.cg_to_front_m
    wheelbase = cfg.wheelbase_m
    b = wheelbase - a
    vx, vy, r = st.vx_mps, st.vy_mps, st.yaw_rate_rps
    speed = math.hypot(vx, vy)

    max_slew = cfg.steer_rate_radps * dt
    delta = st.steer_rad + _clip(steering * cfg.max_steer_rad - st.steer_rad, -max_slew, max_slew)
    cos_d, sin_d = math.cos(delta), math.sin(delta)

    # Load transfer from the previous step's ax avoids an algebraic loop; it lags by one step.
    grip_f, grip_r = _axle_grips_n(cfg, st.ax_mps2)
    brake_f, brake_r = _brake_forces_n(cfg, brake)
    drive_n = _drive_force_n(cfg, throttle, vx)
    drag_n = cfg.drag_coeff_nps2pm2 * speed
    roll_n = cfg.rolling_resistance * m * G_MPS2

    lo, hi = cfg.kinematic_blend_low_mps, cfg.kinematic_blend_high_mps
    w = _clip((speed - lo) / (hi - lo), 0.0, 1.0)

    if w < 1.0:
        # Kinematic bicycle: the rear axle does not slip, so r = vx tan(delta) / L, vy = b r.
        # Only the tyres can impose that, so vy and r approach it no faster than the grip
        # allows: a slow slide after a spin dies out at about mu g instead of in one step.
        max_dv = (grip_f + grip_r) / m * dt
        if vx >= 0.0:
            kx = _clip(drive_n - brake_f, -grip_f, grip_f) * cos_d + max(-brake_r, -grip_r)
            # There is no reverse gear: brakes and rolling resistance stop the car and hold it.
            vx_k = max(vx + (kx - drag_n * vx - roll_n) / m * dt, 0.0)
        else:
            vx_k = min(vx + max_dv, 0.0)  # the end of a backwards slide after a spin
        r_k = max(vx_k, 0.0) * math.tan(delta) / wheelbase
        vy_k = vy + _clip(b * r_k - vy, -max_dv, max_dv)
        max_dr = (a * grip_f + b * grip_r) / cfg.yaw_inertia_kgm2 * dt
        r_k = r + _clip(r_k - r, -max_dr, max_dr)
    if w > 0.0:
        # Brakes and rolling resistance oppose the wheels' rolling, backwards only in a spin.
        rolling = _clip(vx * 2.0, -1.0, 1.0)
        # abs(vx): a tyre rolling backwards straight makes no side force.
        slip_f = math.atan2(vy + a * r, abs(vx)) - delta
        slip_r = math.atan2(vy - b * r, abs(vx))
        fx_f, fy_f = _tyre(
            drive_n - brake_f * rolling, cfg.cornering_stiffness_front_npr, slip_f, grip_f
        )
        # Rear ABS regulates for stability (select-low): cornering first, braking what is left.
        fy_r = -grip_r * math.tanh(cfg.cornering_stiffness_rear_npr * slip_r / grip_r)
        rear_x_max = math.sqrt(max(grip_r * grip_r - fy_r * fy_r, 0.0))
        fx_r = _clip(-brake_r * rolling, -rear_x_max, rear_x_max)
        front_y = fx_f * sin_d + fy_f * cos_d
        force_x = fx_f * cos_d - fy_f * sin_d + fx_r - drag_n * vx - roll_n * rolling
        force_y = front_y + fy_r - drag_n * vy
        vx_d = vx + (force_x / m + r * vy) * dt
        vy_d = vy + (force_y / m - r * vx) * dt
        r_d = r + (a * front_y - b * fy_r) / cfg.yaw_inertia_kgm2 * dt
        if w < 1.0:
            vx_d = w * vx_d + (1.0 - w) * vx_k
            vy_d = w * vy_d + (1.0 - w) * vy_k
            r_d = w * r_d + (1.0 - w) * r_k
    else:
        vx_d, vy_d, r_d = vx_k, vy_k, r_k

    yaw = st.yaw_rad + r_d * dt
    if yaw > math.pi:
        yaw -= 2.0 * math.pi
    elif yaw < -math.pi:
        yaw += 2.0 * math.pi
    cos_y, sin_y = math.cos(yaw), math.sin(yaw)
    return VehicleState(
        st.x_m + (vx_d * cos_y - vy_d * sin_y) * dt,
        st.y_m + (vx_d * sin_y + vy_d * cos_y) * dt,
        yaw,
        vx_d,
        vy_d,
        r_d,
        delta,
        # Real CG accelerations in the rotating body frame, so a steady circle gives v^2 / R.
        (vx_d - vx) / dt - r * vy,
        (vy_d - vy) / dt + r * vx,
    )


def max_accel_mps2(cfg: VehicleConfig, speed_mps: float) -> float:
    """Full-throttle longitudinal acceleration on a straight at speed_mps."""
    m = cfg.mass_kg
    resistance = _resistance_n(cfg, speed_mps)
    engine = (_drive_force_n(cfg, 1.0, speed_mps) - resistance) / m
    # The front axle unloads as the car accelerates; a few fixed-point passes settle it.
    traction = engine
    for _ in range(4):
        traction = (_axle_grips_n(cfg, traction)[0] - resistance) / m
    return min(engine, traction)


def throttle_brake_for_accel(
    cfg: VehicleConfig, speed_mps: float, accel_mps2: float
) -> tuple[float, float]:
    """(throttle, brake) that give accel_mps2 on a straight at speed_mps; one of them is 0.

    The inverse of the longitudinal model (drag, rolling resistance, power limit, brake split
    and friction limits), so a scripted driver can follow an acceleration profile without an
    integral term. Requests beyond the car's ability return full throttle or full brake.
    """
    speed = max(0.0, speed_mps)
    force_n = cfg.mass_kg * accel_mps2 + _resistance_n(cfg, speed)
    if force_n >= 0.0:
        available = _drive_force_n(cfg, 1.0, speed)
        return _clip(force_n / available, 0.0, 1.0), 0.0
    grip_f, grip_r = _axle_grips_n(cfg, accel_mps2)
    need = -force_n
    full_f, full_r = _brake_forces_n(cfg, 1.0)
    # Brake force is piecewise linear in the pedal: each axle saturates at its grip.
    pedal_f, pedal_r = grip_f / full_f, grip_r / full_r  # pedal at which each axle saturates
    first = min(pedal_f, pedal_r)
    if need <= first * (full_f + full_r):
        brake = need / (full_f + full_r)
    elif pedal_f < pedal_r:
        brake = (need - grip_f) / full_r
    else:
        brake = (need - grip_r) / full_f
    return 0.0, _clip(brake, 0.0, 1.0)


def wheel_positions(cfg: VehicleConfig, state: VehicleState) -> tuple[tuple[float, float], ...]:
    """World (x, y) of the four tyre contact points: FL, FR, RL, RR."""
    c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
    half = 0.5 * cfg.track_width_m
    corners = (
        (cfg.cg_to_front_m, half),
        (cfg.cg_to_front_m, -half),
        (-cfg.cg_to_rear_m, half),
        (-cfg.cg_to_rear_m, -half),
    )
    return tuple((state.x_m + c * px - s * py, state.y_m + s * px + c * py) for px, py in corners)
