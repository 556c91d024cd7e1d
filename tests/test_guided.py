"""The guided take's programme: where it asks for what, how it tells what comes next, and
what a brisk scripted driver following it on circuit-train covers in five minutes."""

import numpy as np
import pytest

from ndst_app.analysis.coverage import coverage_of_arrays
from ndst_app.config import WorldConfig
from ndst_app.drivers.scripted import PRESETS, ScriptedDriver
from ndst_app.sim.guided import GuidedTake, straights_of
from ndst_app.sim.targets import parse_target_profile
from ndst_app.sim.track import load_track
from ndst_app.sim.world import World

DT = 0.05


@pytest.fixture(scope="module")
def circuit():
    return load_track("circuit-train")


def crude_drive(p: GuidedTake, seconds: float, speed: float = 0.0):
    """A car that takes every target at once and stands still when told to stop."""
    t, progress, rows = 0.0, 0.0, []
    for _ in range(round(seconds / DT)):
        v = p.target(progress, progress, t, speed)
        rows.append((t, progress, v))
        speed = v
        progress += speed * DT
        t += DT
    return np.array(rows)


def test_straights_of_circuit_train_and_ndst_train(circuit):
    got = [(round(s.start_m), round(s.length_m)) for s in straights_of(circuit)]
    assert got == [(0, 420), (656, 250), (1157, 473), (1756, 300), (2344, 200)]
    # The curve before the first straight lies across the start line.
    assert straights_of(circuit)[0].curve_start_m < 0
    # ndst-train's pieces 500 + 500 are one straight of 1 km.
    lengths = sorted(round(s.length_m) for s in straights_of(load_track("ndst-train")))
    assert lengths == [500, 1000, 1000, 1500, 2000, 2000]


def test_same_seed_same_programme_and_the_spec(circuit):
    legs = [(g.start_m, g.target_mps, g.kind) for g in GuidedTake(circuit, seed=3).legs(9000)]
    again = [(g.start_m, g.target_mps, g.kind) for g in GuidedTake(circuit, seed=3).legs(9000)]
    other = [(g.start_m, g.target_mps, g.kind) for g in GuidedTake(circuit, seed=4).legs(9000)]
    assert legs == again and legs != other
    p = parse_target_profile("guided:7", circuit, None)
    assert isinstance(p, GuidedTake) and p.spec == "guided:7"
    assert parse_target_profile("guided", circuit, None).spec == "guided:0"
    # A reset replays the programme exactly, whatever the car did before.
    crude = crude_drive(p, 200.0)
    p.reset()
    assert np.array_equal(crude_drive(p, 200.0), crude)


@pytest.mark.parametrize("name", ["circuit-train", "ndst-train"])
def test_fast_stretches_stops_and_varied_zones(name):
    track = load_track(name)
    p = GuidedTake(track, seed=1)
    legs = p.legs(3 * track.length_m)
    fast = [g for g in legs if g.kind == "fast" and g.target_mps >= 30.0]
    assert fast and all(g.target_mps <= 34.0 for g in fast)
    # A fast stretch starts where the curve before its straight starts (or the car's start).
    curve_starts = {round(s.curve_start_m % track.length_m) for s in straights_of(track)}
    assert all(round(g.start_m % track.length_m) in curve_starts | {0} for g in fast)
    # Stops lie on straights, with room to launch before the next curve.
    stops = [g for g in legs if g.kind == "stop"]
    assert len(stops) >= 3
    for g in stops:
        s = np.arange(g.start_m, g.start_m + 100.0, 5.0)
        assert np.all(track.curvature_at(s) == 0.0)
        assert 5.0 <= g.launch_mps < 8.0 and 12.0 <= g.after_mps <= 25.0
    zones = [g.target_mps for g in legs if g.kind == "zone"]
    assert min(zones) < 15.5 and max(zones) > 21.5 and all(12.0 <= z <= 25.0 for z in zones)
    # Curves before stop straights get targets of their own, low and high in turn.
    curves = [g.target_mps for g in legs if g.kind == "curve"]
    assert min(curves) < 26.5 and max(curves) > 29.5


def test_notes_name_the_track_for_the_top_band(circuit):
    (gentle, brisk) = GuidedTake(circuit).notes
    assert "gentle" in gentle and "personal-train" in gentle
    assert "brisk" in brisk and "personal-train" in brisk
    assert GuidedTake(load_track("ndst-train")).notes == []


