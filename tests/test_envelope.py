"""The driver's envelope and the guard rules that keep a PB inside it."""

from dataclasses import replace

import numpy as np
import pytest
from test_neural_driver import OBS, FakePolicy

from ndst_app.analysis.metrics import Trace, drive_metrics
from ndst_app.drivers.envelope import CURVATURE_EDGES_PER_M, DriverEnvelope
from ndst_app.drivers.guard_rules import GUARD_RULES, rule_counts, rules_of
from ndst_app.drivers.neural import GuardConfig, NeuralDriver
from ndst_app.sim.track import load_track


def cruising_driver(top_mps: float = 22.0, n: int = 2000) -> DriverEnvelope:
    """A driver who cruised at 15-22 m/s on a straight and took a 100 m arc at 12 m/s."""
    speed = np.concatenate([np.linspace(15.0, top_mps, n), np.full(200, 12.0)])
    target = np.concatenate([np.full(n, top_mps), np.full(200, 20.0)])
    ax = np.concatenate([np.full(n, 0.3), np.full(200, -1.5)])
    ay = np.concatenate([np.zeros(n), np.full(200, 1.44)])
    k = np.concatenate([np.zeros(n), np.full(200, 0.01)])
    return DriverEnvelope.measure(speed, target, ax, ay, k)


def test_envelope_measures_top_speed_overshoot_and_curve_speeds():
    env = cruising_driver()
    assert env.max_speed_mps == pytest.approx(22.0)
    assert env.overshoot_mps == pytest.approx(0.0)  # never above the target
    assert env.ay_max_mps2 == pytest.approx(1.44)
    assert len(env.curve_ay_mps2) == len(CURVATURE_EDGES_PER_M) + 1
    assert env.curve_ay_mps2[0] is None  # straight road: the top speed bounds it
    assert env.curve_ay_mps2[5] == pytest.approx(1.44)  # 0.008-0.016 1/m: 12 m/s on 100 m
    assert env.curve_ay_mps2[2] is None  # 500 m-1 km: never driven
    # Within a driven band the bound follows the curvature: the same accepted 1.44 m/s^2.
    tighter = env.curve_speed_mps(np.array([0.015]), 20.0)[0]
    assert tighter == pytest.approx(np.sqrt(1.44 / 0.015) * 1.03)
    # Never driven: the speed at which their own lateral limit would be reached.
    bound = env.curve_speed_mps(np.array([0.0018]), 20.0)[0]
    assert bound == pytest.approx(np.sqrt(1.44 / 0.0018) * 1.03)
    assert env.target_speed_mps(20.0) == pytest.approx(20.25)
    assert env.curve_ratio is None  # every curve row was at their lateral limit


def test_envelope_round_trips_through_the_card_and_rejects_bad_values():
    env = cruising_driver()
    assert DriverEnvelope.from_dict(env.to_dict()) == env
    bad = env.to_dict() | {"max_speed_mps": float("nan")}
    with pytest.raises(ValueError, match="max_speed_mps"):
        DriverEnvelope.from_dict(bad)
    with pytest.raises(ValueError, match="curve_ay_mps2"):
        DriverEnvelope.from_dict(env.to_dict() | {"curve_ay_mps2": [1.0]})


def test_the_done_message_says_what_the_guard_holds_the_pb_to():
    env = cruising_driver()
    text = env.limits_text()
    assert "at most 22.7 m/s" in text and "22.0 m/s, +3%" in text and "0.25 m/s above" in text
    assert "in curves" not in text  # no curve ratio measured: nothing said about it
    text = replace(env, curve_ratio=0.72).limits_text()
    assert "in curves at most 72% of the target" in text


def free_take_envelope() -> DriverEnvelope:
    """A free take: the set speed stays 20 m/s; the own stop trains with target 0."""
    speed = np.concatenate([np.linspace(0.0, 20.0, 400), np.full(1600, 19.5), np.zeros(100)])
    recorded = np.full(len(speed), 20.0)
    taught = recorded.copy()
    taught[-100:] = 0.0
    zeros = np.zeros(len(speed))
    return DriverEnvelope.measure(speed, recorded, zeros, zeros, zeros, taught_target_mps=taught)


def test_a_target_the_take_never_taught_reads_as_the_nearest_it_did():
    env = free_take_envelope()
    assert env.taught_target_mps == (0.0, 20.0)
    assert env.taught_error_mps == pytest.approx((0.0, 20.0))
    # Cruising under a target of 30: the PB is asked as at the take's 20.
    assert env.pb_target_mps(19.5, 30.0) == pytest.approx(20.0)
    # From standstill too; a target it knew stands.
    assert env.pb_target_mps(0.0, 30.0) == pytest.approx(20.0)
    assert env.pb_target_mps(10.0, 15.0) == pytest.approx(15.0)
    # Past the target by more than it ever was: as far past as it was taught (0 here).
    assert env.pb_target_mps(19.0, 18.0) == pytest.approx(19.0)
    # The driver gets the clamped target, the guard keeps the real one.
    d = make_driver([0.0, 0.3, 0.0], [0.0, 0.8, 0.0], env)
    d.act(replace(OBS, speed_mps=19.5, target_speed_mps=30.0))
    assert d.policy.seen_target == pytest.approx(20.0)
    d = make_driver([0.0, 0.3, 0.0], [0.0, 0.8, 0.0], env, use_envelope=False)
    d.act(replace(OBS, speed_mps=19.5, target_speed_mps=30.0))
    assert d.policy.seen_target == 30.0


