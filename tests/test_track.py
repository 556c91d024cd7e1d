import json
import math
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

from ndst_app.sim.track import TrackError, bundled_track_names, load_track, track_from_dict

R = 549.83


def square(**over):
    d = {
        "name": "square",
        "road_width_m": 10.0,
        "lane_offset_m": -2.5,
        "closed": True,
        "pieces": [
            {"type": "straight", "length_m": 100},
            {"type": "arc", "radius_m": 50, "angle_deg": 90, "direction": "left"},
        ]
        * 4,
    }
    d.update(over)
    return d


@pytest.mark.parametrize(
    ("name", "length_m", "curves"),
    [("ndst-train", 14909, 8), ("ndst-test", 13309, 8), ("straight-10km", 10000, 0)],
)
def test_paper_tracks_have_the_papers_lengths(name, length_m, curves):
    t = load_track(name)
    assert t.length_m == pytest.approx(length_m, abs=1.0)
    assert len(t.curves) == curves
    assert t.road_width_m == 11.0
    assert t.lane_offset_m == -2.2  # right-hand lane
    for c in t.curves:
        assert 1 / abs(c.curvature_1pm) == pytest.approx(R)
        assert c.length_m == pytest.approx(863.7, abs=0.1)


@pytest.mark.parametrize("name", ["circuit-train", "circuit-test"])
def test_compact_circuits_fit_short_sessions(name):
    t = load_track(name)
    assert t.closed
    assert 2500 <= t.length_m <= 4000
    radii = [1 / abs(c.curvature_1pm) for c in t.curves]
    assert min(radii) >= 60 and max(radii) <= 300
    directions = {np.sign(c.curvature_1pm) for c in t.curves}
    assert directions == {-1.0, 1.0}
    longest = max(p.length_m for p in t.pieces if p.kind == "straight")
    # 15 -> 25 m/s at 1.5 m/s^2 needs about 130 m.
    assert longest > 300


def test_compact_circuits_are_different_shapes():
    a, b = load_track("circuit-train"), load_track("circuit-test")
    shape = lambda t: sorted((p.kind, round(p.length_m)) for p in t.pieces)  # noqa: E731
    assert shape(a) != shape(b)


def test_every_bundled_track_loads():
    assert set(bundled_track_names()) >= {
        "ndst-train",
        "ndst-test",
        "straight-10km",
        "circuit-train",
        "circuit-test",
        "sbend-test",
        "hairpin-test",
    }
    for name in bundled_track_names():
        load_track(name)


def reversals(name: str) -> int:
    """How often the track's curvature changes sign from one arc straight into the next."""
    pairs = pairwise(load_track(name).pieces)
    return sum(
        a.kind == b.kind == "arc" and a.curvature_1pm * b.curvature_1pm < 0 for a, b in pairs
    )


def test_sbend_track_is_s_bends_no_model_trained_on():
    # The safety check's third road: its S-bends reverse 12 times a lap, the training tracks
    # at most twice, and no model's training data comes from it.
    card = json.loads((Path(__file__).parents[1] / "models/baseline/card.json").read_text())
    trained = card["training_data"]["tracks"]
    assert "sbend-test" not in trained
    assert reversals("sbend-test") >= 12 > 2 >= max(reversals(n) for n in trained)
    assert load_track("sbend-test").min_radius_m == 70


def test_hairpin_road_is_tighter_than_any_curve_a_model_trained_on():
    card = json.loads((Path(__file__).parents[1] / "models/baseline/card.json").read_text())
    trained = card["training_data"]["tracks"]
    assert "hairpin-test" not in trained
    hairpin = load_track("hairpin-test")
    assert not hairpin.closed
    assert hairpin.min_radius_m == 35 < 60 <= min(load_track(n).min_radius_m for n in trained)


def test_pose_and_projection_round_trip():
    t = load_track("circuit-train")
    rng = np.random.default_rng(0)
    s = rng.uniform(0, t.length_m, 500)
    off = rng.uniform(-5, 5, 500)
    x, y, _ = t.pose_at(s, off)
    s2, off2 = t.project(x, y)
    # Inside a curve the nearest-point mapping is unique within the 5.5 m half width.
    assert np.allclose(off2, off, atol=1e-6)
    ds = (s2 - s + t.length_m / 2) % t.length_m - t.length_m / 2
    assert np.allclose(ds, 0, atol=1e-6)


