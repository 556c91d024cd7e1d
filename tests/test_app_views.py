"""Plot data, coverage merging and the panels' texts, without viser."""

from dataclasses import replace

import numpy as np
import pytest

from ndst_app.analysis.coverage import CoverageConfig, coverage_of_arrays
from ndst_app.analysis.metrics import style_fidelity
from ndst_app.analysis.verdict import DriveOutcome, ab_verdict
from ndst_app.app.live_coverage import LiveCoverage, merge
from ndst_app.app.plots import (
    DistanceTrace,
    GGCloud,
    SourceClouds,
    TimeWindow,
    friction_rings,
    shared_x_data,
    speed_plot_data,
    speed_with_ahead,
)
from ndst_app.app.state import Guidance, SetSpeedTarget
from ndst_app.app.texts import (
    HudBanner,
    HudState,
    coverage_html,
    envelope_note,
    excursion_note,
    guidance_text,
    hud_html,
    sessions_markdown,
    style_table_markdown,
)
from ndst_app.sim.track import load_track


def test_time_window_keeps_the_last_minute():
    w = TimeWindow(60.0, 10.0)
    for i in range(1000):
        w.append(i * 0.1, float(i), 20.0)
    t, v, g = w.data()
    assert t[-1] == pytest.approx(99.9) and t[0] >= 99.9 - 60.0 - 1e-9
    assert len(t) == len(v) == len(g) and (g == 20.0).all()
    w.append(0.0, 0.0, 0.0)  # a reset world restarts its clock
    assert len(w) == 1


def test_gg_cloud_keeps_one_point_per_cell():
    c = GGCloud(0.5)
    assert c.add(1.0, -2.0) and not c.add(1.1, -2.1)  # same cell
    assert c.add(3.0, 0.0)
    assert not c.add(float("nan"), 0.0)
    c.add_many(np.array([1.0, -4.0, np.nan]), np.array([-2.0, 1.0, 0.0]))
    ay, ax = c.points()
    assert len(c) == 3 and list(ay) == sorted(ay)
    assert (-4.0, 1.0) in set(zip(ay.tolist(), ax.tolist(), strict=True))


def test_shared_x_union_for_several_scatters():
    a = (np.array([2.0, 0.0]), np.array([20.0, 0.0]))
    b = (np.array([1.0]), np.array([10.0]))
    x, ya, yb = shared_x_data([a, b])
    assert list(x) == [0.0, 1.0, 2.0]
    assert ya[0] == 0.0 and np.isnan(ya[1]) and ya[2] == 20.0
    assert np.isnan(yb[0]) and yb[1] == 10.0
    x, y = shared_x_data([(np.zeros(0), np.zeros(0))])
    assert len(x) == 1 and np.isnan(y).all()  # uPlot needs one x even without points


def test_distance_trace_grid_and_reference_fill():
    d = DistanceTrace(5.0, 100.0)
    d.record(12.0, 7.0, 20.0)
    d.record(500.0, 9.0, 20.0)  # beyond the grid: ignored
    assert d.speed[2] == 7.0 and d.reached() == 3 and len(d.x) == d.n == 21
    ref = DistanceTrace(5.0, 100.0)
    ref.fill_from(np.array([0.0, 1.0, 50.0]), np.array([1.0, 3.0, 10.0]))
    assert ref.speed[0] == 2.0 and ref.speed[10] == 10.0 and np.isnan(ref.speed[5])


def test_live_coverage_sums_saved_and_take():
    track = load_track("circuit-train")
    cfg = CoverageConfig()
    # 12 s cruising at 10 m/s saved, 12 s more in the take: 24 s in that cell.
    saved = coverage_of_arrays(np.full(240, 10.0), np.zeros(240), np.arange(240.0), track, cfg)
    live = LiveCoverage(cfg)
    live.saved = saved
    for i in range(240):
        live.add_row(10.0, 0.0, 240.0 + i)
    view = live.view(track)
    assert view.cells["8-15"]["cruising"] == pytest.approx(24.0)
    assert not view.ok
    assert any("launches" in m for m in view.missing)
    # The emptiest cells are listed first.
    assert view.missing[2].endswith("0.0 of 10 s")
    assert merge([], cfg).total_s == 0.0