def test_taught_ranges_round_trip_and_an_old_card_reads_targets_as_they_are():
    env = free_take_envelope()
    assert DriverEnvelope.from_dict(env.to_dict()) == env
    old = {k: v for k, v in env.to_dict().items() if not k.startswith("taught")}
    assert DriverEnvelope.from_dict(old).pb_target_mps(19.5, 30.0) == 30.0
    for bad in ([20.0], [20.0, 0.0], [0.0, float("inf")], "0-20"):
        with pytest.raises(ValueError, match="taught_target_mps"):
            DriverEnvelope.from_dict(env.to_dict() | {"taught_target_mps": bad})


def test_curves_ahead_start_braking_where_the_drivers_own_decel_needs_it():
    track = load_track("circuit-test")
    env = cruising_driver()
    stations = np.arange(0.0, track.length_m, 10.0)
    bounds = np.array([env.curves_ahead_mps(track, s, 20.0, 20.0) for s in stations])
    k = np.abs(track.curvature_at(stations))
    # In an arc the bound is the speed of the driver's accepted lateral acceleration there,
    # on long straights it is higher.
    arc = k > 0.004
    assert np.all(bounds[arc] <= np.sqrt(1.44 / k[arc]) * 1.03 + 1e-6)
    assert bounds.max() > 20.0


def test_a_driver_who_slows_for_curves_as_such_is_held_to_it_in_curves_the_take_lacked():
    # 300 m arcs at 15 of a 20 m/s target (0.75 m/s^2: grip is not why), a 100 m arc at 15.8.
    n = 200
    speed = np.concatenate([np.full(n, 20.0), np.full(n, 15.0), np.full(n, 15.8)])
    target = np.full(3 * n, 20.0)
    k = np.concatenate([np.zeros(n), np.full(n, 1 / 300), np.full(n, 0.01)])
    ay = speed**2 * k
    env = DriverEnvelope.measure(speed, target, np.zeros(3 * n), ay, k)
    assert env.curve_ratio == pytest.approx(0.75)
    # The paper's 550 m arcs, never driven: 75 % of the target, not the lateral limit's 39 m/s.
    arc = env.curve_speed_mps(np.array([1 / 550]), 20.0)[0]
    assert arc == pytest.approx(0.75 * 20.0 * 1.03)
    assert env.curve_speed_mps(np.array([1 / 550]), 30.0)[0] == pytest.approx(0.75 * 30 * 1.03)
    # Radii over 1 km are road, not curves.
    assert env.curve_speed_mps(np.array([1 / 1500]), 20.0)[0] > 30.0
    assert DriverEnvelope.from_dict(env.to_dict()) == env


def test_the_curve_ratio_is_each_curves_slowest_point_not_its_exit_or_a_new_target():
    # Three 200 m curves taken at 12 of a 15 m/s target (0.8; 0.72 m/s^2, grip is not why),
    # each left speeding up while still in the curve; then a curve entered 2 s after the
    # target fell from 25 to 15, at 20 m/s and still braking when it ends.
    hz = 20
    lap_v, lap_t, lap_k, lap_ax = [], [], [], []

    def part(seconds, v0, v1, target, k):
        n = int(seconds * hz)
        lap_v.append(np.linspace(v0, v1, n))
        lap_t.append(np.full(n, target))
        lap_k.append(np.full(n, k))
        lap_ax.append(np.full(n, (v1 - v0) / seconds))

    for _ in range(3):
        part(10, 15, 12, 15, 0.0)  # braking for the curve on the straight
        part(8, 12, 12, 15, 0.005)
        part(3, 12, 15, 15, 0.005)  # the exit: already at the target in the curve
    part(10, 25, 25, 25, 0.0)
    part(2, 25, 22, 15, 0.0)
    part(4, 22, 19, 15, 0.005)
    v, t, k, ax = (np.concatenate(x) for x in (lap_v, lap_t, lap_k, lap_ax))
    env = DriverEnvelope.measure(v, t, ax, v * v * k, k)
    assert env.curve_ratio == pytest.approx(0.8)


def make_driver(bdm, pb, env, **guard):
    return NeuralDriver(FakePolicy(bdm, pb), envelope=env, guard=GuardConfig(**guard))


def test_above_the_target_it_respected_the_pb_falls_back_to_the_bdm_then_coasts():
    env = cruising_driver(top_mps=30.0)
    d = make_driver([0.0, 0.3, 0.0], [0.0, 0.8, 0.0], env)
    # Below the bound minus the approach band: the PB's throttle stands.
    assert d.act(replace(OBS, speed_mps=19.5)).throttle == pytest.approx(0.8)
    # Within the band: no more than the BDM's.
    assert d.act(replace(OBS, speed_mps=20.2)).throttle == pytest.approx(0.3)
    assert rules_of(d.last["guard"]) == ["target_speed"]
    # Past the bound by more than coast_above_mps: no throttle at all.
    u = d.act(replace(OBS, speed_mps=21.2))
    assert u.throttle == 0.0
    # Further: it brakes.
    assert d.act(replace(OBS, speed_mps=23.0)).brake > 0.02
    assert d.rule_counts["target_speed"] == 3


def test_past_a_curve_s_bound_the_throttle_is_cut_at_once():
    d = make_driver([0.0, 0.25, 0.0], [0.0, 0.5, 0.0], cruising_driver(top_mps=30.0))
    in_curve = replace(OBS, speed_mps=17.2, target_speed_mps=20.0)
    # The curve bound (17.0 here): 0.2 m/s past it no throttle, not even the BDM's.
    d.envelope_speed = lambda obs: (17.0, "curve_speed")
    assert d.act(in_curve).throttle == 0.0
    assert rules_of(d.last["guard"]) == ["curve_speed"]
    # Just under it the BDM's throttle stands, as under any bound.
    assert d.act(replace(in_curve, speed_mps=16.9)).throttle == pytest.approx(0.25)
    # The other bounds keep coast_above_mps of room with the BDM's throttle.
    d.envelope_speed = lambda obs: (17.0, "target_speed")
    assert d.act(in_curve).throttle == pytest.approx(0.25)
    d = make_driver([0.0, 0.25, 0.0], [0.0, 0.5, 0.0], cruising_driver(), curve_coast_above_mps=0.5)
    d.envelope_speed = lambda obs: (17.0, "curve_speed")
    assert d.act(in_curve).throttle == pytest.approx(0.25)


