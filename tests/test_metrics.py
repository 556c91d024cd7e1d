"""Drive metrics on hand-made traces whose answers are known in closed form."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ndst_app.analysis import (
    STYLE_KEYS,
    Trace,
    convex_hull,
    drive_metrics,
    gg_area,
    relative_difference,
    relative_error,
    session_metrics,
    style_fidelity,
    trace_from_session,
    write_metrics_json,
)
from ndst_app.data.session import POLICY_COLUMNS, Session, SessionWriter
from ndst_app.sim.track import Track, track_from_dict

DT = 0.05  # 20 Hz control steps
CONTRACT_KEYS = {
    "distance_m",
    "duration_s",
    "laps_completed",
    "off_road_events",
    "mean_abs_lateral_offset_m",
    "max_abs_lateral_offset_m",
    "mean_speed_mps",
    "ax_p95_mps2",
    "ax_p05_mps2",
    "ay_p95_abs_mps2",
    "gg_area",
    "jerk_rms_mps3",
    "dist_to_target_from_standstill_m",
    "curve_exit_dist_to_target_m",
    "guard_interventions",
}


def make_trace(
    speed: np.ndarray,
    ax: np.ndarray | None = None,
    ay: np.ndarray | None = None,
    target: float | np.ndarray = 20.0,
    station: np.ndarray | None = None,
    offset: np.ndarray | None = None,
    **extra: object,
) -> Trace:
    n = len(speed)
    t = np.arange(n) * DT
    zeros = np.zeros(n)
    if station is None:
        station = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * DT)])
    return Trace(
        t_s=t,
        speed_mps=speed,
        ax_mps2=zeros if ax is None else ax,
        ay_mps2=zeros if ay is None else ay,
        station_m=station,
        lateral_offset_m=zeros if offset is None else offset,
        target_speed_mps=np.broadcast_to(np.asarray(target, dtype=float), (n,)),
        steering=zeros,
        throttle=zeros,
        brake=zeros,
        **extra,
    )


def launch(a: float, v_target: float, seconds: float) -> Trace:
    """Constant acceleration `a` from standstill, capped at `v_target`."""
    t = np.arange(round(seconds / DT)) * DT
    v = np.minimum(a * t, v_target)
    ax = np.where(a * t < v_target, a, 0.0)
    return make_trace(v, ax=ax, target=v_target)


def assert_json_clean(metrics: dict) -> None:
    json.dumps(metrics, allow_nan=False)


# ----------------------------------------------------------------------------- distances


@pytest.mark.parametrize(("a", "v"), [(1.0, 20.0), (0.2, 30.0), (2.5, 30.0)])
def test_distance_from_standstill_under_constant_acceleration(a, v):
    m = drive_metrics(launch(a, v, seconds=v / a + 5))
    expected = (0.95 * v) ** 2 / (2 * a)
    assert m["dist_to_target_from_standstill_m"] == pytest.approx(expected, abs=v * DT)
    assert m["max_speed_mps"] == pytest.approx(v)
    assert_json_clean(m)


def test_distance_from_standstill_counts_from_the_first_standstill_with_a_target():
    # Ten seconds parked with no target, then the target appears and the car launches.
    parked = 200
    t = np.arange(parked + 600) * DT
    v = np.where(t < parked * DT, 0.0, np.minimum(1.0 * (t - parked * DT), 20.0))
    target = np.where(t < parked * DT, 0.0, 20.0)
    m = drive_metrics(make_trace(v, target=target))
    assert m["dist_to_target_from_standstill_m"] == pytest.approx(19.0**2 / 2, abs=20 * DT)


def test_never_reaching_the_target_is_none():
    slow = make_trace(np.minimum(np.arange(400) * DT * 1.0, 15.0), target=20.0)
    assert drive_metrics(slow)["dist_to_target_from_standstill_m"] is None
    assert_json_clean(drive_metrics(slow))


def test_a_drive_that_never_stands_still_has_no_standstill_distance():
    m = drive_metrics(make_trace(np.full(100, 20.0), target=25.0))
    assert m["dist_to_target_from_standstill_m"] is None


# ----------------------------------------------------------------------------- G-G


def test_circle_at_constant_speed():
    v, r = 15.0, 60.0
    n = 400
    m = drive_metrics(make_trace(np.full(n, v), ay=np.full(n, v * v / r)))
    assert m["ay_p95_abs_mps2"] == pytest.approx(v * v / r)
    assert m["ay_max_abs_mps2"] == pytest.approx(v * v / r)
    assert m["ax_p95_mps2"] == pytest.approx(0.0, abs=1e-12)
    assert m["ax_p05_mps2"] == pytest.approx(0.0, abs=1e-12)
    assert m["gg_area"] == pytest.approx(0.0, abs=1e-12)
    assert m["mean_speed_mps"] == pytest.approx(v)
    assert m["distance_m"] == pytest.approx(v * n * DT)  # the last row is a step too
    assert m["duration_s"] == pytest.approx(n * DT)
    assert m["jerk_rms_mps3"] == 0.0


@pytest.mark.parametrize(
    ("points", "area"),
    [
        ([(0, 0), (2, 0), (2, 2), (0, 2)], 4.0),  # square
        ([(-1, -3), (2, -3), (2, 1), (-1, 1)], 12.0),  # rectangle
        ([(0, 0), (4, 0), (0, 3)], 6.0),  # right triangle
    ],
)
def test_gg_area_of_known_shapes(points, area):
    pts = np.array(points, dtype=float)
    assert gg_area(pts[:, 0], pts[:, 1]) == pytest.approx(area)
    # Interior points, duplicates and points along the edges change nothing.
    centre = pts.mean(axis=0)
    midpoints = 0.5 * (pts + np.roll(pts, 1, axis=0))
    more = np.vstack([pts, pts, midpoints, centre[None, :]])
    assert gg_area(more[:, 0], more[:, 1]) == pytest.approx(area)
    assert len(convex_hull(more)) == len(pts)


def test_convex_hull_degenerate_inputs():
    assert len(convex_hull(np.zeros((0, 2)))) == 0
    assert len(convex_hull([(1.0, 1.0)] * 5)) == 1
    line = [(x, 2 * x) for x in range(10)]
    assert len(convex_hull(line)) == 2
    assert gg_area(np.arange(10.0), 2 * np.arange(10.0)) == 0.0
    hull = convex_hull([(0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (0, 1), (1, 0.5)])
    assert sorted(map(tuple, hull)) == [(0, 0), (0, 1), (2, 0), (2, 1)]
    assert gg_area(np.array([0.0, 1.0, np.nan, 0.0]), np.array([0.0, 0.0, 5.0, 1.0])) == 0.5


# ----------------------------------------------------------------------------- curve exits

TRACK = {
    "name": "exit-test",
    "road_width_m": 10.0,
    "lane_offset_m": -2.5,
    "closed": False,
    "pieces": [
        {"type": "straight", "length_m": 200},
        {"type": "arc", "radius_m": 100, "angle_deg": 90, "direction": "left"},
        {"type": "straight", "length_m": 1000},
    ],
}


def curve_drive(
    a_exit: float = 1.0,
    v_curve: float = 15.0,
    v_top: float = 20.0,
    track_dict: dict | None = None,
    start_m: float = 0.0,
    distance_m: float | None = None,
) -> tuple[Track, Trace]:
    """At `v_top`, slowing at 1.5 m/s^2 to `v_curve` in time for every arc, holding it through
    the arc, then accelerating at `a_exit` from the exit back to `v_top`."""
    track = track_from_dict(track_dict or TRACK)
    arc_starts = [p.start_station_m for p in track.pieces if p.kind == "arc"]
    if track.closed:
        arc_starts += [s0 + lap * track.length_m for lap in (1, 2, 3) for s0 in arc_starts]
    if distance_m is None:
        distance_m = track.length_m - start_m - 1.0
    s, v = start_m, v_top
    rows = []
    while s < start_m + distance_m:
        k = float(track.curvature_at(track.wrap(s)))
        to_arc = min((s0 - s for s0 in arc_starts if s0 > s), default=math.inf)
        if k != 0.0:
            a = 0.0
        elif to_arc < 70.0:
            a = -1.5 if v > v_curve else 0.0
        else:
            a = a_exit if v < v_top else 0.0
        rows.append((s, v, a, v * v * k))
        s += v * DT + 0.5 * a * DT * DT
        v = min(v_top, v + a * DT) if a > 0 else max(v_curve, v + a * DT) if a < 0 else v
    st, sp, ax, ay = (np.array(c) for c in zip(*rows, strict=True))
    station = track.wrap(st) if track.closed else st
    trace = make_trace(sp, ax=ax, ay=ay, target=v_top, station=station, progress_m=st - start_m)
    return track, trace


def test_curve_exit_distance_to_target():
    track, trace = curve_drive()
    m = drive_metrics(trace, track)
    assert m["curve_exits_counted"] == 1
    assert m["curve_exit_dist_to_target_m"] == pytest.approx((19**2 - 15**2) / 2, abs=20 * DT)
    assert m["laps_completed"] == 0
    # The standstill metric needs a standstill.
    assert m["dist_to_target_from_standstill_m"] is None
    road = m["per_road_type"]
    assert road["left"]["ay_p95_abs_mps2"] == pytest.approx(15**2 / 100)
    assert road["right"]["samples"] == 0 and road["right"]["gg_area"] is None
    assert road["straight"]["ax_p05_mps2"] == pytest.approx(-1.5)
    assert_json_clean(m)


def test_curve_exit_of_a_softer_style_is_longer():
    track, soft = curve_drive(a_exit=0.4)
    m = drive_metrics(soft, track)
    assert m["curve_exit_dist_to_target_m"] == pytest.approx((19**2 - 15**2) / 0.8, abs=20 * DT)


def test_exit_at_target_speed_is_not_counted_and_no_track_means_none():
    track, trace = curve_drive(v_curve=20.0)
    m = drive_metrics(trace, track)
    assert m["curve_exits_counted"] == 0
    assert m["curve_exit_dist_to_target_m"] is None
    m = drive_metrics(curve_drive()[1])
    assert m["curve_exit_dist_to_target_m"] is None
    assert m["per_road_type"] is None
    assert m["laps_completed"] is None


def test_curve_exit_not_reached_before_the_next_curve_is_unreached():
    arc = TRACK["pieces"][1]
    short = {"type": "straight", "length_m": 30}
    d = dict(TRACK, pieces=[TRACK["pieces"][0], arc, short, short, arc, TRACK["pieces"][2]])
    track, trace = curve_drive(track_dict=d)
    m = drive_metrics(trace, track)
    # 60 m between the arcs is too short to get back to 19 m/s; the last exit leads into 1 km.
    assert m["curve_exits_counted"] == 2
    assert m["curve_exits_unreached"] == 1
    assert m["curve_exit_dist_to_target_m"] == pytest.approx(68.0, abs=1.0)


SQUARE = {
    "name": "square",
    "road_width_m": 10.0,
    "lane_offset_m": -2.5,
    "closed": True,
    "pieces": [
        {"type": "straight", "length_m": 300},
        {"type": "arc", "radius_m": 50, "angle_deg": 90, "direction": "left"},
    ]
    * 4,
}


def test_closed_track_exits_and_laps_across_the_start_line():
    track, trace = curve_drive(track_dict=SQUARE, start_m=800.0, distance_m=3100.0)
    m = drive_metrics(trace, track)
    assert m["laps_completed"] == 2  # 3.1 km of a 1514 m lap
    # Exits at 378.5, 757, 1135.6 and 1514.2 m (on the start line) per lap: 8 from 800 to 3900 m.
    assert m["curve_exits_counted"] == 8 and m["curve_exits_unreached"] == 0
    assert m["curve_exit_dist_to_target_m"] == pytest.approx(68.0, abs=1.0)
    assert m["per_road_type"]["left"]["ay_p95_abs_mps2"] == pytest.approx(15**2 / 50)
    assert m["per_road_type"]["right"]["samples"] == 0


def test_closed_track_exits_never_recovered():
    track = track_from_dict(SQUARE)
    # Two laps at a steady 15 m/s under a 20 m/s target: every exit slow, none recovered.
    n = math.floor(2 * track.length_m / 15.0 / DT) - 2
    progress = 15.0 * DT * np.arange(n)
    station = np.mod(progress + 50.0, track.length_m)
    m = drive_metrics(make_trace(np.full(n, 15.0), station=station, progress_m=progress), track)
    assert m["laps_completed"] == 1  # two steps short of two laps
    # Four exits a lap, the last one on the start line, each crossed twice.
    assert m["curve_exits_counted"] == 8
    assert m["curve_exits_unreached"] == 8
    assert m["curve_exit_dist_to_target_m"] is None
    assert drive_metrics(make_trace(np.full(3, 1.0)), track, laps_completed=4)[
        "laps_completed"
    ] == (4)


# ----------------------------------------------------------------------------- the rest


def test_off_road_events_count_rising_edges():
    flags = np.array([1, 1, 0, 0, 1, 1, 0, 1, 0, 0], dtype=bool)
    m = drive_metrics(make_trace(np.full(10, 5.0), off_road=flags))
    assert m["off_road_events"] == 2  # starting off the road is not an event
    assert m["off_road_steps"] == 5
    assert drive_metrics(make_trace(np.full(10, 5.0)))["off_road_events"] is None


def test_jerk_of_constant_and_stepped_acceleration():
    assert drive_metrics(make_trace(np.arange(50.0), ax=np.full(50, 1.3)))["jerk_rms_mps3"] == 0
    ax = np.concatenate([np.zeros(10), np.ones(10)])  # one 1 m/s^2 step in 19 intervals
    expected = math.sqrt((1 / DT) ** 2 / 19)
    m = drive_metrics(make_trace(np.ones(20), ax=ax))
    assert m["jerk_rms_mps3"] == pytest.approx(expected)


def test_lateral_offsets_and_guard():
    off = np.array([0.1, -0.3, 0.2, 0.0])
    guard = np.array([0.0, 1.0, 1.0, 0.0])
    m = drive_metrics(make_trace(np.full(4, 10.0), offset=off, guard=guard))
    assert m["mean_abs_lateral_offset_m"] == pytest.approx(0.15)
    assert m["max_abs_lateral_offset_m"] == pytest.approx(0.3)
    assert m["guard_interventions"] == 2 and isinstance(m["guard_interventions"], int)
    assert drive_metrics(make_trace(np.full(4, 10.0)))["guard_interventions"] == 0


@pytest.mark.parametrize("n", [0, 1])
def test_empty_and_single_row_traces(n):
    trace = Trace.empty() if n == 0 else make_trace(np.zeros(1), target=20.0)
    track = track_from_dict(TRACK)
    for m in (drive_metrics(trace), drive_metrics(trace, track)):
        assert set(m) >= CONTRACT_KEYS
        assert m["distance_m"] == 0.0 and m["duration_s"] == 0.0
        assert m["jerk_rms_mps3"] is None
        assert m["dist_to_target_from_standstill_m"] is None
        assert m["curve_exit_dist_to_target_m"] is None
        assert m["guard_interventions"] == 0
        assert_json_clean(m)


def test_nan_never_reaches_the_metrics():
    v = np.minimum(np.arange(300) * DT * 2.0, 20.0)
    ax = np.full(300, 2.0)
    ax[5] = np.nan
    v[7] = np.nan
    m = drive_metrics(make_trace(v, ax=ax, ay=np.full(300, np.nan), target=20.0))
    assert_json_clean(m)
    assert m["ay_p95_abs_mps2"] is None and m["gg_area"] is None
    assert m["ax_p95_mps2"] == pytest.approx(2.0)


def test_traces_reject_mismatched_lengths():
    with pytest.raises(ValueError, match="rows"):
        make_trace(np.zeros(5), ax=np.zeros(4))


# ----------------------------------------------------------------------------- comparison


def test_relative_error():
    assert relative_error(110.0, 100.0) == pytest.approx(0.1)
    assert relative_error(-1.2, -1.0) == pytest.approx(0.2)
    assert relative_error(None, 100.0) is None
    assert relative_error(100.0, None) is None
    assert relative_error(5.0, 0.0) is None
    assert relative_error(float("nan"), 1.0) is None


def test_relative_difference_keeps_the_sign():
    # A PB that needs 1,947 m where its source needs 2,165 m is 10 % short, not 10 % long.
    assert relative_difference(1947.0, 2165.0) == pytest.approx(-0.1007, abs=1e-4)
    assert relative_difference(-1.2, -1.0) == pytest.approx(-0.2)
    assert relative_difference(None, 1.0) is None and relative_difference(1.0, 0.0) is None


def test_style_fidelity():
    ref = {k: 100.0 for k in STYLE_KEYS}
    ref["curve_exit_dist_to_target_m"] = None
    got = dict(ref, dist_to_target_from_standstill_m=150.0, ax_p95_mps2=90.0)
    got["gg_area"] = None
    fid = style_fidelity(got, ref)
    assert set(fid) == set(STYLE_KEYS) | {"mean_rel_error"}
    assert fid["dist_to_target_from_standstill_m"] == pytest.approx(0.5)
    assert fid["ax_p95_mps2"] == pytest.approx(0.1)
    assert fid["curve_exit_dist_to_target_m"] is None
    assert fid["gg_area"] is None
    # Mean over the five defined keys: 0.5, 0.1 and three zeros.
    assert fid["mean_rel_error"] == pytest.approx(0.6 / 5)
    none = style_fidelity({}, ref)
    assert all(v is None for v in none.values())
    assert style_fidelity(got, ref, keys=("ax_p95_mps2",)) == {
        "ax_p95_mps2": pytest.approx(0.1),
        "mean_rel_error": pytest.approx(0.1),
    }


def test_metrics_of_a_drive_match_the_metrics_of_itself():
    m = drive_metrics(launch(1.0, 20.0, 30.0))
    fid = style_fidelity(m, m)
    assert fid["mean_rel_error"] == 0.0


# ----------------------------------------------------------------------------- sessions


def test_session_metrics_and_json(tmp_path):
    track_file = tmp_path / "exit-test.json"
    track_file.write_text(json.dumps(TRACK))
    track, trace = curve_drive()
    w = SessionWriter(
        tmp_path / "sessions",
        "alice",
        str(track_file),
        "policy",
        20.0,
        vehicle={"track_width_m": 1.6},
        policy_columns=True,
    )
    n = len(trace)
    lateral = np.zeros(n)
    # 6 m right of a lane that is itself 2.5 m right: past the 5 m half-width.
    lateral[100:110] = -6.0
    for i in range(n):
        row = {
            "t_s": trace.t_s[i],
            "steering": 0.0,
            "throttle": 0.5,
            "brake": 0.0,
            "speed_mps": trace.speed_mps[i],
            "vx_mps": trace.speed_mps[i],
            "vy_mps": 0.0,
            "ax_mps2": trace.ax_mps2[i],
            "ay_mps2": trace.ay_mps2[i],
            "yaw_rate_rps": 0.0,
            "x_m": 0.0,
            "y_m": 0.0,
            "yaw_rad": 0.0,
            "station_m": trace.station_m[i],
            "lateral_offset_m": lateral[i],
            "target_speed_mps": 20.0,
        }
        w.append({**row, **dict.fromkeys(POLICY_COLUMNS, 0.0), "guard": float(i in (5, 6, 50))})
    path = w.close()

    session = Session.open(path)
    t = trace_from_session(session)
    assert t.off_road is not None and t.guard is not None and t.progress_m is not None
    m = session_metrics(path)
    assert m["guard_interventions"] == 3
    assert m["off_road_events"] == 1
    assert m["curve_exit_dist_to_target_m"] == pytest.approx(68.0, abs=1.0)
    assert m["distance_m"] == pytest.approx(trace.station_m[-1] + 20.0 * DT, abs=0.01)
    assert m["duration_s"] == pytest.approx(session.meta.duration_s)

    out = write_metrics_json(tmp_path / "out" / "metrics.json", m)
    assert json.loads(out.read_text()) == m

    # A session whose track cannot be found still gets its track-free metrics.
    w = SessionWriter(tmp_path / "sessions", "bob", "no-such-track", "human", 20.0)
    for i in range(20):
        w.append({**row, "t_s": i * DT, "station_m": float(i)})
    m = session_metrics(w.close())
    assert m["off_road_events"] is None and m["curve_exit_dist_to_target_m"] is None
    assert m["guard_interventions"] == 0
