"""Human input without a browser: key ramps, gamepad and wheel mapping, the dead-man brake."""

import json

import pytest

from ndst_app.app.input import (
    CLOSED,
    HIDDEN,
    NOBODY,
    OK,
    STALE,
    WAITING,
    HumanInput,
    InputHub,
    InputStatus,
    KeyRamp,
    Keys,
    RampConfig,
    TimeoutConfig,
    adaptive_timeout,
    combine,
    gamepad_control,
    keys_from_codes,
    p95,
    parse_browser_input,
    steer_limit,
)
from ndst_app.app.joystick import JoystickConfig, axis_to_pedal, joystick_command
from ndst_app.config import VehicleConfig
from ndst_app.drivers.human import HumanDriver
from ndst_app.types import Control, Observation

DT = 0.05


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def message(seq, keys=(), hidden=False, ev_seq=0, ev_ms=0.0, gp=None):
    return json.dumps(
        {
            "seq": seq,
            "keys": list(keys),
            "gp": gp,
            "hidden": hidden,
            "ev_seq": ev_seq,
            "ev_ms": ev_ms,
            "ms": 1000.0 * seq,
        }
    )


def obs(speed=10.0):
    return Observation(0, 0.0, None, speed, speed, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20, 0, False, 0)


def test_keys_map_both_layouts():
    assert keys_from_codes(["KeyW", "KeyA"]) == Keys(throttle=True, left=True)
    assert keys_from_codes(["ArrowUp", "ArrowRight"]) == Keys(throttle=True, right=True)
    assert keys_from_codes(["Space"]).brake and keys_from_codes(["KeyS"]).brake
    assert not keys_from_codes(["KeyQ", "Enter"]).any


def test_held_steering_ramps_through_intermediate_values():
    ramp = KeyRamp()
    values = [ramp.update(Keys(left=True), DT, 5.0).steering for _ in range(12)]
    limit = steer_limit(5.0, RampConfig(), VehicleConfig())
    assert values == sorted(values)  # monotonic toward full left
    assert len({round(v, 6) for v in values}) >= 8  # analog, not -1/0/+1
    assert 0 < values[0] < 0.2 * limit
    assert values[-1] == pytest.approx(limit)
    back = [ramp.update(Keys(), DT, 5.0).steering for _ in range(10)]
    assert back == sorted(back, reverse=True) and back[-1] == 0.0
    assert 0 < back[2] < limit  # returns gradually, not at once


def test_counter_steer_is_faster_than_turning_in():
    cfg = RampConfig()
    a, b = KeyRamp(cfg), KeyRamp(cfg)
    for _ in range(10):
        a.update(Keys(left=True), DT, 5.0)
    before = a.steer_norm
    a.update(Keys(right=True), DT, 5.0)
    b.update(Keys(right=True), DT, 5.0)
    assert before - a.steer_norm > -b.steer_norm  # a moved further in one step


def test_steering_authority_shrinks_with_speed():
    cfg, v = RampConfig(), VehicleConfig()
    assert steer_limit(2.0, cfg, v) == 1.0  # full lock when slow (parking, hairpins)
    assert steer_limit(25.0, cfg, v) < 0.1  # a tap at speed is a lane change, not a spin
    # Full keyboard steering gives about the configured lateral acceleration.
    s = steer_limit(20.0, cfg, v)
    import math

    ay = 20.0**2 * math.tan(s * v.max_steer_rad) / v.wheelbase_m
    assert ay == pytest.approx(cfg.steer_ay_limit_mps2, rel=0.01)


def test_pedals_ramp_and_brake_wins():
    ramp = KeyRamp()
    thr = [ramp.update(Keys(throttle=True), DT, 10.0).throttle for _ in range(20)]
    assert thr[0] == pytest.approx(0.075) and thr[-1] == 1.0
    assert 5 <= sum(0 < t < 1 for t in thr) <= 15
    u = ramp.update(Keys(throttle=True, brake=True), DT, 10.0)
    assert u.brake > 0 and u.throttle < 1.0
    for _ in range(10):
        u = ramp.update(Keys(throttle=True, brake=True), DT, 10.0)
    assert u.throttle == 0.0 and u.brake == 1.0


