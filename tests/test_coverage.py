"""Data coverage on hand-made traces whose cell times and counts are known exactly."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ndst_app.analysis.coverage import (
    PHASES,
    CoverageConfig,
    band_labels,
    coverage_of_arrays,
    coverage_of_sessions,
)
from ndst_app.data.session import Session, SessionWriter, update_meta
from ndst_app.sim.track import track_from_dict

HZ = 20.0
DT = 1.0 / HZ
R = 10.0
ARC_90 = {"type": "arc", "radius_m": R, "angle_deg": 90, "direction": "left"}
ARC_180 = {"type": "arc", "radius_m": R, "angle_deg": 180, "direction": "left"}
STRAIGHT = {"type": "straight", "length_m": 50.0}
# Straight, two consecutive 90 degree arcs (one curve), straight, one 180 degree arc.
LOOP = {
    "name": "loop",
    "road_width_m": 8.0,
    "lane_offset_m": 0.0,
    "closed": True,
    "pieces": [STRAIGHT, ARC_90, ARC_90, STRAIGHT, ARC_180],
}
# The same loop begun in the curve: its first entry is at station 0, reached over the wrap.
LOOP_WRAP = {**LOOP, "name": "loop-wrap", "pieces": [ARC_180, STRAIGHT, ARC_90, ARC_90, STRAIGHT]}
OPEN = {**LOOP, "name": "open", "closed": False, "pieces": [STRAIGHT, ARC_90, STRAIGHT]}
# Four curves 1 km apart, then a straight long enough for the rich trace's 6.75 km.
LONG_STRAIGHT = {"type": "straight", "length_m": 1000.0}
FOUR_CURVES = {
    **OPEN,
    "name": "four-curves",
    "pieces": [LONG_STRAIGHT, ARC_90] * 4 + [{"type": "straight", "length_m": 3000.0}],
}


def ramp(v0: float, v1: float, a: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant |a| from v0 to v1, sampled mid-step so that no sample lies on a band edge."""
    n = round(abs(v1 - v0) / (a * DT))
    sign = 1.0 if v1 > v0 else -1.0
    v = v0 + sign * a * (np.arange(n) + 0.5) * DT
    return v, np.full(n, sign * a)


