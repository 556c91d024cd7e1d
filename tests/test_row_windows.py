"""Windows clipped to their run: against a plain per-row loop, and at a seam between drives."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ndst_app.drivers.envelope import DriverEnvelope
from ndst_app.row_windows import (
    recent_max,
    rows_into_run,
    runs_of_picks,
    stretches,
    window_mean,
)

values = st.lists(
    st.one_of(st.floats(-50, 50), st.just(float("nan"))), min_size=1, max_size=60
).map(np.array)


def runs_for(n: int, cuts: list[int]) -> np.ndarray:
    runs = np.zeros(n, dtype=np.int64)
    for c in sorted({c for c in cuts if 0 < c < n}):
        runs[c:] += 1
    return runs


@settings(max_examples=150, deadline=None)
@given(values, st.lists(st.integers(0, 60), max_size=4), st.integers(0, 8))
def test_window_mean_is_the_mean_of_the_finite_rows_of_its_run_within_reach(x, cuts, half):
    runs = runs_for(len(x), cuts)
    got = window_mean(x, runs, half)
    for i in range(len(x)):
        if not np.isfinite(x[i]):
            assert np.isnan(got[i])
            continue
        near = [x[j] for j in range(len(x)) if abs(j - i) <= half and runs[j] == runs[i]] or [x[i]]
        near = [v for v in near if np.isfinite(v)]
        assert np.isclose(got[i], np.mean(near), atol=1e-9)


@settings(max_examples=150, deadline=None)
@given(values, st.lists(st.integers(0, 60), max_size=4), st.integers(0, 8))
def test_recent_max_looks_back_only_within_its_run(x, cuts, window):
    runs = runs_for(len(x), cuts)
    got = recent_max(x, runs, window)
    clean = np.where(np.isfinite(x), x, -np.inf)
    for i in range(len(x)):
        back = [clean[j] for j in range(max(0, i - window), i + 1) if runs[j] == runs[i]]
        assert got[i] == max(back)


def test_runs_start_at_each_drive_and_at_each_gap_within_one():
    picks = [np.array([0, 1, 2, 5, 6]), np.array([], dtype=int), np.array([3, 4])]
    assert stretches(picks[0]).tolist() == [0, 0, 0, 1, 1]
    runs = runs_of_picks(picks)
    assert runs.tolist() == [0, 0, 0, 1, 1, 2, 2]
    assert rows_into_run(runs).tolist() == [0, 1, 2, 0, 1, 0, 1]
    assert runs_of_picks([]).size == 0


def test_a_target_steady_across_a_seam_is_not_counted_as_steady_after_it():
    """Two takes end to end at the same target: a minute held 1 m/s under it, then 8 s at
    0.5 m/s over it. As one drive, the target reads as steady for those 8 s (its history is
    the other take's), so they count and the driver seems to reach the target; as two runs,
    8 s are too few to tell, and the level is the first take's."""
    hz = 20
    n1, n2 = 60 * hz, 8 * hz
    speed = np.concatenate([np.full(n1, 19.0), np.full(n2, 20.5)])
    target = np.full(n1 + n2, 20.0)
    ax, zeros, clear = np.zeros(n1 + n2), np.zeros(n1 + n2), np.full(n1 + n2, 40.0)
    env = DriverEnvelope.measure(speed, target, ax, zeros, zeros)
    assert env.with_own_offset(speed, target, ax, clear).own_offset_mps is None
    runs = runs_of_picks([np.arange(n1), np.arange(n2)])
    two = DriverEnvelope.measure(speed, target, ax, zeros, zeros, runs=runs)
    assert np.isclose(two.with_own_offset(speed, target, ax, clear, runs).own_offset_mps, -1.0)


def test_runs_of_the_wrong_length_are_refused():
    v = np.full(10, 5.0)
    try:
        DriverEnvelope.measure(v, v, v, v, v, runs=np.zeros(3))
    except ValueError as e:
        assert "runs has shape" in str(e)
    else:
        raise AssertionError("a runs array of the wrong length was accepted")