def test_live_coverage_leaves_out_a_take_s_excursions_as_personalize_does():
    from ndst_app.analysis.training_rows import IntentConfig

    track = load_track("circuit-train")
    wide = track.half_width_m + 1.0 - track.lane_offset_m  # a wheel beyond the road edge
    margins = IntentConfig()
    live = LiveCoverage(excursions=margins)
    every_row = LiveCoverage(excursions=None)
    for i in range(600):  # 30 s at 10 m/s, 1 s of it (t = 15-16 s) off the road
        t = i * 0.05
        offset = wide if 15.0 <= t < 16.0 else 0.0
        for c in (live, every_row):
            c.add_row(10.0, 0.0, 10.0 * t, offset, t)
    view, kept = live.view(track), every_row.view(track)
    # 3 s before, the 1 s off the road and 2 s after are not counted: 12.00-17.95 s, 120 rows.
    assert view.left_out_s == pytest.approx(120 * 0.05)
    assert view.total_s == pytest.approx(kept.total_s - 120 * 0.05)
    assert kept.left_out_s == 0.0
    assert "6 s off the road" in coverage_html(view) and "off the road" not in coverage_html(kept)
    # A new take starts clean.
    live.clear_take()
    assert live.view(track).total_s == 0.0


def test_hud_shows_speed_bars_and_warnings():
    car = HudState(12.5, 20.0, 0.3, 0.6, 0.0, 2, True)
    text = hud_html(HudBanner("Manual", recording=True, paused=True, rec_frames=40), [car])
    assert "45</span>" in text  # km/h
    assert "OFF ROAD" in text and "PAUSED" in text and "lap 2" in text
    assert "REC" not in hud_html(HudBanner("Manual"), [car])


def test_hud_says_a_guided_take_s_next_change():
    car = HudState(12.5, 20.0, 0.0, 0.6, 0.0, 0, False, guidance=Guidance(30.0, 180.4, False))
    assert "next: 30 m/s in 180 m" in hud_html(HudBanner("Manual"), [car])
    assert guidance_text(Guidance(6.5, 0.0, True)) == "STOP: stand still, then 6 m/s"
    assert guidance_text(Guidance(None, None, False)) == "guided: no change ahead"
    assert "next:" not in hud_html(HudBanner("Manual"), [HudState(1, 2, 0, 0, 0, 0, False)])


def test_speed_plot_data_with_the_targets_ahead():
    past = (np.array([0.0, 0.1, 0.2]), np.array([1.0, 2.0, 3.0]), np.array([20.0, 20.0, 20.0]))
    t, v, g, ahead = speed_with_ahead(past, (np.array([0.2, 1.0, 2.0]), np.array([20.0, 0, 0])))
    assert t.tolist() == [0.0, 0.1, 0.2, 1.0, 2.0]  # ascending: the point at now is not doubled
    assert np.isnan(v[3:]).all() and np.isnan(g[3:]).all()
    assert np.isnan(ahead[:2]).all() and ahead[2:].tolist() == [20.0, 0.0, 0.0]
    assert np.isnan(speed_with_ahead(past, None)[3]).all()


def test_the_drive_tab_target_lays_a_programme_from_where_the_car_is():
    track = load_track("circuit-train")
    target = SetSpeedTarget(track, True, 20.0, guided=True, seed=2)
    assert target.describe() == "guided:2" and target.upcoming(0.0) is None  # not laid yet
    # Laid at the first query: at 5 km of progress, station 600, its plan starts there.
    v = target.target(5000.0, 600.0, 0.0, 15.0)
    nxt = target.upcoming(5000.0)
    assert v > 0 and nxt is not None and nxt.in_m < 300.0
    d, g = target.ahead(5000.0, 400.0)
    assert d[0] == 0.0 and g[0] == v
    assert any("ndst-train" in n for n in target.notes())
    target.set_guided(False, 2)
    # Free driving: circuit-train has no zones, so the set speed.
    assert target.upcoming(5000.0) is None and target.describe() == "constant:20"
    assert target.target(5000.0, 600.0, 1.0, 15.0) == 20.0


