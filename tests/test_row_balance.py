"""Row balancing: rare situations are repeated in each training epoch, validation never."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ndst_app.analysis.row_balance import BalanceConfig, band_ids
from ndst_app.nn.balance import MAX_REPEAT, MIN_GROUP_ROWS, balanced_rows, epoch_order, row_repeats


def test_bands_separate_speed_pedal_and_road_ahead():
    speed = np.array([0.0, 5.0, 30.0, 30.0, 30.0, 30.0])
    pedal = np.array([0.0, 0.5, 0.5, -0.5, 0.0, 0.0])
    curvature = np.array([0.0, 0.0, 0.0, 0.0, 1 / 550, 1 / 60])
    ids = band_ids(speed, pedal, curvature)
    assert len(set(ids.tolist())) == 6
    # Same situation, same band; the sign of the curvature does not matter.
    assert band_ids([30.0], [0.0], [-1 / 550])[0] == ids[4]


def test_bad_band_edges_are_refused():
    with pytest.raises(ValueError, match="speed_edges_mps"):
        BalanceConfig(speed_edges_mps=(8.0, 0.5))


def test_a_rare_band_is_repeated_and_the_common_one_is_not():
    bands = np.array([0] * 900 + [1] * 100)
    rows = np.arange(1000)
    rep = row_repeats(bands, rows, 0.5)
    assert set(rep[:900]) == {1} and set(rep[900:]) == {3}  # sqrt(900 / 100)
    assert np.array_equal(row_repeats(bands, rows, 0.0), np.ones(1000, int))
    epoch = balanced_rows(bands, rows, 1.0)
    assert np.count_nonzero(bands[epoch] == 1) == 800  # capped at MAX_REPEAT = 8 x 100
    assert MAX_REPEAT == 8


def test_a_band_of_a_few_rows_is_noise_and_not_boosted():
    bands = np.array([0] * 1000 + [1] * (MIN_GROUP_ROWS - 1))
    assert row_repeats(bands, np.arange(len(bands)), 1.0).max() == 1


def test_counts_come_from_the_given_rows_only():
    bands = np.array([0] * 100 + [1] * 100)
    train = np.concatenate([np.arange(100), np.arange(100, 125)])  # band 1 held out mostly
    rep = row_repeats(bands, train, 1.0)
    assert set(rep[100:]) == {4}


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.integers(0, 5), min_size=1, max_size=300),
    st.floats(0.0, 1.0),
)
def test_every_row_stays_and_no_row_exceeds_the_cap(band_list, strength):
    bands = np.array(band_list)
    rows = np.arange(len(bands))
    epoch = balanced_rows(bands, rows, strength)
    counts = np.bincount(epoch, minlength=len(bands))
    assert counts.min() >= 1 and counts.max() <= MAX_REPEAT
    # Within a band every row is repeated equally.
    for b in np.unique(bands):
        assert len(set(counts[bands == b].tolist())) == 1


def test_a_negative_strength_is_refused():
    with pytest.raises(ValueError, match="strength"):
        row_repeats(np.zeros(3, int), np.arange(3), -0.1)


def test_a_weighted_epoch_draws_rare_rows_more_often_at_the_same_length():
    bands = np.array([0] * 900 + [1] * 100)
    rows = np.arange(1000)
    rng = np.random.default_rng(0)
    plain = epoch_order(rows, None, rng)
    assert sorted(plain.tolist()) == rows.tolist()  # every row once
    weights = row_repeats(bands, rows, 0.5).astype(float)  # rare rows x3
    drawn = np.concatenate([epoch_order(rows, weights, rng) for _ in range(20)])
    assert len(drawn) == 20 * 1000
    share = np.mean(bands[drawn] == 1)
    assert 0.22 < share < 0.28  # 300 / 1200 = 0.25, against 0.10 unweighted
    with pytest.raises(ValueError, match="weights"):
        epoch_order(rows, np.zeros(1000), rng)
