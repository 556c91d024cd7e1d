import math

import numpy as np
import pytest

from ndst_app.config import WorldConfig
from ndst_app.drivers.scripted import PRESETS, ScriptedDriver
from ndst_app.sim.targets import ConstantTarget, RandomZones, TrackZones
from ndst_app.sim.track import load_track, track_from_dict
from ndst_app.sim.world import World
from ndst_app.types import Control

PHYSICS_ONLY = WorldConfig(render=False)


def drive(world, driver, seconds):
    obs = world.observe(0)
    trace = [obs]
    driver.reset()
    while obs.t_s < seconds and not world.at_end():
        obs = world.step([driver.act(obs)])[0]
        trace.append(obs)
    return trace


def test_control_rate_and_substeps():
    t = load_track("straight-10km")
    w = World(t, PHYSICS_ONLY)
    obs = w.reset(0, station_m=100.0, speed_mps=10.0)
    assert obs.frame == 0 and obs.speed_mps == pytest.approx(10.0)
    for _ in range(20):
        obs = w.step([Control(0.0, 0.0, 0.0)])[0]
    assert obs.frame == 20 and obs.t_s == pytest.approx(1.0)
    # Coasting at 10 m/s for one second covers a little under 10 m.
    assert obs.station_m - 100.0 == pytest.approx(10.0, rel=0.05)
    assert obs.lateral_offset_m == pytest.approx(0.0, abs=1e-6)
    assert obs.road_offset_m == pytest.approx(-2.2, abs=1e-6)


def test_off_road_detection_and_reset_to_road():
    t = load_track("straight-10km")
    w = World(t, PHYSICS_ONLY)
    # Centre of the car 0.6 m inside the right edge: the right wheels are beyond it.
    obs = w.reset(0, station_m=100.0, offset_m=-(t.half_width_m - 0.6))
    assert obs.off_road
    obs = w.reset(0, station_m=100.0, offset_m=-(t.half_width_m - 1.0))
    assert not obs.off_road
    w.reset(0, station_m=200.0, offset_m=-9.0, speed_mps=5.0)
    assert w.observe(0).off_road
    obs = w.reset_to_road(0)
    assert not obs.off_road and obs.speed_mps == 0.0
    assert obs.lateral_offset_m == pytest.approx(0.0, abs=1e-6)
    assert obs.station_m == pytest.approx(200.0, abs=0.1)


def test_lap_counting_on_a_closed_track():
    d = {
        "name": "ring",
        "road_width_m": 11.0,
        "lane_offset_m": -2.2,
        "closed": True,
        "pieces": [{"type": "arc", "radius_m": 80, "angle_deg": 360, "direction": "left"}],
    }
    t = track_from_dict(d)
    w = World(t, PHYSICS_ONLY, profiles=[ConstantTarget(12.0)])
    trace = drive(w, ScriptedDriver(t, PRESETS["standard"]), 80.0)
    laps = [o.lap for o in trace]
    assert laps[0] == 0 and laps[-1] >= 1
    assert np.all(np.diff(laps) >= 0)
    crossing = next(o for o in trace if o.lap == 1)
    assert crossing.progress_m == pytest.approx(t.length_m, abs=15.0)


def test_two_cars_are_independent():
    t = load_track("straight-10km")
    w = World(t, PHYSICS_ONLY, n_cars=2, profiles=[ConstantTarget(), ConstantTarget()])
    for _ in range(40):
        a, b = w.step([Control(0.0, 1.0, 0.0), Control(0.0, 0.0, 0.0)])
    assert a.speed_mps > 5.0 and b.speed_mps == 0.0
    with pytest.raises(ValueError, match="2 controls"):
        w.step([Control(0.0, 0.0, 0.0)])


def test_target_speed_in_the_observation():
    t = load_track("circuit-train")
    w = World(t, PHYSICS_ONLY, profiles=[ConstantTarget(17.0)])
    assert w.observe(0).target_speed_mps == 17.0
    zones = track_from_dict(
        {
            "name": "z",
            "road_width_m": 11.0,
            "lane_offset_m": -2.2,
            "closed": False,
            "pieces": [{"type": "straight", "length_m": 1000}],
            "speed_zones": [{"from_m": 0, "target_mps": 10}, {"from_m": 50, "target_mps": 25}],
        }
    )
    w = World(zones, PHYSICS_ONLY, profiles=[TrackZones(zones)])
    assert w.reset(0, station_m=20).target_speed_mps == 10
    assert w.reset(0, station_m=60).target_speed_mps == 25


def test_random_zones_cover_speeds_stops_and_launches():
    p = RandomZones(seed=3)
    targets, t, progress, speed = [], 0.0, 0.0, 15.0
    for _ in range(20000):
        v = p.target(progress, progress, t, speed)
        targets.append(v)
        # A crude car that reaches its target at once and stands still when told to stop.
        speed = v
        progress += speed * 0.05
        t += 0.05
    targets = np.array(targets)
    assert (targets == 0).any(), "no stop"
    moving = targets[targets > 0]
    assert moving.min() >= 12.0 and moving.max() <= p.long_max_mps
    assert np.mean(moving <= 30.0) > 0.5 and moving.max() > 30.0
    # Launch: a zero followed by a non-zero target.
    assert np.any((targets[:-1] == 0) & (targets[1:] > 0))
    # Long fast zones: a run of >= 2 km at >= 28 m/s (a gentle driver's way to 30 m/s).
    change = np.flatnonzero(np.diff(targets) != 0) + 1
    runs = np.split(targets, change)
    assert any(r[0] >= 28.0 and len(r) * r[0] * 0.05 >= 2000.0 for r in runs)
    # Same seed, same sequence.
    q = RandomZones(seed=3)
    assert q.target(0.0, 0.0, 0.0, 15.0) == targets[0]


def test_world_renders_camera_images():
    t = load_track("circuit-train")
    with World(t, WorldConfig()) as w:
        obs = w.observe(0)
        assert obs.image.shape == (160, 320, 3) and obs.image.dtype == np.uint8
        obs2 = w.step([Control(0.0, 1.0, 0.0)])[0]
        assert obs2.image.shape == (160, 320, 3)


def test_yaw_is_heading_of_travel():
    t = load_track("circuit-test")
    w = World(t, PHYSICS_ONLY)
    for s in (50.0, 700.0, 1500.0):
        obs = w.reset(0, station_m=s)
        heading = float(t.heading_at(s))
        assert math.cos(obs.yaw_rad - heading) == pytest.approx(1.0)


def test_random_zones_start_moving_on_every_training_track():
    # A start on the start line of a closed track once projected a hair behind station 0,
    # gave negative progress and a zero target forever.
    from ndst_app.drivers.scripted import PRESETS, ScriptedDriver

    for name in ("circuit-train", "ndst-train", "circuit-test"):
        t = load_track(name)
        w = World(t, PHYSICS_ONLY, profiles=[RandomZones(seed=107)])
        obs = w.reset(0)
        assert obs.progress_m == 0.0
        assert obs.target_speed_mps >= 12.0
        trace = drive(w, ScriptedDriver(t, PRESETS["standard"]), 20.0)
        assert trace[-1].speed_mps > 5.0