def test_session_list_and_coverage_texts():
    assert "Enter a driver name" in sessions_markdown([], "")
    rows = [
        {
            "id": "s1",
            "track": "circuit-train",
            "source": "human",
            "duration_s": 61.0,
            "frames": 1220,
            "complete": False,
        }
    ]
    md = sessions_markdown(rows, "alice")
    cells = [c.replace("&nbsp;", "").strip() for c in md.splitlines()[-1].split("|")[1:-1]]
    assert cells == ["s1", "circuit-train", "human", "61", "1220", "incomplete"]
    # A gap before each header after the first: viser's tables have no cell padding.
    assert "| &nbsp;&nbsp;s | &nbsp;&nbsp;frames&nbsp;&nbsp; | training |" in md
    assert md.endswith("| incomplete |")
    live = LiveCoverage()
    html = coverage_html(live.view(None))
    assert "Still to drive" in html and "launches from standstill: 0 of 3" in html


def test_style_table_names_the_closer_drive():
    a = {"mean_speed_mps": 10.0, "gg_area": 1.0}
    b = {"mean_speed_mps": 14.0, "gg_area": 3.0}
    h = {"mean_speed_mps": 15.0, "gg_area": 3.2}
    fa = style_fidelity(a, h)
    fb = style_fidelity(b, h)
    clean = DriveOutcome("A (baseline)", 0, True, 3000.0)
    crashed = DriveOutcome("B (personalized)", 1, False, 989.0)
    md = style_table_markdown(
        a,
        b,
        h,
        ab_verdict(clean, replace(crashed, off_road_events=0, completed=True), fa, fb),
        fa,
        fb,
    )
    assert "Closer to you: B (personalized)" in md
    assert "| mean speed, m/s | 10 | 14 | 15 | &nbsp;&nbsp;B |" in md
    # A car that left the road cannot be the closer one, whatever its numbers.
    md = style_table_markdown(a, b, h, ab_verdict(clean, crashed, fa, fb), fa, fb)
    assert "Closer to you: A (baseline)" in md and "B (personalized) left the road" in md
    alone = style_table_markdown(a, b, None, None)
    assert "nothing to compare with" in alone


def test_the_verdict_calls_small_differences_noise_and_judges_each_measure():
    h = {"mean_speed_mps": 15.0, "gg_area": 3.0, "ax_p95_mps2": 1.0}
    a = {"mean_speed_mps": 14.6, "gg_area": 3.1, "ax_p95_mps2": 1.5}
    b = {"mean_speed_mps": 14.7, "gg_area": 2.0, "ax_p95_mps2": 1.0}
    ok_a, ok_b = DriveOutcome("A", 0, True, 1.0), DriveOutcome("B", 0, True, 1.0)
    v = ab_verdict(ok_a, ok_b, style_fidelity(a, h), style_fidelity(b, h))
    assert v.per_measure["mean_speed_mps"] == "tie"  # 2.7 % against 2.0 %
    assert v.per_measure["gg_area"] == "A" and v.per_measure["ax_p95_mps2"] == "B"
    assert v.closer is None and "No clear difference" in v.reason  # one measure each
    near = {"mean_speed_mps": 14.5}
    v = ab_verdict(ok_a, ok_b, style_fidelity(near, h), style_fidelity(near, h))
    assert v.closer is None
    both = ab_verdict(
        DriveOutcome("A", 0, False, 10.0),
        DriveOutcome("B", 2, True, 1.0),
        style_fidelity(a, h),
        style_fidelity(b, h),
    )
    assert (
        both.closer is None and "did not finish" in both.reason and "left the road" in both.reason
    )


def test_loss_curve_data_and_axis():
    from ndst_app.app.jobs import JobState
    from ndst_app.app.training import loss_plot_data, loss_scales, nice_ceiling

    assert [nice_ceiling(v) for v in (0.0031, 0.02, 0.5, 1.0, 7.0)] == [0.005, 0.02, 0.5, 1.0, 10.0]
    s = JobState(train_loss=[(0.5, 0.04), (1.0, 0.03)], val_loss=[(1.0, 0.035)])
    x, train, val = loss_plot_data(s)
    assert list(x) == [0.5, 1.0, 1.0]
    assert np.isfinite(train).sum() == 2 and np.isfinite(val).sum() == 1
    assert loss_scales(s)["y"]["range"] == (0.0, 0.05)