def test_takeover_starts_from_the_command_in_force():
    cfg = RampConfig()
    ramp = KeyRamp(cfg)
    ramp.reset(Control(0.02, 0.4, 0.0), speed_mps=20.0)
    u = ramp.update(Keys(throttle=True), DT, 20.0)
    # One return step from the autopilot's steering, not a jump to the centre.
    limit = steer_limit(20.0, cfg, VehicleConfig())
    assert u.steering == pytest.approx(0.02 - cfg.steer_return_per_s * DT * limit)
    assert u.throttle == pytest.approx(0.475)


def test_gamepad_mapping_dead_zone_and_sign():
    cfg, v = RampConfig(), VehicleConfig()
    still = gamepad_control((0.05, 0.03, 0.0), 5.0, cfg, v)
    assert still == Control(0.0, 0.0, 0.0)
    right = gamepad_control((1.0, 0.5, 0.0), 5.0, cfg, v)
    assert right.steering == pytest.approx(-steer_limit(5.0, cfg, v))  # stick right = steer right
    assert 0.4 < right.throttle < 0.5
    assert gamepad_control((0.0, 0.0, 1.0), 5.0, cfg, v).brake == 1.0


def test_keys_and_gamepad_combine():
    keys = Control(0.1, 0.2, 0.0)
    pad = Control(-0.3, 0.6, 0.1)
    # Steering keys held: the keys steer; pedals take the larger value.
    assert combine(keys, pad, Keys(left=True)) == Control(0.1, 0.6, 0.1)
    assert combine(keys, pad, Keys(throttle=True)).steering == -0.3
    assert combine(keys, None, Keys()) == keys


def test_browser_messages_are_validated():
    m = parse_browser_input(message(3, ["KeyW", "KeyQ"], gp=[0.1, 0.2, 0.3]))
    assert m.codes == {"KeyW"} and m.gamepad == (0.1, 0.2, 0.3) and m.seq == 3
    for bad in ("nope", "[]", json.dumps({"keys": "KeyW"}), json.dumps({"gp": [1, 2]})):
        with pytest.raises(ValueError):
            parse_browser_input(bad)


@pytest.mark.parametrize(
    "hostile",
    [
        "[" * 200_000,  # deep nesting: refused by length before the parser recurses
        "[" * 3000 + "]" * 3000,  # nesting under the length limit still is not an object
        '{"seq": ' + "9" * 400 + "}",  # an integer no float holds
        '{"seq": 1, "gp": [' + "9" * 400 + ", 0, 0]}",
        '{"seq": ' + "9" * 5000 + "}",  # past Python's int digit limit
        json.dumps({"seq": 1, "keys": ["KeyW"] * 1000}),
        json.dumps({"seq": 1, "ev_ms": 1e308 * 10}),  # Infinity in JSON text
        '{"seq": NaN}',
    ],
)
def test_hostile_messages_are_rejected_not_raised_into_viser(hostile):
    with pytest.raises(ValueError):
        parse_browser_input(hostile)
    hub = InputHub(timeout_s=0.35, clock=Clock())
    hub.update(1, hostile)  # what viser's callback calls: counted, never raised
    assert hub.rejected == 1


def test_hub_reads_only_the_controller_and_goes_silent():
    clock = Clock()
    hub = InputHub(timeout_s=0.35, clock=clock)
    hub.update(1, message(1, ["KeyW"]))
    hub.update(2, message(1, ["KeyS"]))
    assert hub.reading() is None  # nobody in control yet
    hub.set_controller(1)
    assert hub.reading().keys.throttle
    hub.set_controller(2)
    assert hub.reading().keys.brake
    clock.t += 0.3
    assert hub.reading() is not None
    clock.t += 0.1  # 0.4 s without a heartbeat
    assert hub.reading() is None
    hub.update(2, message(2, ["KeyS"], hidden=True))
    assert hub.reading() is None  # a hidden tab cannot drive
    hub.update(2, message(3, []))
    assert hub.reading() is not None
    hub.update(2, "garbage")
    assert hub.rejected == 1
    hub.forget(2)
    assert hub.controller is None and hub.reading() is None


