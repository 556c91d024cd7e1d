"""Physics checks of the bicycle model: step it at the world's 200 Hz and compare with numbers a
mid-size sedan should show. Run with -s to see the measured figures."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from ndst_app.config import VehicleConfig
from ndst_app.sim.vehicle import (
    VehicleState,
    initial_state,
    max_accel_mps2,
    step,
    throttle_brake_for_accel,
    wheel_positions,
)
from ndst_app.types import Control

DT_S = 0.005
CONTROL_SUBSTEPS = 10  # the world decides at 20 Hz and steps physics 10 times in between
CFG = VehicleConfig()
G_MPS2 = 9.81


def drive(state: VehicleState, control: Control, seconds: float) -> VehicleState:
    for _ in range(round(seconds / DT_S)):
        state = step(CFG, state, control, DT_S)
    return state


def speed_hold(state: VehicleState, target_mps: float, steering: float) -> Control:
    """A proportional speed controller through the inverse longitudinal model."""
    throttle, brake = throttle_brake_for_accel(CFG, state.speed_mps, target_mps - state.speed_mps)
    return Control(steering, throttle, brake)


def hold_speed_and_steer(
    state: VehicleState, target_mps: float, steering: float, seconds: float
) -> tuple[VehicleState, list[VehicleState]]:
    trace = []
    for i in range(round(seconds / DT_S)):
        if i % CONTROL_SUBSTEPS == 0:
            control = speed_hold(state, target_mps, steering)
        state = step(CFG, state, control, DT_S)
        trace.append(state)
    return state, trace


def fit_circle_radius_m(trace: list[VehicleState]) -> float:
    """Least-squares (Kasa) circle through the CG path: the radius the car really drove."""
    x = np.array([s.x_m for s in trace])
    y = np.array([s.y_m for s in trace])
    design = np.column_stack([x, y, np.ones_like(x)])
    (d, e, f), *_ = np.linalg.lstsq(design, -(x * x + y * y), rcond=None)
    return math.sqrt(d * d / 4 + e * e / 4 - f)


def kinematic_cg_radius_m(steer_rad: float) -> float:
    """Radius of the CG path of a kinematic bicycle (rear axle without slip)."""
    return math.hypot(CFG.cg_to_rear_m, CFG.wheelbase_m / math.tan(steer_rad))


def is_finite(s: VehicleState) -> bool:
    return math.isfinite(
        s.x_m + s.y_m + s.yaw_rad + s.vx_mps + s.vy_mps + s.yaw_rate_rps + s.steer_rad
        + s.ax_mps2 + s.ay_mps2
    )  # fmt: skip


def test_standstill_stays_put():
    state = initial_state(1.0, 2.0, 0.3)
    for control in (Control(0.0, 0.0, 0.0), Control(0.5, 0.0, 1.0), Control(-1.0, 0.2, 1.0)):
        end = drive(state, control, 2.0)
        assert (end.x_m, end.y_m, end.yaw_rad) == pytest.approx((1.0, 2.0, 0.3))
        assert end.speed_mps == 0.0


def test_zero_to_100_kmh():
    state, t_s = initial_state(0.0, 0.0, 0.0), 0.0
    while state.vx_mps < 100 / 3.6 and t_s < 30.0:
        state = step(CFG, state, Control(0.0, 1.0, 0.0), DT_S)
        t_s += DT_S
    print(f"0-100 km/h: {t_s:.2f} s")
    assert 7.0 <= t_s <= 12.0
    assert state.y_m == pytest.approx(0.0) and state.yaw_rad == pytest.approx(0.0)


def test_max_accel_matches_full_throttle():
    for speed in (0.0, 10.0, 30.0):
        state = step(CFG, initial_state(0.0, 0.0, 0.0, speed), Control(0.0, 1.0, 0.0), DT_S)
        state = drive(state, Control(0.0, 1.0, 0.0), 0.1)  # let the load transfer settle
        assert state.ax_mps2 == pytest.approx(max_accel_mps2(CFG, state.vx_mps), rel=0.01)


def test_full_braking_from_30():
    state, t_s = initial_state(0.0, 0.0, 0.0, 30.0), 0.0
    while state.vx_mps > 0.0 and t_s < 30.0:
        state = step(CFG, state, Control(0.0, 0.0, 1.0), DT_S)
        t_s += DT_S
    decel = 30.0 / t_s
    print(f"braking from 30 m/s: mean {decel:.2f} m/s^2, stopped in {state.x_m:.1f} m")
    assert 7.0 <= decel <= 10.0
    stopped = drive(state, Control(0.0, 0.0, 1.0), 2.0)
    assert stopped.vx_mps == 0.0 and stopped.x_m == pytest.approx(state.x_m)


def test_top_speed():
    state = drive(initial_state(0.0, 0.0, 0.0), Control(0.0, 1.0, 0.0), 300.0)
    later = drive(state, Control(0.0, 1.0, 0.0), 10.0)
    print(f"top speed: {later.vx_mps:.2f} m/s")
    assert 38.0 <= later.vx_mps <= 60.0
    assert later.vx_mps == pytest.approx(state.vx_mps, abs=0.1)


def test_coasting_from_30():
    state = drive(initial_state(0.0, 0.0, 0.0, 30.0), Control(0.0, 0.0, 0.0), 1.0)
    decel = 30.0 - state.vx_mps
    print(f"coasting at 30 m/s: {decel:.3f} m/s^2")
    assert 0.2 <= decel <= 1.0


def test_low_speed_circle_is_kinematic():
    steering = 0.5
    state, _ = hold_speed_and_steer(initial_state(0.0, 0.0, 0.0), 3.0, steering, 10.0)
    state, trace = hold_speed_and_steer(state, 3.0, steering, 15.0)
    radius = fit_circle_radius_m(trace)
    expected = kinematic_cg_radius_m(steering * CFG.max_steer_rad)
    print(f"3 m/s circle: radius {radius:.2f} m, kinematic {expected:.2f} m")
    # The blend of the two models leaves a little speed error here; the path is what counts.
    assert state.speed_mps == pytest.approx(3.0, rel=0.05)
    assert radius == pytest.approx(expected, rel=0.10)


def test_steady_circle_ay_is_v2_over_r():
    state, _ = hold_speed_and_steer(initial_state(0.0, 0.0, 0.0, 15.0), 15.0, 0.1, 6.0)
    state, trace = hold_speed_and_steer(state, 15.0, 0.1, 4.0)
    radius = fit_circle_radius_m(trace)
    v2_over_r = state.speed_mps**2 / radius
    print(f"15 m/s circle: radius {radius:.1f} m, ay {state.ay_mps2:.3f}, v^2/R {v2_over_r:.3f}")
    assert state.ay_mps2 == pytest.approx(v2_over_r, rel=0.02)
    # A sedan understeers: the circle is wider than the kinematic one.
    assert radius > kinematic_cg_radius_m(0.1 * CFG.max_steer_rad)


def test_lateral_acceleration_saturates_near_mu_g():
    state, max_ay, max_slip = initial_state(0.0, 0.0, 0.0, 25.0), 0.0, 0.0
    for i in range(round(12.0 / DT_S)):
        steering = min(0.25, 0.025 * i * DT_S)  # ramp 0 -> 0.25 over 10 s, then hold
        if i % CONTROL_SUBSTEPS == 0:
            control = speed_hold(state, 25.0, steering)
        state = step(CFG, state, Control(steering, control.throttle, control.brake), DT_S)
        max_ay = max(max_ay, abs(state.ay_mps2))
        max_slip = max(max_slip, abs(math.atan2(state.vy_mps, state.vx_mps)))
    mu_g = CFG.mu * G_MPS2
    print(f"lateral limit at 25 m/s: {max_ay:.2f} m/s^2 = {max_ay / mu_g:.3f} mu g")
    assert 0.8 * mu_g <= max_ay <= 1.05 * mu_g
    assert max_slip < 0.15  # it understeers wide; it does not spin
    assert is_finite(state)


def test_steering_rate_limit():
    limit = CFG.steer_rate_radps * DT_S
    state = initial_state(0.0, 0.0, 0.0, 10.0)
    for command in (1.0, -1.0):
        for _ in range(round(2.0 * CFG.max_steer_rad / CFG.steer_rate_radps / DT_S) + 10):
            new = step(CFG, state, Control(command, 0.0, 0.0), DT_S)
            assert abs(new.steer_rad - state.steer_rad) <= limit + 1e-12
            state = new
        assert state.steer_rad == pytest.approx(command * CFG.max_steer_rad)


def test_positive_steering_turns_left():
    for steering in (0.1, -0.1):
        state = drive(initial_state(0.0, 0.0, 0.0, 10.0), Control(steering, 0.0, 0.0), 1.0)
        sign = math.copysign(1.0, steering)
        assert sign * state.yaw_rad > 0.0 and sign * state.yaw_rate_rps > 0.0
        assert sign * state.ay_mps2 > 0.0 and sign * state.y_m > 0.0


def test_throttle_brake_for_accel_round_trip():
    for accel in (1.0, -3.0):
        throttle, brake = throttle_brake_for_accel(CFG, 20.0, accel)
        assert min(throttle, brake) == 0.0
        state = initial_state(0.0, 0.0, 0.0, 20.0)
        for _ in range(20):  # one second of 20 Hz decisions
            throttle, brake = throttle_brake_for_accel(CFG, state.vx_mps, accel)
            state = drive(state, Control(0.0, throttle, brake), CONTROL_SUBSTEPS * DT_S)
        print(f"asked {accel:+.1f} m/s^2, got {state.vx_mps - 20.0:+.3f} m/s^2")
        assert state.vx_mps - 20.0 == pytest.approx(accel, rel=0.05)
        assert state.ax_mps2 == pytest.approx(accel, rel=0.05)
    assert throttle_brake_for_accel(CFG, 20.0, 50.0) == (1.0, 0.0)
    assert throttle_brake_for_accel(CFG, 20.0, -50.0) == (0.0, 1.0)


def test_long_step_is_split():
    start = initial_state(0.0, 0.0, 0.0)
    coarse, fine = start, start
    for _ in range(40):
        coarse = step(CFG, coarse, Control(0.3, 1.0, 0.0), 0.05)
        fine = drive(fine, Control(0.3, 1.0, 0.0), 0.05)
    assert (coarse.x_m, coarse.y_m, coarse.vx_mps) == pytest.approx(
        (fine.x_m, fine.y_m, fine.vx_mps), rel=0.02
    )


def test_bad_input_is_clipped():
    state = initial_state(0.0, 0.0, 0.0, 20.0)
    nan, inf = float("nan"), float("inf")
    for control in (Control(nan, nan, nan), Control(inf, inf, -inf), Control(-7.0, 3.0, -2.0)):
        state = drive(state, control, 1.0)
        assert is_finite(state)
        assert abs(state.steer_rad) <= CFG.max_steer_rad
        assert 0.0 <= state.speed_mps <= 70.0
    # NaN steering counts as straight ahead, NaN pedals as released.
    straight = drive(initial_state(0.0, 0.0, 0.0, 20.0), Control(nan, nan, nan), 1.0)
    coasting = drive(initial_state(0.0, 0.0, 0.0, 20.0), Control(0.0, 0.0, 0.0), 1.0)
    assert straight == coasting


def test_one_hour_of_random_inputs():
    rng = random.Random(1234)
    state, steps_left = initial_state(0.0, 0.0, 0.0), 0
    max_speed = max_acc = 0.0
    min_vx = math.inf
    for _ in range(round(3600.0 / DT_S)):
        if steps_left == 0:
            # Mostly gentle steering so the car also reaches high speed; sometimes anything.
            wild = rng.random() < 0.3
            steering = rng.uniform(-1.0, 1.0) if wild else rng.gauss(0.0, 0.03)
            pedal = rng.random()
            throttle = min(1.0, 2.0 * rng.random()) if pedal < 0.7 else 0.0
            brake = rng.random() if pedal > 0.85 else 0.0
            control = Control(steering, throttle, brake)
            steps_left = round(rng.uniform(0.1, 2.0) / DT_S)
        steps_left -= 1
        state = step(CFG, state, control, DT_S)
        assert is_finite(state)
        max_speed = max(max_speed, state.speed_mps)
        min_vx = min(min_vx, state.vx_mps)
        max_acc = max(max_acc, abs(state.ax_mps2), abs(state.ay_mps2))
    print(f"random hour: max speed {max_speed:.1f} m/s, max |a| {max_acc:.1f}, min vx {min_vx:.1f}")
    assert 35.0 <= max_speed <= 70.0
    # Spins happen; even then only the tyres and drag push the car, nothing fictitious.
    assert max_acc < 1.2 * CFG.mu * G_MPS2


def test_wheel_positions():
    a, b, half = CFG.cg_to_front_m, CFG.cg_to_rear_m, CFG.track_width_m / 2
    wheels = wheel_positions(CFG, initial_state(10.0, 5.0, 0.0))
    expected = [(10 + a, 5 + half), (10 + a, 5 - half), (10 - b, 5 + half), (10 - b, 5 - half)]
    # Flattened: pytest.approx compares numbers and flat sequences, not nested tuples.
    assert [c for w in wheels for c in w] == pytest.approx([c for w in expected for c in w])
    front_left = wheel_positions(CFG, initial_state(0.0, 0.0, math.pi / 2))[0]
    assert front_left == pytest.approx((-half, a))