def test_above_the_drivers_top_speed_the_pb_cannot_push_on():
    env = cruising_driver(top_mps=22.0)
    d = make_driver([0.0, 0.2, 0.0], [0.0, 0.9, 0.0], env)
    u = d.act(replace(OBS, speed_mps=22.6, target_speed_mps=30.0))
    assert u.throttle == pytest.approx(0.2)
    assert rules_of(d.last["guard"]) == ["top_speed"]


def test_without_an_envelope_or_with_it_switched_off_nothing_changes():
    env = cruising_driver()
    for d in (
        make_driver([0, 0.3, 0], [0, 0.8, 0], None),
        make_driver([0, 0.3, 0], [0, 0.8, 0], env, use_envelope=False),
    ):
        assert d.act(replace(OBS, speed_mps=25.0)).throttle == pytest.approx(0.8)
        assert d.last["guard"] == 0.0


def test_a_pb_that_holds_the_car_at_a_standstill_is_overruled_by_a_bdm_that_would_go():
    d = make_driver([0.0, 0.4, 0.02], [0.0, 0.0, 0.38], None)
    standing = replace(OBS, speed_mps=0.0, target_speed_mps=20.0)
    first = d.act(standing)
    assert first.brake > 0.3  # not yet: a person may pause
    for _ in range(25):
        u = d.act(standing)
    assert u.throttle == pytest.approx(0.4) and u.brake == 0.0
    assert "launch" in rules_of(d.last["guard"])
    # A creep (both pedals asked below zero: coasting) is no launch either.
    d = make_driver([0.0, 0.4, 0.02], [0.0, -0.2, -0.1], None)
    for _ in range(25):
        u = d.act(replace(standing, speed_mps=0.4))
    assert u.throttle == pytest.approx(0.4) and "launch" in rules_of(d.last["guard"])
    # Past launch_below_mps the PB drives again.
    d.act(replace(standing, speed_mps=2.5))
    assert "launch" not in rules_of(d.last["guard"])
    # A stop (target 0) is held.
    d = make_driver([0.0, 0.4, 0.02], [0.0, 0.0, 0.38], None)
    for _ in range(30):
        u = d.act(replace(standing, target_speed_mps=0.0))
    assert u.brake > 0.3
    # A PB that launches gently is its driver's style: left alone.
    d = make_driver([0.0, 0.4, 0.02], [0.0, 0.12, 0.0], None)
    for _ in range(30):
        u = d.act(standing)
    assert u.throttle == pytest.approx(0.12) and d.last["guard"] == 0.0


def test_with_the_pb_off_the_envelope_is_not_read_and_switching_on_mid_stop_still_launches():
    env = cruising_driver(top_mps=30.0)
    d = make_driver([0.0, 0.4, 0.02], [0.0, 0.0, 0.38], env)
    reads = []
    d.envelope_speed = lambda obs: reads.append(obs) or (30.9, "top_speed")
    d.set_pb(False)
    standing = replace(OBS, speed_mps=0.0, target_speed_mps=20.0)
    for _ in range(20):  # the weight fades out in 0.5 s (10 steps)
        d.act(standing)
    faded = len(reads)
    for _ in range(20):  # then nothing reads the envelope
        u = d.act(standing)
    assert faded <= 11 and len(reads) == faded
    assert u.throttle == pytest.approx(0.4) and d.last["guard"] == 0.0
    d.set_pb(True)  # at a standstill: the launch clock starts again, and the rule acts
    for _ in range(30):
        u = d.act(standing)
    assert len(reads) == faded + 30 and u.throttle == pytest.approx(0.4)
    assert "launch" in rules_of(d.last["guard"])


def test_a_pb_asking_a_throttle_too_small_to_roll_is_no_launch():
    # Throttle 0.026 and brake -0.027 (a "pedal" of 0.053 if the negative brake counted).
    standing = replace(OBS, speed_mps=0.0, target_speed_mps=20.0)
    d = make_driver([0.0, 0.406, 0.025], [0.0, 0.026, -0.027], None)
    for _ in range(25):
        u = d.act(standing)
    assert u.throttle == pytest.approx(0.406) and "launch" in rules_of(d.last["guard"])
    # Above launch_pedal but the car does not roll: after launch_still_s the rule acts too.
    d = make_driver([0.0, 0.406, 0.025], [0.0, 0.07, 0.0], None)
    for _ in range(int(3.0 / 0.05)):
        u = d.act(standing)
    assert u.throttle == pytest.approx(0.07)
    for _ in range(25):
        u = d.act(standing)
    assert u.throttle == pytest.approx(0.406) and "launch" in rules_of(d.last["guard"])


