"""The scripted drivers: lane keeping, curve speed and the styles, calibrated on the paper."""

import numpy as np
import pytest

from ndst_app.config import WorldConfig
from ndst_app.drivers.noise import CorrelatedNoise
from ndst_app.drivers.scripted import PRESETS, ScriptedDriver, parse_style
from ndst_app.recording import StopRule, run_drive
from ndst_app.sim.targets import ConstantTarget
from ndst_app.sim.track import load_track
from ndst_app.sim.world import World

PHYSICS_ONLY = WorldConfig(render=False)


def trace_of(track_name, style, target, seconds, seed=0, start_station=0.0, noise=None):
    t = load_track(track_name)
    w = World(t, PHYSICS_ONLY, profiles=[ConstantTarget(target)])
    w.reset(0, station_m=start_station)
    d = ScriptedDriver(t, parse_style(style) if isinstance(style, str) else style, seed=seed)
    obs, rows = w.observe(0), []
    while obs.t_s < seconds and not w.at_end():
        u = d.act(obs)
        rows.append(obs)
        if noise is not None:
            u = type(u)(u.steering + noise.sample(), u.throttle, u.brake)
        obs = w.step([u])[0]
    return t, rows


def dist_to(rows, speed):
    hit = next((o for o in rows if o.speed_mps >= speed), None)
    return None if hit is None else hit.progress_m


@pytest.mark.parametrize(("style", "lo", "hi"), [("style-a", 1700, 2600), ("style-b", 380, 620)])
def test_distance_from_standstill_to_30_mps(style, lo, hi):
    # The paper: style A needed 2250 m, style B 500 m (here to 95 % of 30 m/s).
    _, rows = trace_of("straight-10km", style, 30.0, 400.0, start_station=5.0)
    d = dist_to(rows, 28.5)
    assert d is not None and lo <= d <= hi


def test_styles_slow_to_15_mps_for_the_papers_curves_and_reaccelerate():
    t, rows = trace_of("ndst-test", "style-b", 20.0, 400.0)
    in_curve = [o for o in rows if abs(t.curvature_at(o.station_m)) > 0 and o.t_s > 60]
    speeds = np.array([o.speed_mps for o in in_curve])
    assert speeds.mean() == pytest.approx(15.0, abs=0.7)
    # 15^2 / 550 = 0.41; the step in curvature at the curve entry adds a short transient.
    ay = np.abs([o.ay_mps2 for o in in_curve])
    assert np.percentile(ay, 95) < 0.5 and ay.max() < 0.8


@pytest.mark.parametrize(("style", "lo", "hi"), [("style-a", 110, 260), ("style-b", 50, 120)])
def test_curve_exit_distance_to_20_mps(style, lo, hi):
    # The paper: after a curve exit PB2 (B) was back at 20 m/s within 80 m, PB1 (A) 150 m.
    t, rows = trace_of("ndst-test", style, 20.0, 300.0)
    first = next(p for p in t.pieces if p.kind == "arc")
    exit_s = first.start_station_m + first.length_m
    after = [o for o in rows if o.station_m >= exit_s and o.progress_m < exit_s + 2000]
    hit = next(o for o in after if o.speed_mps >= 19.0)
    assert lo <= hit.station_m - exit_s <= hi


def test_compact_circuit_lateral_acceleration_and_lane_keeping():
    _, rows = trace_of("circuit-train", "style-b", 25.0, 200.0)
    ay = np.abs([o.ay_mps2 for o in rows])
    assert 3.0 <= ay.max() <= 6.5
    assert not any(o.off_road for o in rows)
    assert np.mean(np.abs([o.lateral_offset_m for o in rows])) < 0.4


def test_dart_disturbed_drive_recovers():
    noise = CorrelatedNoise(0.05, 1.0, 0.05, seed=1)
    _, rows = trace_of("circuit-train", "standard", 20.0, 150.0, noise=noise)
    assert not any(o.off_road for o in rows)
    # The disturbance moves the car visibly, so the labels teach recovery.
    assert np.max(np.abs([o.lateral_offset_m for o in rows])) > 0.3


def test_launch_and_stop():
    t = load_track("straight-10km")
    w = World(t, PHYSICS_ONLY, profiles=[ConstantTarget(15.0)])
    w.reset(0, station_m=5.0)
    d = ScriptedDriver(t, PRESETS["standard"])
    stop = StopRule(duration_s=40.0)
    run_drive(w, d, stop)
    assert w.observe(0).speed_mps == pytest.approx(15.0, abs=0.8)
    w2 = World(t, PHYSICS_ONLY, profiles=[ConstantTarget(0.0)])
    w2.reset(0, station_m=5.0, speed_mps=15.0)
    run_drive(w2, d, StopRule(duration_s=30.0))
    assert w2.observe(0).speed_mps < 0.05


def test_commands_have_no_hidden_integral_state():
    # Same observation, same command, once the jerk limiter has settled: no memory of the past.
    t = load_track("straight-10km")
    w = World(t, PHYSICS_ONLY, profiles=[ConstantTarget(20.0)])
    d = ScriptedDriver(t, PRESETS["standard"])
    obs = w.reset(0, station_m=100.0, speed_mps=18.0)
    first = [d.act(obs) for _ in range(40)][-1]
    d.reset()
    w.reset(0, station_m=100.0, speed_mps=10.0)
    for _ in range(30):
        w.step([d.act(w.observe(0))])
    second = [d.act(obs) for _ in range(40)][-1]
    assert second.throttle == pytest.approx(first.throttle, abs=1e-9)
    assert second.brake == pytest.approx(first.brake, abs=1e-9)


def test_noise_is_seeded():
    _, a = trace_of("circuit-train", "standard:noise=0.5", 20.0, 20.0, seed=4)
    _, b = trace_of("circuit-train", "standard:noise=0.5", 20.0, 20.0, seed=4)
    _, c = trace_of("circuit-train", "standard:noise=0.5", 20.0, 20.0, seed=5)
    assert [o.speed_mps for o in a] == [o.speed_mps for o in b]
    assert [o.speed_mps for o in a] != [o.speed_mps for o in c]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("sporty", "unknown driver preset"),
        ("style-b:accel", "bad style parameter"),
        ("style-b:speed=3", "bad style parameter"),
        ("style-b:accel=fast", "needs a number"),
        ("style-b:accel=0", "must be > 0"),
        ("style-b:decel=-1", ">= 0"),
    ],
)
def test_bad_style_specs(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_style(spec)


def test_style_spec_overrides():
    s = parse_style("style-b:accel=1.4,decel=2.5")
    assert (s.accel, s.decel, s.jerk) == (1.4, 2.5, PRESETS["style-b"].jerk)