def test_hub_ignores_an_older_message():
    hub = InputHub(0.35, Clock())
    hub.set_controller(1)
    hub.update(1, message(5, ["KeyW"]))
    hub.update(1, message(4, []))
    assert hub.reading().keys.throttle


def test_dead_man_brakes_holds_steering_and_flags_silence():
    clock = Clock()
    hub = InputHub(0.35, clock)
    hub.set_controller(1)
    human = HumanInput(hub, DT)
    driver = HumanDriver(lambda o: human.command(o.speed_mps), silent_brake=0.6)
    for i in range(10):
        hub.update(1, message(i + 1, ["KeyW", "KeyA"]))
        clock.t += DT
        u = driver.act(obs(5.0))
    assert not driver.silent and u.throttle > 0.5 and u.steering > 0
    clock.t += 1.0  # the tab went away
    silent = driver.act(obs(5.0))
    assert driver.silent
    assert silent.throttle == 0.0 and silent.brake == 0.6
    assert silent.steering == pytest.approx(u.steering)
    # Back: the ramps start from rest, not from the throttle held before the silence.
    hub.update(1, message(99, ["KeyW"]))
    back = driver.act(obs(5.0))
    assert not driver.silent and back.throttle == pytest.approx(0.075)


def test_latency_is_measured_from_the_key_event():
    clock = Clock()
    hub = InputHub(0.35, clock)
    hub.set_controller(1)
    wall = [1000.0]
    human = HumanInput(hub, DT, wall_clock=lambda: wall[0])
    hub.update(1, message(1, [], ev_seq=0))
    human.command(0.0)
    hub.update(1, message(2, ["KeyW"], ev_seq=1, ev_ms=1000.0 * 1000.0 - 30.0))
    human.command(0.0)
    assert list(human.latencies_ms) == [pytest.approx(30.0)]


def test_joystick_axes():
    cfg = JoystickConfig()
    assert axis_to_pedal(-1.0, -1.0) == 0.0 and axis_to_pedal(1.0, -1.0) == 1.0
    assert axis_to_pedal(0.0, -1.0) == 0.5 and axis_to_pedal(0.5, 0.0) == 0.5
    axes = [0.5, 0.0, 0.0, 0.0, -1.0, 1.0]
    steer, throttle, brake = joystick_command(axes, cfg)
    assert steer == -0.5 and throttle == 1.0 and brake == 0.0
    assert joystick_command([0.02], cfg) == (0.0, 0.0, 0.0)  # missing axes read as released


# ----------------------------------------------------------------------------- adaptive timeout


def test_adaptive_timeout_floor_factor_and_ceiling():
    cfg = TimeoutConfig(floor_s=0.35, interval_factor=4.0, longest_factor=1.5, ceiling_s=3.0)
    assert adaptive_timeout([], cfg) == 0.35  # nothing measured yet: the floor
    assert adaptive_timeout([0.05] * 100, cfg) == 0.35  # a 20 Hz page: 4 x 50 ms < the floor
    assert adaptive_timeout([0.4] * 100, cfg) == pytest.approx(1.6)  # a page at 2.5 Hz
    # Six slow messages in a hundred set the p95; a single one counts as the longest.
    assert adaptive_timeout([0.05] * 94 + [0.5] * 6, cfg) == pytest.approx(2.0)
    assert adaptive_timeout([0.05] * 99 + [1.0], cfg) == pytest.approx(1.5)
    assert adaptive_timeout([0.4] * 99 + [1.8], cfg) == pytest.approx(2.7)
    assert adaptive_timeout([5.0] * 100, cfg) == 3.0  # never more than the ceiling
    # A floor asked for above the ceiling wins (`serve --input-timeout 5`).
    assert adaptive_timeout([0.05] * 100, TimeoutConfig(floor_s=5.0)) == 5.0
    assert p95([3.0, 1.0, 2.0]) == 3.0 and p95([1.0] * 19 + [9.0]) == 1.0