def test_a_pb_asking_throttle_under_a_firm_brake_is_no_launch():
    """The post-process cancels the throttle under a brake above firm_brake, so throttle 0.63
    with brake 0.46 is a brake, not +0.17 of pedal: the rule acts after launch_after_s and
    goes on acting while the car rolls, instead of letting go at 0.3 m/s and waiting 4 s."""
    standing = replace(OBS, speed_mps=0.0, target_speed_mps=18.0)
    d = make_driver([0.0, 0.395, -0.03], [0.0, 0.628, 0.46], None)
    for _ in range(25):
        u = d.act(standing)
    assert u.throttle == pytest.approx(0.628) and u.brake == 0.0
    assert "launch" in rules_of(d.last["guard"])
    for v in (0.35, 1.0, 1.9):
        u = d.act(replace(standing, speed_mps=v))
        assert u.throttle == pytest.approx(0.628) and "launch" in rules_of(d.last["guard"])
    # Under firm_brake the pedal is throttle - brake, as before: 0.3 - 0.1 launches gently.
    d = make_driver([0.0, 0.395, -0.03], [0.0, 0.3, 0.1], None)
    for _ in range(30):
        u = d.act(standing)
    assert u.throttle == pytest.approx(0.3) and d.last["guard"] == 0.0


def test_with_an_envelope_a_pb_creeping_far_under_the_target_is_overruled_too():
    env = cruising_driver(top_mps=30.0)  # never above a target; top speed 30 m/s
    creep = replace(OBS, speed_mps=4.0, target_speed_mps=20.0)
    d = make_driver([0.0, 0.4, 0.02], [0.0, -0.1, 0.06], env)
    for _ in range(25):
        u = d.act(creep)
    assert u.throttle == pytest.approx(0.4) and "launch" in rules_of(d.last["guard"])
    # At half the target it is no creep: the PB may coast or brake as its driver did.
    d = make_driver([0.0, 0.4, 0.02], [0.0, -0.1, 0.06], env)
    for _ in range(25):
        u = d.act(replace(creep, speed_mps=10.5))
    assert u.throttle == 0.0 and d.last["guard"] == 0.0
    # Where the envelope asks for less (a curve ahead), half of that bound is the line.
    d = make_driver([0.0, 0.4, 0.02], [0.0, -0.1, 0.06], env)
    d.track = load_track("circuit-test")
    k = np.abs(d.track.curvature_at(np.arange(0.0, d.track.length_m, 5.0)))
    apex = float(np.argmax(k) * 5.0)
    bound, rule = d.envelope_speed(replace(creep, station_m=apex))
    assert rule == "curve_speed" and bound < 20.0
    for _ in range(25):
        d.act(replace(creep, station_m=apex, speed_mps=0.6 * bound))
    assert "launch" not in rules_of(d.last["guard"])
    # The paper's PB (no envelope) keeps the standstill rule only.
    d = make_driver([0.0, 0.4, 0.02], [0.0, -0.1, 0.06], None)
    for _ in range(25):
        u = d.act(creep)
    assert d.last["guard"] == 0.0


def test_metrics_count_each_rule_from_the_guard_mask():
    masks = np.array([0, 1 << 4, (1 << 4) | (1 << 6), 0, 1 << 6], float)
    counts = rule_counts(masks)
    assert counts["target_speed"] == 2 and counts["launch"] == 2 and counts["steering"] == 0
    assert set(counts) == set(GUARD_RULES)
    n = len(masks)
    z = np.zeros(n)
    trace = Trace(
        t_s=np.arange(n) * 0.05,
        speed_mps=np.full(n, 10.0),
        ax_mps2=z,
        ay_mps2=z,
        station_m=np.arange(n) * 0.5,
        lateral_offset_m=z,
        target_speed_mps=np.full(n, 10.0),
        steering=z,
        throttle=z,
        brake=z,
        guard=masks,
    )
    m = drive_metrics(trace)
    assert m["guard_interventions"] == 3  # steps, however many rules acted in one
    assert m["guard_rules"]["launch"] == 2


def test_overshoot_ignores_the_seconds_after_a_target_drop():
    # At 30, the target drops to 15: 8 s above it while braking, then on target.
    n = 400
    target = np.concatenate([np.full(n, 30.0), np.full(n, 15.0)])
    speed = np.concatenate([np.full(n, 30.0), np.linspace(30, 15, 160), np.full(n - 160, 15.0)])
    env = DriverEnvelope.measure(speed, target, np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n))
    assert env.overshoot_mps == pytest.approx(0.0, abs=1e-9)
    # Above the target where it did not just drop: that is the driver's overshoot.
    over = DriverEnvelope.measure(speed + 1.0, target, *(np.zeros(2 * n),) * 3)
    assert over.overshoot_mps == pytest.approx(1.0)


def progress_take(n: int = 600) -> tuple[np.ndarray, ...]:
    """A driver far below a 30 m/s target on a clear road at 6-20 m/s, pedal 0.18-0.24;
    the same speeds braking for a curve ahead (not clear: must not count); and 20-25 m/s
    where they lifted off a third of the time."""
    rng = np.random.default_rng(0)
    v = np.concatenate([np.linspace(6.0, 20.0, n), np.linspace(6.0, 20.0, n), np.full(n, 22.0)])
    target = np.full(len(v), 30.0)
    pedal = np.concatenate(
        [
            rng.uniform(0.18, 0.24, n),
            np.full(n, -0.3),  # braking for the curve ahead
            np.where(np.arange(n) % 3 == 0, 0.0, 0.2),
        ]
    )
    clear = np.concatenate([np.full(n, np.inf), np.full(n, 12.0), np.full(n, np.inf)])
    return v, target, pedal, clear