def test_guard_note_names_the_rules_acting_now_and_their_counts():
    from ndst_app.app.texts import guard_note
    from ndst_app.drivers.guard_rules import BIT, GUARD_RULES

    counts = dict.fromkeys(GUARD_RULES, 0) | {"launch": 12, "target_speed": 3}
    note = guard_note(counts, float(BIT["target_speed"]))
    assert note.startswith("Guard now: your speed over the target.")
    assert "launch from standstill 12" in note
    assert guard_note(dict.fromkeys(GUARD_RULES, 0), 0.0) == ""


def test_gg_rings_and_one_cloud_per_driver():
    ay, ax = friction_rings((0.5, 1.0), per_ring=8)
    r = np.hypot(ay, ax)
    assert len(r) == 16 and np.allclose(sorted(set(np.round(r, 6))), [0.5 * 9.81, 9.81])
    clouds = SourceClouds(0.5)
    clouds.add("you", 1.0, 2.0)
    clouds.add("autopilot", -3.0, 1.0)
    clouds.add("autopilot", -3.0, 1.0)  # the same cell
    assert len(clouds.clouds["you"]) == 1 and len(clouds.clouds["autopilot"]) == 1
    x, rings, you, auto = shared_x_data(
        [(ay, ax)] + [clouds.clouds[k].points() for k in SourceClouds.SOURCES]
    )
    assert np.isfinite(rings).sum() == 16 and np.nanmax(you) == 2.0 and np.nanmax(auto) == 1.0
    clouds.clear()
    assert len(clouds) == 0


def test_pb_switches_are_marked_on_the_speed_plot():
    w = TimeWindow(60.0, 10.0)
    for i in range(5):
        w.append(i * 0.1, 10.0 + i, 20.0)
        if i == 2:
            w.mark_pb(False)
        if i == 4:
            w.mark_pb(True)
    ahead = (np.array([1.0, 2.0]), np.array([25.0, 25.0]))
    t, v, g, a, on, off = speed_plot_data(w, ahead)
    assert len(t) == len(on) == len(off) == 7  # 5 samples, then 2 targets ahead
    assert np.flatnonzero(np.isfinite(off)).tolist() == [2] and off[2] == 12.0
    assert np.flatnonzero(np.isfinite(on)).tolist() == [4] and on[4] == 14.0
    w.clear()
    w.mark_pb(True)  # nothing to mark on an empty window
    assert len(w) == 0


def test_the_3d_view_has_a_sky_not_white():
    from ndst_app.app.scene import HAZE_RGB, SKY_TOP_RGB, sky_gradient

    sky = sky_gradient(100)
    assert sky.shape[0] == 100 and sky.shape[2] == 3 and sky.dtype == np.uint8
    assert tuple(sky[0, 0]) == SKY_TOP_RGB and tuple(sky[-1, 0]) == HAZE_RGB
    assert (sky.reshape(-1, 3) < 250).any(axis=1).all()  # no white row


def test_the_done_message_names_a_slow_takes_limit_and_the_track_that_lifts_it():
    slow = {
        "max_speed_mps": 24.0,
        "overshoot_mps": 0.0,
        "ay_max_mps2": 2.0,
        "decel_mps2": 2.5,
        "curve_ay_mps2": [None] * 7,
        "curve_ratio": 0.7,
    }
    note = envelope_note(slow)
    assert "at most 24.7 m/s" in note and "never went above 24 m/s" in note
    assert "personal-train" in note
    fast = envelope_note(slow | {"max_speed_mps": 32.0})
    assert "at most 33.0 m/s" in fast and "personal-train" not in fast
    # Cut short on the way to 29 m/s: the PB may go on to 29, and no track needs naming.
    heading = envelope_note(slow | {"aimed_speed_mps": 29.0})
    assert "at most 29.9 m/s" in heading and "still accelerating toward" in heading
    assert "your fastest was 24.0 m/s" in heading and "personal-train" not in heading
    free = envelope_note(slow | {"taught_target_mps": [0.0, 20.0]})
    assert "A target above 20 m/s reads as 20 m/s" in free
    assert envelope_note(None) == "" and envelope_note(slow | {"max_speed_mps": "x"}) == ""
    assert "13 s of your take around times off the road" in excursion_note(12.95)
    assert "0.3 s of" in excursion_note(0.3)
    assert excursion_note(0.0) == excursion_note(None) == ""