def test_hub_timeout_adapts_to_a_tab_whose_heartbeat_comes_late():
    clock = Clock()
    hub = InputHub(0.35, clock)
    hub.set_controller(1)
    assert hub.timeout_for(1) == 0.35
    # A page that can send only every 400 ms (its main thread held by software WebGL).
    for i in range(20):
        hub.update(1, message(i + 1, ["KeyW"]))
        clock.t += 0.4
    assert hub.timeout_for(1) == pytest.approx(1.6)
    assert hub.reading() is not None and hub.reading().keys.throttle  # late, not silent
    assert hub.status().kind == OK
    clock.t += 1.3  # 1.7 s since its last message: more than 4x its interval
    assert hub.reading() is None
    st = hub.status()
    assert (
        st.kind == STALE and st.quiet_s == pytest.approx(1.7) and st.timeout_s == pytest.approx(1.6)
    )


def test_hub_timeout_stays_tight_for_a_prompt_tab_and_ignores_hidden_gaps():
    clock = Clock()
    hub = InputHub(0.35, clock)
    hub.set_controller(1)
    for i in range(20):
        hub.update(1, message(i + 1, []))
        clock.t += 0.05
    assert hub.timeout_for(1) == 0.35
    # Hidden: the browser throttles its timers to 1 s; those gaps are not measured.
    for i in range(20, 30):
        hub.update(1, message(i + 1, [], hidden=True))
        clock.t += 1.0
    hub.update(1, message(31, []))
    assert hub.timeout_for(1) == 0.35
    clock.t += 0.4
    assert hub.reading() is None and hub.status().kind == STALE


def test_hub_says_which_silence_it_is():
    clock = Clock()
    hub = InputHub(TimeoutConfig(floor_s=0.35), clock)
    assert hub.status().kind == NOBODY
    hub.set_controller(1)
    assert hub.status().kind == WAITING  # no message from the page yet
    hub.update(1, message(1, []))
    st = hub.status()
    assert st.kind == OK and not st.pressed and not st.typing and st.focused
    hub.update(1, message(2, ["KeyW"], ev_seq=1, ev_ms=1.0))
    assert hub.status().pressed
    typing = json.loads(message(3, []))
    typing.update(typing=True, focus=True, ev_seq=1)
    hub.update(1, json.dumps(typing))
    assert hub.status().typing and hub.reading() is not None  # typing is not silence
    hub.update(1, message(4, [], hidden=True))
    assert hub.status().kind == HIDDEN
    hub.forget(1)  # its socket closed
    assert hub.status().kind == CLOSED and hub.reading() is None
    hub.set_controller(2)
    assert hub.status().kind == WAITING
    with pytest.raises(ValueError, match="positive"):
        InputHub(0.0, clock)


def test_the_hud_says_why_keys_do_not_reach_the_car():
    from ndst_app.app.texts import DRIVE_HINT, input_note

    # The first thing a new user reads is how to drive, not that the car brakes.
    assert input_note(InputStatus(WAITING)) == DRIVE_HINT
    assert input_note(InputStatus(OK)) == DRIVE_HINT
    assert input_note(InputStatus(OK, pressed=True)) == ""
    assert "Esc" in input_note(InputStatus(OK, typing=True, pressed=True))
    assert "click the road view" in input_note(InputStatus(OK, focused=False, pressed=True))
    assert "hidden" in input_note(InputStatus(HIDDEN))
    stale = input_note(InputStatus(STALE, quiet_s=1.7, timeout_s=1.6))
    assert "Dead-man stop" in stale and "1.7 s" in stale and "1.6 s" in stale
    assert "lost its connection" in input_note(InputStatus(CLOSED))
    assert "Take control" in input_note(InputStatus(NOBODY))
