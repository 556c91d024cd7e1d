"""What a PB trains on: the intended pedal, and the target as the person took it."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ndst_app.analysis.training_rows import (
    IntentConfig,
    excursion_rows,
    intended_pedals,
    segments,
    wait_rows,
)

DT = 0.05


def test_keyboard_pulses_become_their_average_and_smooth_commands_stay():
    t = np.arange(400) * DT
    pulses = ((t % 1.0) < 0.4).astype(float) * 0.6  # W held 0.4 s of every 1 s, ramp peak 0.6
    thr, brk = intended_pedals(t, pulses, np.zeros_like(t), 1.0)
    middle = slice(40, 360)
    assert thr[middle].mean() == pytest.approx(0.24, abs=0.01)
    assert thr[middle].max() - thr[middle].min() < 0.1  # the flicker is gone
    assert np.all(brk == 0)
    smooth = np.linspace(0.0, 0.5, 400)
    thr2, _ = intended_pedals(t, smooth, np.zeros_like(t), 1.0)
    assert np.max(np.abs(thr2[20:-20] - smooth[20:-20])) < 1e-9
    same, _ = intended_pedals(t, pulses, np.zeros_like(t), 0.0)
    assert np.array_equal(same, pulses)


def test_a_gap_in_time_starts_a_new_segment():
    t = np.concatenate([np.arange(10) * DT, 100 + np.arange(10) * DT])
    assert [(s.start, s.stop) for s in segments(t)] == [(0, 10), (10, 20)]
    throttle = np.concatenate([np.zeros(10), np.ones(10)])
    thr, _ = intended_pedals(t, throttle, np.zeros(20), 1.0)
    assert np.all(thr[:10] == 0) and np.all(thr[10:] == 1)  # nothing leaks across the gap


def test_a_free_drivers_stop_trains_as_target_zero_and_the_launch_keeps_its_target():
    # Cruise at 20 (throttle on), brake to a stop, wait 4 s on the brake, launch.
    cruise = 100
    speed = np.concatenate(
        [np.full(cruise, 20.0), np.linspace(20, 0, 80), np.zeros(80), np.linspace(0, 10, 60)]
    )
    n = len(speed)
    t = np.arange(n) * DT
    throttle = np.zeros(n)
    throttle[:cruise] = 0.3
    throttle[cruise + 160 :] = 0.8
    target = np.full(n, 20.0)
    waits = wait_rows(t, speed, throttle, target, IntentConfig())
    assert waits[cruise : cruise + 160].all()  # the approach and the standstill
    assert not waits[:cruise].any() and not waits[cruise + 160 :].any()
    # A guided stop (target 0) is left as it is: nothing to change.
    guided = target.copy()
    guided[cruise : cruise + 160] = 0.0
    assert not wait_rows(t, speed, throttle, guided, IntentConfig()).any()


def test_standing_at_the_start_before_the_first_throttle_is_a_wait():
    speed = np.concatenate([np.zeros(40), np.linspace(0, 8, 60)])
    throttle = np.concatenate([np.zeros(40), np.full(60, 0.7)])
    t = np.arange(100) * DT
    waits = wait_rows(t, speed, throttle, np.full(100, 20.0), IntentConfig())
    assert waits[:40].all() and not waits[40:].any()


def test_a_guided_stop_is_not_stretched_back_over_the_approach_zone():
    # Approach zone at 14 m/s coasting (no throttle), then the guided stop's target 0, the car
    # stands 3 s, the target rises to 20 and the driver reacts 0.25 s later.
    speed = np.concatenate([np.linspace(14, 8, 60), np.linspace(8, 0, 40), np.zeros(65)])
    target = np.concatenate([np.full(60, 14.0), np.zeros(100), np.full(5, 20.0)])
    throttle = np.zeros(len(speed))
    t = np.arange(len(speed)) * DT
    waits = wait_rows(t, speed, throttle, target, IntentConfig())
    assert not waits[:160].any()  # the approach followed its own target
    assert waits[160:].all()  # standing after the rise, before the throttle: a wait


def test_the_gaps_between_launch_taps_are_not_waits():
    # A calm driver taps W (0.4 s on, 0.6 s off) from standstill: the car crawls off slowly.
    n = 120
    t = np.arange(n) * DT
    throttle = ((t % 1.0) < 0.4).astype(float) * 0.5
    speed = np.minimum(0.02 * np.arange(n), 3.0)
    waits = wait_rows(t, speed, throttle, np.full(n, 20.0), IntentConfig())
    assert not waits.any()


def test_an_excursion_is_left_out_with_the_seconds_before_and_after():
    t = np.arange(600) * DT  # 30 s
    off = (t >= 10.0) & (t < 12.0)  # 2 s off the road
    marked = excursion_rows(t, off, before_s=3.0, after_s=2.0)
    expected = (t >= 7.0 - 1e-9) & (t <= 11.95 + 2.0 + 1e-9)
    assert np.array_equal(marked, expected)
    assert not excursion_rows(t, np.zeros_like(off), 3.0, 2.0).any()  # on the road: nothing
    assert np.array_equal(excursion_rows(t, off, 0.0, 0.0), off)


@settings(max_examples=60, deadline=None, database=None)
@given(
    st.lists(st.booleans(), min_size=1, max_size=200),
    st.floats(0.0, 5.0),
    st.floats(0.0, 5.0),
)
def test_excursion_rows_mark_exactly_the_rows_near_an_off_road_row(off, before_s, after_s):
    off = np.array(off)
    t = np.arange(len(off)) * DT
    marked = excursion_rows(t, off, before_s, after_s)
    for k in range(len(t)):
        dt = t[off] - t[k]  # > 0: the car leaves the road later
        near = bool(np.any((dt >= 0) & (dt <= before_s)) or np.any((dt <= 0) & (-dt <= after_s)))
        assert marked[k] == near


def test_intent_config_rejects_negative_excursion_margins():
    with pytest.raises(ValueError, match="excursion_before_s"):
        IntentConfig(excursion_before_s=-1.0)