def hold(v: float, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    n = round(seconds * HZ)
    return np.full(n, v), np.zeros(n)


def join(*parts: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def integrate(speed: np.ndarray, start_m: float = 0.0) -> np.ndarray:
    return start_m + np.concatenate([[0.0], np.cumsum(speed[:-1]) * DT])


def hand_trace() -> tuple[np.ndarray, np.ndarray]:
    """0 -> 25 m/s at 2.5 m/s^2 (10 s), 20 s at 25 m/s, 25 -> 0 at 5 m/s^2 (5 s), 1 s stopped.

    Accelerating, v = 0.125 (k + 0.5): 4 rows below 0.5 m/s, then 60, 56, 56 and 24 rows in
    the bands up to 28. Braking, v = 25 - 0.25 (k + 0.5): 12, 28, 28 and 30 rows from the top
    band down, then 2 below 0.5 m/s.
    """
    return join(ramp(0.0, 25.0, 2.5), hold(25.0, 20.0), ramp(25.0, 0.0, 5.0), hold(0.0, 1.0))


# Each row judged by its own ax (no averaging, no held-speed rule): the hand-made traces'
# counts below are row counts.
ROWWISE = CoverageConfig(phase_window_s=0.0, hold_window_s=0.0)

HAND_CELLS = {
    "0.5-8": {"accelerating": 3.0, "cruising": 0.0, "braking": 1.5},
    "8-15": {"accelerating": 2.8, "cruising": 0.0, "braking": 1.4},
    "15-22": {"accelerating": 2.8, "cruising": 0.0, "braking": 1.4},
    "22-28": {"accelerating": 1.2, "cruising": 20.0, "braking": 0.6},
    "28-60": {"accelerating": 0.0, "cruising": 0.0, "braking": 0.0},
}


def assert_cells(got: dict[str, dict[str, float]], want: dict[str, dict[str, float]]) -> None:
    assert list(got) == list(want)
    for band, phases in want.items():
        assert list(got[band]) == list(PHASES)
        for p, s in phases.items():
            assert got[band][p] == pytest.approx(s, abs=1e-9), (band, p)


def test_hand_trace_cells_and_launch():
    v, ax = hand_trace()
    cov = coverage_of_arrays(v, ax, cfg=ROWWISE)
    assert_cells(cov.cells, HAND_CELLS)
    assert cov.standstill_s == pytest.approx((4 + 2 + 20) * DT)
    assert cov.total_s == pytest.approx(36.0)
    assert cov.launches == 1
    assert cov.curve_approaches == 0
    assert "braking at 22-28 m/s: 0.6 s of 10 s needed" in cov.gaps
    assert "cruising at 22-28 m/s: 20 s of 10 s needed" not in cov.gaps
    assert any("not counted" in n for n in cov.notes)


def test_band_labels_and_speeds_outside_the_bands():
    assert band_labels(CoverageConfig()) == ["0.5-8", "8-15", "15-22", "22-28", "28-60"]
    v = np.array([70.0, 70.0, np.nan, 10.0])
    ax = np.array([0.0, 0.0, 0.0, np.nan])
    cov = coverage_of_arrays(v, ax)
    assert cov.total_s == pytest.approx(4 * DT)
    assert sum(sum(p.values()) for p in cov.cells.values()) == 0.0
    assert any("60 m/s" in n for n in cov.notes)
    assert any("finite" in n for n in cov.notes)


def stations(track_dict: dict, start_m: float, laps: float, step_m: float = 0.75) -> np.ndarray:
    track = track_from_dict(track_dict)
    n = round(laps * track.length_m / step_m) + 1
    return track.wrap(start_m + step_m * np.arange(n))


@pytest.mark.parametrize(
    ("track_dict", "start_m"),
    [(LOOP, 0.0), (LOOP, 140.0), (LOOP_WRAP, 5.0), (LOOP_WRAP, 100.0)],
)
def test_curve_approaches_over_two_laps(track_dict, start_m):
    track = track_from_dict(track_dict)
    s = stations(track_dict, start_m, laps=2.0)
    assert np.any(np.diff(s) < 0)  # the recorded station does wrap
    v = np.full(len(s), 15.0)
    cov = coverage_of_arrays(v, np.zeros(len(s)), station_m=s, track=track)
    # Two curves a lap; the two consecutive 90 degree arcs are one curve.
    assert cov.curve_approaches == 4


def test_curve_entry_over_the_wrap_counts_once_per_lap():
    track = track_from_dict(LOOP_WRAP)
    # From the last straight over the start line into the first arc, once.
    s = track.wrap(np.arange(track.length_m - 10.0, track.length_m + 10.0, 0.75))
    cov = coverage_of_arrays(np.full(len(s), 15.0), np.zeros(len(s)), s, track)
    assert cov.curve_approaches == 1


def test_curve_approaches_forward_only_and_not_by_jumps():
    track = track_from_dict(OPEN)  # one curve, entered at station 50
    zeros = np.zeros(5)

    def count(s: list[float]) -> int:
        a = np.asarray(s, dtype=float)
        return coverage_of_arrays(np.full(len(a), 5.0), np.zeros(len(a)), a, track).curve_approaches

    assert count([48.0, 49.0, 50.5, 51.0]) == 1
    # Rocking over the entry and driving on is still one approach.
    assert count([49.0, 50.5, 49.5, 50.5, 49.8, 51.0, 52.0]) == 1
    # Backing out of the curve over its entry is no approach.
    assert count([52.0, 51.0, 50.0, 49.0]) == 0
    # A reset that jumps over the entry is no approach.
    assert count([40.0, 40.5, 60.0, 60.5]) == 0
    # Without a track nothing is counted.
    cov = coverage_of_arrays(zeros, zeros, np.linspace(45.0, 55.0, 5))
    assert cov.curve_approaches == 0
    assert any("not counted" in n for n in cov.notes)


def rich_trace() -> tuple[np.ndarray, np.ndarray]:
    """Three launches to 30 m/s at 0.5 m/s^2, cruising in every band (6 s: the
    averaging window takes about 1 s of each end), braking back to 0."""
    rep = join(
        hold(0.0, 2.0),
        ramp(0.0, 5.0, 0.5),
        hold(5.0, 6.0),
        ramp(5.0, 12.0, 0.5),
        hold(12.0, 6.0),
        ramp(12.0, 18.0, 0.5),
        hold(18.0, 6.0),
        ramp(18.0, 25.0, 0.5),
        hold(25.0, 6.0),
        ramp(25.0, 30.0, 0.5),
        hold(30.0, 6.0),
        ramp(30.0, 0.0, 0.5),
    )
    return join(rep, rep, rep, hold(0.0, 2.0))


def test_rich_trace_is_ok():
    track = track_from_dict(FOUR_CURVES)
    v, ax = rich_trace()
    station = integrate(v)
    assert station[-1] < track.length_m
    cov = coverage_of_arrays(v, ax, station, track)
    assert cov.launches == 3
    assert cov.curve_approaches == 4
    assert all(s >= 10.0 for phases in cov.cells.values() for s in phases.values())
    assert cov.gaps == []
    assert cov.ok()
    assert "no gaps" in cov.table()
    assert json.loads(json.dumps(cov.to_dict()))["ok"] is True
    # One more curve needed is exactly one gap.
    stricter = CoverageConfig(min_curve_approaches=5)
    assert coverage_of_arrays(v, ax, station, track, stricter).gaps == ["curve approaches: 4 of 5"]


def test_gaps_name_the_missing_situations():
    v, ax = hold(25.0, 60.0)
    cov = coverage_of_arrays(v, ax)
    assert not cov.ok()
    assert "braking at 22-28 m/s: 0 s of 10 s needed" in cov.gaps
    assert "accelerating at 0.5-8 m/s: 0 s of 10 s needed" in cov.gaps
    # Above the speeds this drive asked for is still a gap.
    assert "cruising at 28-60 m/s: 0 s of 10 s needed" in cov.gaps
    assert "launches from standstill: 0 of 3" in cov.gaps
    assert "curve approaches: 0 of 4" in cov.gaps
    assert not any(g.startswith("cruising at 22-28") for g in cov.gaps)
    assert len(cov.gaps) == 5 * 3 - 1 + 2
    table = cov.table()
    for label in band_labels(CoverageConfig()):
        assert label in table
    assert "launches from standstill: 0 of 3" in table
    assert table.splitlines()[4].split()[2] == "60.0"  # 22-28 row, cruising column
    # Minimums of 0 ask for nothing.
    none_needed = CoverageConfig(min_seconds_per_cell=0, min_launches=0, min_curve_approaches=0)
    assert coverage_of_arrays(v, ax, cfg=none_needed).ok()


def test_phase_is_read_from_the_averaged_ax():
    # A gentle driver near its top speed: 0.05 m/s^2 for 60 s is acceleration.
    v, ax = ramp(25.0, 28.0, 0.05)
    cov = coverage_of_arrays(v, ax)
    assert cov.cells["22-28"]["accelerating"] == pytest.approx(60.0)
    # Keyboard pulses around a held speed (+-0.6 m/s^2 every 0.5 s) are cruising (but for
    # the drive's first and last second, where the window is cut short) ...
    pulses = np.where((np.arange(600) // 10) % 2 == 0, 0.6, -0.6)
    held = np.full(600, 25.0)
    assert coverage_of_arrays(held, pulses).cells["22-28"]["cruising"] >= 28.0
    # ... where each row's own ax would call half of them accelerating, half braking.
    rowwise = coverage_of_arrays(held, pulses, cfg=ROWWISE).cells["22-28"]
    assert rowwise == {"accelerating": 15.0, "cruising": 0.0, "braking": 15.0}
    # The window never reaches into another drive, and a NaN row is in no mean.
    ax = np.concatenate([np.zeros(200), np.ones(200)])
    ids = np.repeat([0, 1], 200)
    split = coverage_of_arrays(np.full(400, 25.0), ax, segment_ids=ids).cells["22-28"]
    assert split["cruising"] == pytest.approx(10.0) and split["accelerating"] == pytest.approx(10.0)
    joined = coverage_of_arrays(np.full(400, 25.0), ax).cells["22-28"]
    assert joined["accelerating"] > 10.0
    ax[100] = np.nan
    assert coverage_of_arrays(np.full(400, 25.0), ax, segment_ids=ids).cells["22-28"][
        "cruising"
    ] == pytest.approx(9.95)
    with pytest.raises(ValueError, match="phase_window_s"):
        CoverageConfig(phase_window_s=-1.0)
    with pytest.raises(ValueError, match="trend_window_s"):
        CoverageConfig(trend_window_s=math.nan)


def keyboard_hold(seconds: float, v0: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A person holding about v0 with the throttle key: on for 0.7-1.3 s (+0.8 m/s^2), off
    for as long (drag and rolling resistance, -0.5 m/s^2 at 25 m/s), the key pressed again
    once the speed has sagged below v0; the speed follows ax."""
    rng = np.random.default_rng(seed)
    ax, v, on, left = [], v0, True, rng.uniform(0.7, 1.3)
    for _ in range(round(seconds * HZ)):
        a = 0.8 if on else -0.5
        ax.append(a)
        v += a * DT
        left -= DT
        if left <= 0:
            on = not on if on else v < v0  # lift off after the pulse; press again when slow
            left = rng.uniform(0.7, 1.3)
    ax = np.asarray(ax)
    return v0 + integrate(ax), ax


def test_keyboard_pulses_around_a_held_speed_are_cruising():
    for seed in range(3):
        v, ax = keyboard_hold(60.0, 25.0, seed)
        assert np.ptp(v) < 1.6 and abs(v[-1] - v[0]) < 0.5  # held, with a sawtooth on it
        # The 2 s mean swings past the threshold: the averaged ax alone calls most of it
        # accelerating or braking, as it did for keyboard takes.
        before = coverage_of_arrays(v, ax, cfg=CoverageConfig(hold_window_s=0.0)).cells
        assert before["22-28"]["cruising"] < 12.0
        after = coverage_of_arrays(v, ax).cells["22-28"]
        assert after["cruising"] >= 35.0, seed
        # The same pulses on a slow climb of 0.06 m/s^2 (style A near 30 m/s) stay mostly
        # accelerating.
        t = np.arange(len(ax)) * DT
        climb = coverage_of_arrays(v + 0.06 * t, ax + 0.06).cells
        assert climb["22-28"]["accelerating"] + climb["28-60"]["accelerating"] >= 35.0, seed


def test_gap_seconds_round_down():
    v, ax = hold(25.0, 9.96)  # 199 rows: 9.95 s
    cov = coverage_of_arrays(v, ax)
    assert "cruising at 22-28 m/s: 9.9 s of 10 s needed" in cov.gaps


def test_segment_ids_stop_a_launch_bridging_drives():
    stop, _ = hold(0.0, 1.0)
    go, _ = hold(10.0, 1.0)
    mid, _ = hold(4.0, 1.0)
    v = np.concatenate([stop, go])
    ax = np.zeros(len(v))
    assert coverage_of_arrays(v, ax).launches == 1
    ids = np.repeat([0, 1], [len(stop), len(go)])
    assert coverage_of_arrays(v, ax, segment_ids=ids).launches == 0
    # Segments are runs of equal ids: a drive in between breaks A ... A too.
    v3 = np.concatenate([stop, mid, go])
    ids3 = np.repeat(["a", "b", "a"], [len(stop), len(mid), len(go)])
    assert coverage_of_arrays(v3, np.zeros(len(v3)), segment_ids=ids3).launches == 0
    # Within one segment a launch counts, and one standstill launches once.
    v4 = np.concatenate([stop, go, stop, mid, go, go])
    ids4 = np.zeros(len(v4))
    assert coverage_of_arrays(v4, np.zeros(len(v4)), segment_ids=ids4).launches == 2


def test_left_out_rows_are_not_counted_and_break_a_launch():
    stop, _ = hold(0.0, 1.0)
    go, _ = hold(10.0, 1.0)
    v = np.concatenate([stop, go])
    ax = np.zeros(len(v))
    whole = coverage_of_arrays(v, ax)
    assert whole.launches == 1 and whole.left_out_s == 0.0
    gap = np.zeros(len(v), bool)
    gap[len(stop) - 2 : len(stop) + 3] = True  # 5 rows around the moment it moves off
    cut = coverage_of_arrays(v, ax, left_out=gap)
    assert cut.launches == 0  # no launch is pieced together across the rows left out
    assert cut.left_out_s == pytest.approx(5 * 0.05)
    assert cut.total_s == pytest.approx(whole.total_s - 5 * 0.05)
    assert coverage_of_arrays(v, ax, left_out=np.ones(len(v), bool)).total_s == 0.0
    with pytest.raises(ValueError, match="left_out has shape"):
        coverage_of_arrays(v, ax, left_out=gap[:-1])


def test_curve_approaches_do_not_bridge_segments():
    track = track_from_dict(OPEN)
    s = np.array([48.0, 49.0, 51.0, 52.0])
    v, ax = np.full(4, 5.0), np.zeros(4)
    assert coverage_of_arrays(v, ax, s, track, segment_ids=[0, 0, 1, 1]).curve_approaches == 0
    assert coverage_of_arrays(v, ax, s, track, segment_ids=[0, 0, 0, 1]).curve_approaches == 1


def test_bad_input_is_refused():
    with pytest.raises(ValueError):
        coverage_of_arrays(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError):
        coverage_of_arrays(np.zeros(3), np.zeros(3), segment_ids=[0, 1])
    with pytest.raises(ValueError):
        CoverageConfig(speed_bands_mps=(0.5, 8.0, 8.0))
    with pytest.raises(ValueError):
        CoverageConfig(launch_speed_mps=0.2)


# ----------------------------------------------------------------------------- sessions


def write_session(tmp_path, track: str, v: np.ndarray, ax: np.ndarray, station: np.ndarray):
    with SessionWriter(tmp_path / "sessions", "alice", track, "scripted", HZ) as w:
        for k in range(len(v)):
            row = {
                c: 0.0
                for c in (
                    "steering",
                    "throttle",
                    "brake",
                    "vy_mps",
                    "ay_mps2",
                    "yaw_rate_rps",
                    "x_m",
                    "y_m",
                    "yaw_rad",
                    "lateral_offset_m",
                )
            }
            row.update(
                t_s=k * DT,
                speed_mps=v[k],
                vx_mps=v[k],
                ax_mps2=ax[k],
                station_m=station[k],
                target_speed_mps=25.0,
            )
            w.append(row, image=None)
    return w.path


def test_coverage_of_sessions_honours_exclusions(tmp_path):
    track_file = tmp_path / "loop.json"
    track_file.write_text(json.dumps(LOOP), encoding="utf-8")
    track = track_from_dict(LOOP)
    v, ax = hand_trace()
    station = track.wrap(integrate(v))
    path = write_session(tmp_path, str(track_file), v, ax, station)

    whole = coverage_of_sessions([Session.open(path)], ROWWISE)
    assert_cells(whole.cells, HAND_CELLS)
    assert whole.total_s == pytest.approx(36.0)
    assert whole.launches == 1
    expected = coverage_of_arrays(v, ax, station, track).curve_approaches
    assert expected > 4
    assert whole.curve_approaches == expected

    # The first 10 s of cruising (rows 200..399, ends included) are left out of training.
    meta = update_meta(path, excluded=((10.0, 19.975),))
    assert meta.excluded == ((10.0, 19.975),)
    cut = coverage_of_sessions([Session.open(path)], ROWWISE)
    assert cut.total_s == pytest.approx(26.0)
    assert cut.cells["22-28"]["cruising"] == pytest.approx(10.0)
    assert cut.cells["22-28"]["braking"] == pytest.approx(0.6)
    assert cut.launches == 1
    assert cut.curve_approaches < whole.curve_approaches
    kept = np.ones(len(v), dtype=bool)
    kept[200:400] = False
    ids = np.repeat([0, 1], [200, len(v) - 400])
    parts = coverage_of_arrays(v[kept], ax[kept], station[kept], track, segment_ids=ids)
    assert cut.curve_approaches == parts.curve_approaches

    update_meta(path, excluded_all=True)
    none = coverage_of_sessions([Session.open(path)])
    assert none.total_s == 0.0
    assert none.launches == 0
    assert any("wholly excluded" in n for n in none.notes)


def test_coverage_of_sessions_with_an_unknown_track(tmp_path):
    v, ax = hand_trace()
    a = write_session(tmp_path, "no-such-track", v, ax, integrate(v))
    b = write_session(tmp_path, "no-such-track", v, ax, integrate(v))
    cov = coverage_of_sessions([Session.open(a), Session.open(b)], ROWWISE)
    assert cov.curve_approaches == 0
    assert cov.launches == 2
    assert cov.total_s == pytest.approx(72.0)
    assert cov.cells["22-28"]["cruising"] == pytest.approx(40.0)
    assert "curve approaches: 0 of 4" in cov.gaps
    assert sum("not counted" in n for n in cov.notes) == 2
    assert math.isclose(coverage_of_sessions([]).total_s, 0.0)