def test_a_stop_holds_zero_until_the_car_stood_still(circuit):
    stops = [g for g in GuidedTake(circuit, seed=2).legs(8000) if g.kind == "stop"]
    # Every other launch crawls first; the others go straight to a real target.
    assert any(g.launch_m > 0 for g in stops) and any(g.launch_m == 0 for g in stops)
    for seed in (2, 3):
        p = GuidedTake(circuit, seed=seed)
        stop = next(g for g in p.legs(5000) if g.kind == "stop")
        before = stop.start_m - 1.0
        assert p.target(before, before, 0.0, 12.0) > 0
        # Still rolling past the stop: 0, and the HUD's next change is the launch.
        at = stop.start_m + 5.0
        assert p.target(at, at, 1.0, 5.0) == 0.0
        launch = stop.launch_mps if stop.launch_m > 0 else stop.after_mps
        assert p.stopping and p.upcoming(at) == pytest.approx((launch, 0.0))
        # Driving on without stopping does not end it.
        assert p.target(at + 20.0, at, 10.0, 5.0) == 0.0
        for k in range(59):
            assert p.target(at + 20.0, at, 20.0 + k * DT, 0.0) == 0.0
        assert p.target(at + 20.0, at, 23.0, 0.0) == pytest.approx(launch)  # 3 s stood still
        assert not p.stopping
        if stop.launch_m > 0:
            # The crawl lasts launch_m, then the leg's onward speed.
            assert p.upcoming(at + 20.0) == pytest.approx((stop.after_mps, stop.launch_m))
            later = at + 20.0 + stop.launch_m + 1.0
            assert p.target(later, later, 30.0, stop.launch_mps) == stop.after_mps


def test_the_next_change_comes_where_upcoming_said(circuit):
    p = GuidedTake(circuit, seed=0)
    t, progress, speed, rows, said = 0.0, 0.0, 0.0, [], []
    for k in range(round(400.0 / DT)):
        v = p.target(progress, progress, t, speed)
        rows.append((progress, v))
        if k % 20 == 0 and not p.stopping and v > 0:
            said.append((progress, v, p.upcoming(progress), p.ahead(progress, 600.0, 1.0)))
        speed = v
        progress += speed * DT
        t += DT
    rows = np.array(rows)
    checked = 0
    for at, v, nxt, (d, g) in said:
        later = rows[(rows[:, 0] > at) & (rows[:, 1] != v)]
        if nxt is None or not len(later) or nxt[1] > 590.0:
            continue
        value, dist = nxt
        assert later[0][1] == pytest.approx(value)
        # The first row past the change (the crude car moves up to 1.7 m a step).
        assert later[0][0] - at == pytest.approx(dist, abs=1.8)
        # The plot's preview agrees up to the change.
        assert np.all(g[d < dist - 1.0] == v)
        assert g[np.searchsorted(d, dist + 1.0)] == pytest.approx(value)
        checked += 1
    assert checked >= 20


def five_minutes(track, style: str, seed: int, **programme):
    """A scripted style following the programme (GuidedTake fields `programme`) for 300 s,
    physics only: its coverage and the speeds it drove."""
    cfg = WorldConfig(render=False)
    p = GuidedTake(track, seed=seed, **programme)
    world = World(track, cfg, profiles=[p])
    driver = ScriptedDriver(track, PRESETS[style], cfg.vehicle, cfg.dt_s)
    obs = world.reset(0)
    rows = []
    for _ in range(round(300.0 / cfg.dt_s)):
        rows.append((obs.speed_mps, obs.ax_mps2, obs.station_m, obs.target_speed_mps))
        obs = world.step([driver.act(obs)])[0]
    v, ax, station, target = np.array(rows).T
    return coverage_of_arrays(v, ax, station, track), v, target


def test_personal_train_shows_a_gentle_and_a_brisk_driver_their_top_speed():
    # personal-train is made for a five-minute take: with its 2.4 km straight from the start
    # run as a fast pass that eases off late (the programme's options, not its defaults), even
    # style A (0 -> 30 m/s in about 2 km) gets near its own top speed, and a brisk driver fills
    # the top band; the paper's 550 m arcs and 60-300 m curves follow.
    track = load_track("personal-train")
    assert GuidedTake(track).notes == []
    radii = {round(1 / abs(p.curvature_1pm)) for p in track.curves}
    assert min(radii) <= 65 and max(radii) >= 549 and len(radii) >= 5
    launch_pass = {"hold_parity": 1, "launch_ease_fraction": 0.85}
    _, v_gentle, _ = five_minutes(track, "style-a", 0, **launch_pass)
    assert v_gentle.max() >= 28.0
    cov, v, target = five_minutes(track, "style-b", 0, **launch_pass)
    assert v.max() >= 30.0 and (target == 0).any()
    assert cov.launches >= 3 and cov.curve_approaches >= 4
    assert min(cov.cells["28-60"].values()) >= 4.0


def test_a_brisk_driver_covers_all_but_the_top_band_in_five_minutes(circuit):
    # style-b following the programme on circuit-train, physics only, seeds 0-2. The top
    # band (28-60 m/s) cannot fill in five minutes there: a brisk driver is above 28 m/s on
    # one straight a lap for a few seconds (the programme's note says so, and names
    # ndst-train). Below it every cell is there; a seed can leave one a few seconds short
    # of the 10 s (docs/results.md has the table).
    clean = 0
    for seed in range(3):
        cov, _, target = five_minutes(circuit, "style-b", seed)
        assert cov.launches >= 3 and cov.curve_approaches >= 4
        below = {b: c for b, c in cov.cells.items() if b != "28-60"}
        assert min(s for c in below.values() for s in c.values()) >= 4.0, seed
        low = [g for g in cov.gaps if "28-60" not in g]
        assert len(low) <= 1, (seed, low)
        clean += not low
        assert (target == 0).any() and target.max() >= 30.0
    assert clean >= 2