def test_square_geometry_closed_form():
    t = track_from_dict(square())
    assert t.length_m == pytest.approx(400 + 2 * math.pi * 50)
    x, y, h = t.pose_at(100 + 12.5 * math.pi)  # halfway round the first arc
    assert h == pytest.approx(math.pi / 4)
    assert x == pytest.approx(100 + 50 * math.sin(math.pi / 4))
    assert y == pytest.approx(50 - 50 * math.cos(math.pi / 4))
    assert t.curvature_at(10) == 0
    assert t.curvature_at(110) == pytest.approx(1 / 50)
    s, off = t.project(50.0, -3.0)
    assert s == pytest.approx(50.0) and off == pytest.approx(-3.0)
    assert t.lane_offset(off)[0] == pytest.approx(-0.5)


def test_station_wraps_on_closed_track():
    t = track_from_dict(square())
    assert np.allclose(t.pose_at(t.length_m + 10), t.pose_at(10))


def test_projection_hint_keeps_the_car_on_its_own_stretch():
    # A hairpin: two parallel straights 20 m apart; a point between them belongs to the
    # stretch the car is on.
    d = square(
        closed=False,
        pieces=[
            {"type": "straight", "length_m": 200},
            {"type": "arc", "radius_m": 10, "angle_deg": 180, "direction": "left"},
            {"type": "straight", "length_m": 200},
        ],
    )
    t = track_from_dict(d)
    s_far, _ = t.project(100.0, 10.5)
    s_hint, off = t.project(100.0, 10.5, hint_station_m=100.0)
    assert s_far[0] > 200  # nearer to the return straight
    assert s_hint[0] == pytest.approx(100.0) and off[0] == pytest.approx(10.5)


def test_on_road():
    t = load_track("straight-10km")
    assert t.on_road(
        np.array([10.0, 10.0, 10.0, -1.0]), np.array([0.0, 5.4, -5.6, 0.0])
    ).tolist() == [
        True,
        True,
        False,
        False,
    ]


def test_speed_zones():
    t = track_from_dict(
        square(speed_zones=[{"from_m": 50, "target_mps": 10}, {"from_m": 200, "target_mps": 25}])
    )
    assert t.target_speed_at(np.array([0, 60, 300]), 20).tolist() == [20, 10, 25]


def test_vectorized_queries_are_cheap():
    # Not a timing assertion: one call handles many points at once (the world calls it per step).
    t = load_track("ndst-train")
    s, off = t.project(np.zeros(1000), np.zeros(1000))
    assert s.shape == off.shape == (1000,)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"road_width_m": -1}, "road_width_m"),
        ({"road_width_m": "wide"}, "road_width_m"),
        ({"name": ""}, "name"),
        ({"closed": "yes"}, "closed"),
        ({"lane_offset_m": 7.0}, "lane_offset_m"),
        ({"pieces": []}, "pieces"),
        ({"pieces": [{"type": "curve"}]}, "type"),
        ({"pieces": [{"type": "arc", "radius_m": 10, "angle_deg": 90}]}, "direction"),
        ({"pieces": [{"type": "straight"}]}, "length_m"),
        ({"speed_zones": [{"from_m": 0}]}, "target_mps"),
    ],
)
def test_invalid_fields_are_named(change, field):
    with pytest.raises(TrackError, match=field):
        track_from_dict(square(**change), "bad.json")


def test_open_loop_marked_closed_is_rejected():
    d = square()
    d["pieces"] = d["pieces"][:-1]
    with pytest.raises(TrackError, match="closed"):
        track_from_dict(d)


def test_closure_tolerance_half_a_metre():
    d = square()
    d["pieces"][0] = {"type": "straight", "length_m": 100.4}
    d["pieces"][4] = {"type": "straight", "length_m": 100.0}
    track_from_dict(d)  # 0.4 m gap: accepted
    d["pieces"][0] = {"type": "straight", "length_m": 100.6}
    with pytest.raises(TrackError, match="closed"):
        track_from_dict(d)


def test_any_path_works_and_bad_files_are_named(tmp_path):
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(square()))
    assert load_track(p).name == "square"
    assert load_track(str(p)).name == "square"
    bad = tmp_path / "broken.json"
    bad.write_text("{not json")
    with pytest.raises(TrackError, match="broken.json"):
        load_track(bad)
    with pytest.raises(TrackError, match="not found"):
        load_track(tmp_path / "missing.json")
    with pytest.raises(TrackError, match="unknown track"):
        load_track("no-such-track")


def test_sample_keeps_ends():
    t = load_track("circuit-test")
    s, x, y, h, k = t.sample(2.0)
    assert s[0] == 0 and s[-1] == pytest.approx(t.length_m)
    assert x[-1] == pytest.approx(x[0], abs=0.5) and y[-1] == pytest.approx(y[0], abs=0.5)
    assert np.all(np.diff(s) > 0)