def test_the_progress_pedal_is_the_drivers_least_pedal_far_below_the_target_on_a_clear_road():
    v, target, pedal, clear = progress_take()
    env = cruising_driver(top_mps=30.0).with_progress(v, target, pedal, clear)
    bands = ("0-5", "5-10", "10-15", "15-20", "20-25", "25-30", "30-35", "35-40", "40-")
    floors = dict(zip(bands, env.progress_pedal, strict=True))
    # The curve approach's braking does not count: the clear rows' 10th percentile.
    for band in ("5-10", "10-15", "15-20"):
        assert 0.18 <= floors[band] <= 0.19
    assert floors["0-5"] == 0.0  # the launch is the launch rule's
    assert floors["20-25"] == 0.0  # they lifted off there: no bound
    assert floors["25-30"] == 0.0  # never driven there
    assert env.progress_floor(12.0, 30.0, np.inf) == pytest.approx(floors["10-15"])
    # Near the target (within progress_gap_mps), or a curve ahead: no bound.
    assert env.progress_floor(27.5, 30.0, np.inf) == 0.0
    assert env.progress_floor(12.0, 30.0, 25.0) == 0.0
    # Below the top speed counts, not the target: a driver whose top was 20 m/s.
    slow = cruising_driver(top_mps=20.0).with_progress(v, target, pedal, clear)
    assert slow.progress_floor(18.0, 30.0, np.inf) == 0.0
    assert slow.progress_floor(12.0, 30.0, np.inf) > 0.18
    # An old card has none; the card keeps it; a bad value is refused by name.
    assert cruising_driver().progress_floor(12.0, 30.0, np.inf) == 0.0
    assert DriverEnvelope.from_dict(env.to_dict()) == env
    with pytest.raises(ValueError, match="progress_pedal"):
        DriverEnvelope.from_dict(env.to_dict() | {"progress_pedal": [0.2]})
    with pytest.raises(ValueError, match="progress_pedal"):
        DriverEnvelope.from_dict(env.to_dict() | {"progress_pedal": [1.5] * 9})
    assert "keeps at least the throttle you kept" in env.limits_text()


def progress_driver(pb_throttle: float, bdm=(0.0, 0.3, 0.0)) -> NeuralDriver:
    floors = (0.0, 0.2, 0.2, 0.2, 0.2) + (0.0,) * 4
    env = replace(cruising_driver(top_mps=30.0), progress_pedal=floors)
    d = make_driver(list(bdm), [0.0, pb_throttle, 0.0], env)
    d.track = load_track("straight-10km")
    return d


def test_far_below_the_target_on_a_clear_road_the_pb_keeps_at_least_its_drivers_pedal():
    d = progress_driver(0.07)
    far = replace(OBS, speed_mps=15.0, target_speed_mps=30.0, station_m=100.0)
    assert d.act(far).throttle == pytest.approx(0.2)
    assert rules_of(d.last["guard"]) == ["progress"]
    # A PB asking more keeps its own pedal.
    assert progress_driver(0.6).act(far).throttle == pytest.approx(0.6)
    # Near the target it may lift as its driver did.
    assert d.act(replace(far, speed_mps=27.5)).throttle == pytest.approx(0.07)
    # A BDM braking firmly, or a curve ahead, wins.
    braking = progress_driver(0.07, bdm=(0.0, 0.0, 0.3))
    assert braking.act(far).throttle == 0.0 and "progress" not in rules_of(braking.last["guard"])
    d.track = load_track("circuit-test")
    k = np.abs(d.track.curvature_at(np.arange(0.0, d.track.length_m, 5.0)))
    before_apex = float(np.argmax(k) * 5.0) - 40.0
    assert d.act(replace(far, station_m=before_apex)).throttle <= 0.07
    assert "progress" not in rules_of(d.last["guard"])
    # Without the road ahead the rule cannot tell a clear road: it does not act.
    d.track = None
    assert d.act(far).throttle == pytest.approx(0.07)


def test_a_pb_that_gives_up_on_a_straight_reaches_its_drivers_speeds_and_no_further():
    """Step the car: a PB holding 0.07 of throttle stalls far below the target; with its
    driver's pedal of 0.2 kept far below it, it drives on, never above target - gap."""
    from ndst_app.config import VehicleConfig
    from ndst_app.sim import vehicle

    def run(d: NeuralDriver) -> list[float]:
        cfg, state, speeds = VehicleConfig(), vehicle.initial_state(0.0, 0.0, 0.0, 8.0), []
        for i in range(int(60 / 0.05)):
            obs = replace(
                OBS,
                frame=i,
                speed_mps=state.speed_mps,
                station_m=state.x_m,
                target_speed_mps=30.0,
            )
            state = vehicle.step(cfg, state, d.act(obs), 0.05)
            speeds.append(state.speed_mps)
        return speeds

    plain = progress_driver(0.07)
    plain.envelope = replace(plain.envelope, progress_pedal=None)
    stalled, kept = run(plain), run(progress_driver(0.07))
    assert max(stalled[-100:]) < 20.0
    assert min(kept[-100:]) > max(stalled[-100:]) + 3.0
    assert max(kept) < 30.0 - 3.0 + 0.5


def held_take(level_mps: float, ax_mps2: float = 0.0, n: int = 1200) -> tuple[np.ndarray, ...]:
    """60 s under a steady 20 m/s target on a clear road: a keyboard saw-tooth of +-0.6 m/s
    about `level_mps` (or a steady `ax_mps2` from it), after 15 s held under a target of 10
    as far under it (so the seconds after the target rose must not count)."""
    t = np.arange(n) * 0.05
    v = level_mps + 0.6 * np.sin(np.pi * t) + ax_mps2 * t
    ax = 0.6 * np.pi * np.cos(np.pi * t) + ax_mps2
    before = 300
    speed = np.concatenate([np.full(before, 10.0 - 20.0 + level_mps), v])
    target = np.concatenate([np.full(before, 10.0), np.full(n, 20.0)])
    accel = np.concatenate([np.zeros(before), ax])
    return speed, target, accel, np.full(before + n, np.inf)


def test_a_driver_who_held_their_speed_under_the_target_is_held_to_their_own_level():
    env = cruising_driver(top_mps=30.0)
    kept_under = env.with_own_offset(*held_take(18.0))
    # The 99th percentile of speed - target where they held it: the saw-tooth's top, -1.4.
    assert kept_under.own_offset_mps == pytest.approx(-1.4, abs=0.05)
    assert kept_under.target_speed_mps(20.0) == pytest.approx(20.0 - 1.4 + 0.25, abs=0.05)
    assert kept_under.own_level_mps(20.0) == pytest.approx(18.6, abs=0.05)
    text = kept_under.limits_text()
    assert "at least 1.1" in text and "under a target" in text and "1.4" in text
    assert "own level -1.4 m/s" in kept_under.describe()
    # At the target, over it, or never holding a speed (still accelerating toward a target
    # they never reached): no own level, the overshoot rule as before.
    assert env.with_own_offset(*held_take(20.0)).own_offset_mps is None
    assert env.with_own_offset(*held_take(21.0)).own_offset_mps is None
    climbing = env.with_own_offset(*held_take(10.0, ax_mps2=0.12))
    assert climbing.own_offset_mps is None
    assert climbing.target_speed_mps(20.0) == pytest.approx(20.25)
    # A take shorter than the averaging window: nothing to measure, and no error.
    short = [a[:140] for a in held_take(18.0)]
    assert env.with_own_offset(*short).own_offset_mps is None
    # Rows with a curve ahead asking for less than the target say nothing about it.
    speed, target, ax, clear = held_take(18.0)
    curvy = env.with_own_offset(speed, target, ax, np.full(len(speed), 5.0))
    assert curvy.own_offset_mps is None
    # The card keeps it; an old card has none; a bad value is refused by name.
    assert DriverEnvelope.from_dict(kept_under.to_dict()) == kept_under
    old = kept_under.to_dict()
    del old["own_offset_mps"]
    assert DriverEnvelope.from_dict(old).own_offset_mps is None
    for bad in (0.5, float("nan"), "x"):
        with pytest.raises(ValueError, match="own_offset_mps"):
            DriverEnvelope.from_dict(kept_under.to_dict() | {"own_offset_mps": bad})


def test_above_its_drivers_own_level_under_the_target_the_pb_cannot_push_on():
    env = replace(cruising_driver(top_mps=30.0), own_offset_mps=-1.5)
    d = make_driver([0.0, 0.3, 0.0], [0.0, 0.8, 0.0], env)
    at = replace(OBS, target_speed_mps=20.0)
    # Under the driver's own level (18.75 with the margin) the PB's throttle stands ...
    assert d.act(replace(at, speed_mps=18.0)).throttle == pytest.approx(0.8)
    # ... above it no more than the BDM's, and past it by coast_above_mps none: the PB keeps
    # the 1.5 m/s under the target its driver kept, not the target itself.
    assert d.act(replace(at, speed_mps=19.0)).throttle == pytest.approx(0.3)
    assert d.act(replace(at, speed_mps=19.5)).throttle == 0.0
    assert rules_of(d.last["guard"]) == ["target_speed"]
    # Far below counts from the driver's own level: 3 m/s under 18.5, not under 20.
    floors = (0.0, 0.2, 0.2, 0.2, 0.2) + (0.0,) * 4
    slow = replace(env, progress_pedal=floors)
    assert slow.progress_floor(16.0, 20.0, np.inf) == 0.0
    assert slow.progress_floor(15.0, 20.0, np.inf) == pytest.approx(0.2)


def fast_stretch(top_mps: float, then_ax_mps2: float, n_up: int = 400) -> tuple[np.ndarray, ...]:
    """A take's fastest stretch: 20 s at 0.3 m/s^2 up to `top_mps` under a 29 m/s target,
    then 10 s at `then_ax_mps2` (braking for a curve, or holding the speed reached)."""
    up = np.linspace(top_mps - 6.0, top_mps, n_up)
    after = top_mps + then_ax_mps2 * np.arange(1, 201) / 20.0
    speed = np.concatenate([up, after])
    target = np.full(len(speed), 29.0)
    ax = np.concatenate([np.full(n_up, 0.3), np.full(200, then_ax_mps2)])
    return speed, target, ax


def test_a_fastest_stretch_cut_short_sets_the_top_speed_to_where_the_driver_was_heading():
    # A driver who keeps 1.5 m/s under the target (own level 27.5), still accelerating at
    # 25 m/s when a curve made them brake: the top-speed bound is the 27.5 they were heading for.
    base = replace(cruising_driver(top_mps=25.0), own_offset_mps=-1.5)
    cut = base.with_aim(*fast_stretch(25.0, -1.0))
    assert cut.aimed_speed_mps == pytest.approx(27.5)
    assert cut.top_speed_mps() == pytest.approx(27.5 * 1.03)
    assert "still accelerating toward" in cut.limits_text() and "27.5" in cut.limits_text()
    assert "heading for 27.5" in cut.describe()
    # Reached their level (within aim_margin_mps of it) and held it: their fastest stands.
    held = base.with_aim(*fast_stretch(26.8, 0.0))
    assert held.aimed_speed_mps is None
    assert held.top_speed_mps() == pytest.approx(base.top_speed_mps())
    # Coasting into their fastest (not accelerating): a speed they chose, not one cut short.
    speed, target, ax = fast_stretch(25.0, -1.0)
    assert base.with_aim(speed, target, np.where(ax > 0, 0.05, ax)).aimed_speed_mps is None
    # A driver who kept to the target is heading for the target itself.
    to_target = replace(base, own_offset_mps=None).with_aim(*fast_stretch(25.0, -1.0))
    assert to_target.aimed_speed_mps == pytest.approx(29.0)


def test_the_aim_window_stays_inside_the_run_of_the_fastest_row():
    base = replace(cruising_driver(top_mps=25.0), own_offset_mps=-1.5)
    speed, target, ax = fast_stretch(25.0, -1.0)
    top = int(np.argmax(speed))
    # The fastest row opens a new run (a second session starting at speed): no row of its
    # run shows the driver accelerating there, so nothing says the stretch was cut short.
    runs = np.where(np.arange(len(speed)) < top, 0, 1)
    assert base.with_aim(speed, target, ax, runs).aimed_speed_mps is None
    assert base.with_aim(speed, target, ax, np.zeros(len(speed), int)).aimed_speed_mps == (
        pytest.approx(27.5)
    )


def test_the_aimed_speed_round_trips_and_an_old_card_keeps_the_fastest_as_the_top():
    cut = replace(cruising_driver(top_mps=25.0), own_offset_mps=-1.5).with_aim(
        *fast_stretch(25.0, -1.0)
    )
    assert DriverEnvelope.from_dict(cut.to_dict()) == cut
    old = cut.to_dict()
    del old["aimed_speed_mps"]
    assert DriverEnvelope.from_dict(old).aimed_speed_mps is None
    for bad in (-1.0, float("nan"), "27", True):
        with pytest.raises(ValueError, match="aimed_speed_mps"):
            DriverEnvelope.from_dict(cut.to_dict() | {"aimed_speed_mps": bad})


def test_a_pb_whose_drivers_fastest_stretch_was_cut_short_may_go_on_to_their_level():
    cut = replace(cruising_driver(top_mps=25.0), own_offset_mps=-1.5).with_aim(
        *fast_stretch(25.0, -1.0)
    )
    on_straight = replace(OBS, speed_mps=26.0, target_speed_mps=29.0)
    assert make_driver([0.0, 0.2, 0.0], [0.0, 0.9, 0.0], cut).act(on_straight).throttle == (
        pytest.approx(0.9)
    )
    # Past the level they were heading for, the target's bound holds it as before.
    d = make_driver([0.0, 0.2, 0.0], [0.0, 0.9, 0.0], cut)
    assert d.act(replace(on_straight, speed_mps=28.6)).throttle == 0.0
    assert rules_of(d.last["guard"]) == ["target_speed"]


def test_beyond_a_cut_short_fastest_stretch_the_pb_keeps_its_drivers_acceleration_to_their_level():
    """Step the car on straight-10km at a 29 m/s target: the driver kept 1.5 m/s under it and
    was cut short at 25 m/s still accelerating at 0.3 m/s^2. A PB that fades to 0.1 of
    throttle there is carried on to 1 m/s under the level they were heading for, no further."""
    from ndst_app.config import VehicleConfig
    from ndst_app.sim import vehicle

    cut = replace(cruising_driver(top_mps=25.0), own_offset_mps=-1.5).with_aim(
        *fast_stretch(25.0, -1.0)
    )
    assert cut.aim_accel_mps2 == pytest.approx(0.3)
    at = replace(OBS, speed_mps=25.5, target_speed_mps=29.0, station_m=100.0)
    assert cut.progress_accel_mps2(25.5, 29.0, np.inf) == pytest.approx(0.3)
    # From the speeds of its last 5 s of acceleration (25 - 0.3 x 5 = 23.5) ...
    assert cut.progress_accel_mps2(24.0, 29.0, np.inf) == pytest.approx(0.3)
    assert cut.progress_accel_mps2(23.4, 29.0, np.inf) == 0.0  # below: its pedal floor's
    assert cut.progress_accel_mps2(26.6, 29.0, np.inf) == 0.0  # within 1 m/s of the level
    assert cut.progress_accel_mps2(25.5, 29.0, 26.0) == 0.0  # a curve ahead asks for less
    assert cut.progress_accel_mps2(25.5, 20.0, np.inf) == 0.0  # a lower target's level
    d = make_driver([0.0, 0.1, 0.0], [0.0, 0.1, 0.0], cut)
    d.track = load_track("straight-10km")
    pedal = vehicle.throttle_brake_for_accel(VehicleConfig(), 25.5, 0.3)[0]
    assert d.act(at).throttle == pytest.approx(pedal) and pedal > 0.1
    assert rules_of(d.last["guard"]) == ["progress"]

    def run(driver: NeuralDriver) -> list[float]:
        cfg, state, speeds = VehicleConfig(), vehicle.initial_state(0.0, 0.0, 0.0, 25.0), []
        for i in range(int(60 / 0.05)):
            obs = replace(at, frame=i, speed_mps=state.speed_mps, station_m=state.x_m)
            state = vehicle.step(cfg, state, driver.act(obs), 0.05)
            speeds.append(state.speed_mps)
        return speeds

    carried = run(d)
    assert min(carried[-200:]) > 26.0 and max(carried) < 29.0 - 1.5 - 1.0 + 0.2
    # An older card (no aimed speed) leaves the PB its own pedal, and it fades.
    old = make_driver([0.0, 0.1, 0.0], [0.0, 0.1, 0.0], replace(cut, aimed_speed_mps=None))
    old.track = d.track
    assert old.act(at).throttle == pytest.approx(0.1)
    assert max(run(old)[-200:]) < 25.0


def approach_take(ax_mps2: float = 0.5, ramps: int = 2) -> tuple[np.ndarray, ...]:
    """`held_take(18.0)` (a saw-tooth of 17.4-18.6 under a steady 20 m/s target), then
    `ramps` times back from 15 m/s to the bottom of that band at `ax_mps2`, as after a
    slow lorry, each followed by 20 s of the saw-tooth again."""
    speed, target, ax, clear = held_take(18.0)
    parts = [(speed, target, ax)]
    tooth = held_take(18.0)
    for _ in range(ramps):
        up = np.arange(15.0, 17.4, ax_mps2 * 0.05) if ax_mps2 > 0 else np.full(100, 15.0)
        parts.append((up, np.full(len(up), 20.0), np.full(len(up), ax_mps2)))
        parts.append(tuple(a[300:700] for a in tooth[:3]))
    speed, target, ax = (np.concatenate(p) for p in zip(*parts, strict=True))
    return speed, target, ax, np.full(len(speed), np.inf)


def test_a_keyboard_drivers_held_band_and_approach_are_measured_where_they_held_and_pressed():
    base = cruising_driver(top_mps=30.0)
    speed, target, ax, clear = approach_take()
    env = base.with_own_offset(speed, target, ax, clear).with_approach(speed, target, ax, clear)
    # The band's bottom: the 5th percentile of speed - target where they held it, 17.4 - 20.
    assert env.hold_low_mps == pytest.approx(-2.6, abs=0.05)
    # Below it, from 3 m/s under their level (18.6): the acceleration they had there.
    assert env.approach_accel_mps2 == pytest.approx(0.5)
    assert env.below_hold_band(17.3, 20.0) and not env.below_hold_band(17.5, 20.0)
    assert env.approach_done(18.6, 20.0) and not env.approach_done(18.5, 20.0)
    assert env.approach_accel_mps2_at(16.0, 20.0, np.inf) == pytest.approx(0.5)
    assert env.approach_accel_mps2_at(18.0, 20.0, np.inf) == pytest.approx(0.5)
    assert env.approach_accel_mps2_at(15.5, 20.0, np.inf) == 0.0  # far below: the pedal floor's
    assert env.approach_accel_mps2_at(18.62, 20.0, np.inf) == 0.0  # where the approach ends
    assert env.approach_accel_mps2_at(16.0, 20.0, 17.0) == 0.0  # a curve ahead asks for less
    # The level an approach heads for is never above the fastest they drove or aimed at.
    slow_top = replace(env, max_speed_mps=17.0)
    assert slow_top.approach_level_mps(20.0) == pytest.approx(17.0)
    # Letting it roll back up is holding a speed, not an approach: the band reaches down to
    # the roll and nothing is under it. Too short a take measures nothing.
    roll = approach_take(0.05)
    rolled = base.with_own_offset(*roll).with_approach(*roll)
    assert rolled.hold_low_mps < -4.0 and rolled.approach_accel_mps2 is None
    short = [a[:140] for a in (speed, target, ax, clear)]
    assert env.with_approach(*short).hold_low_mps is None
    assert env.with_approach(*short).approach_accel_mps2 is None
    # The card keeps both; an old card has neither; a bad value is refused by name.
    assert DriverEnvelope.from_dict(env.to_dict()) == env
    old = env.to_dict()
    del old["hold_low_mps"], old["approach_accel_mps2"]
    assert DriverEnvelope.from_dict(old).approach_accel_mps2 is None
    for name, bad in (("hold_low_mps", float("nan")), ("approach_accel_mps2", -0.5)):
        with pytest.raises(ValueError, match=name):
            DriverEnvelope.from_dict(env.to_dict() | {name: bad})
    assert "approach" in env.describe() and "presses again" in env.limits_text()


def test_a_pb_that_eases_off_early_is_carried_on_its_approach_to_where_its_driver_let_go():
    """Step the car on straight-10km at a 20 m/s target from 15 m/s: the driver held a
    saw-tooth of 17.4-18.6 and came back up below it at 0.5 m/s^2. A PB whose pedal levels
    the car at 16.8 m/s is carried to the driver's level (the band's top, 18.6) and then left
    to its own pedal until the speed falls under the band again, as the driver pressed."""
    from ndst_app.config import VehicleConfig
    from ndst_app.sim import vehicle

    cfg = VehicleConfig()
    speed, target, ax, clear = approach_take()
    base = cruising_driver(top_mps=30.0).with_own_offset(speed, target, ax, clear)
    env = base.with_approach(speed, target, ax, clear)
    holds = vehicle.throttle_brake_for_accel(cfg, 16.8, 0.0)[0]
    at = replace(OBS, target_speed_mps=20.0, station_m=100.0)

    def run(
        envelope: DriverEnvelope, start_mps: float, pedal: float = holds
    ) -> tuple[list[float], int]:
        d = make_driver([0.0, pedal, 0.0], [0.0, pedal, 0.0], envelope)
        d.track = load_track("straight-10km")
        state, speeds = vehicle.initial_state(0.0, 0.0, 0.0, start_mps), []
        for i in range(int(90 / 0.05)):
            obs = replace(at, frame=i, speed_mps=state.speed_mps, station_m=state.x_m)
            state = vehicle.step(cfg, state, d.act(obs), 0.05)
            speeds.append(state.speed_mps)
        return speeds, d.rule_counts["progress"]

    carried, acted = run(env, 15.0)
    assert max(carried) > 18.5 and max(carried) < 18.6 + 0.25
    assert min(carried[-600:]) > 17.2 and acted > 0  # pressed again under the band
    # An older card (no approach measured): the PB levels where its pedal leaves it.
    alone, none = run(base, 15.0)
    assert max(alone) < 17.0 and none == 0
    # Inside the band from the start, a PB holding its own speed there is left alone.
    inside, untouched = run(env, 17.8, vehicle.throttle_brake_for_accel(cfg, 17.8, 0.0)[0])
    assert untouched == 0 and min(inside) > 17.7
