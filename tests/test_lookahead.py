"""The road-ahead input (an option of the PB): bins of curvature ahead of a station."""

import numpy as np
import pytest

from ndst_app.sim.lookahead import LookaheadConfig, curvature_lookahead
from ndst_app.sim.track import load_track, track_from_dict


def test_bins_show_where_the_arc_begins_and_how_sharp_it_is():
    track = load_track("ndst-train")  # an arc of R 549.83 m starts at 1000 m
    cfg = LookaheadConfig()
    assert cfg.size == 8
    ahead = curvature_lookahead(track, [0.0, 640.0, 990.0], cfg)
    assert ahead.shape == (3, 8) and ahead.dtype == np.float32
    assert not ahead[0].any()  # 400 m of straight ahead
    # 360 m before the arc: only the last bin (350-400 m) reaches into it.
    assert not ahead[1, :7].any()
    assert ahead[1, 7] == pytest.approx(200.0 / 549.83, rel=1e-3)
    assert ahead[2] == pytest.approx(np.full(8, 200.0 / 549.83), rel=1e-3)


def test_a_closed_track_wraps_and_an_open_one_ends_straight():
    loop = load_track("ndst-train")  # its last arc ends at the start line
    assert curvature_lookahead(loop, loop.length_m - 60.0, LookaheadConfig())[0, 0] > 0
    assert not curvature_lookahead(loop, loop.length_m - 60.0, LookaheadConfig())[0, 2:].any()
    arc = {"type": "arc", "radius_m": 100.0, "angle_deg": 30, "direction": "right"}
    pieces = [{"type": "straight", "length_m": 100.0}, arc]
    road = track_from_dict(
        {
            "name": "s-then-arc",
            "road_width_m": 8.0,
            "lane_offset_m": 0.0,
            "closed": False,
            "pieces": pieces,
        }
    )
    ahead = curvature_lookahead(road, 60.0, LookaheadConfig(horizon_m=200.0))[0]
    # From 60 m: the arc (52 m long, right-hand: the sign is dropped) 40-92 m ahead, then
    # the road's end, counted as straight.
    assert ahead == pytest.approx([2.0, 2.0, 0.0, 0.0])


def test_config_round_trip_and_errors():
    cfg = LookaheadConfig(horizon_m=300.0, bin_m=25.0)
    assert cfg.size == 12
    assert LookaheadConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="bad look-ahead"):
        LookaheadConfig.from_dict({"horizon_m": 1.0})
    with pytest.raises(ValueError, match="step_m <= bin_m"):
        LookaheadConfig(bin_m=500.0)
    with pytest.raises(ValueError, match="finite"):
        LookaheadConfig(step_m=0.0)


def test_read_within_braking_hides_curves_the_driver_need_not_brake_for_yet():
    track = load_track("ndst-train")  # the arc begins 1000 m in
    cfg = LookaheadConfig(braking_decel_mps2=2.0)
    whole = curvature_lookahead(track, 990.0, LookaheadConfig())[0]
    # At 10 m/s braking takes 25 m: bins beginning within 25 + 50 m are read, the rest is 0.
    slow = curvature_lookahead(track, 990.0, cfg, 10.0)[0]
    assert slow[:2] == pytest.approx(whole[:2]) and not slow[2:].any()
    # At 30 m/s braking takes 225 m: bins beginning within 275 m (0-250 m) are read.
    fast = curvature_lookahead(track, [990.0, 990.0], cfg, [30.0, 0.0])
    assert fast[0, :6] == pytest.approx(whole[:6]) and not fast[0, 6:].any()
    assert fast[1, :2] == pytest.approx(whole[:2]) and not fast[1, 2:].any()
    with pytest.raises(ValueError, match="give the speed"):
        curvature_lookahead(track, 990.0, cfg)


def test_cards_from_before_the_braking_fields_read_the_whole_horizon():
    old = {k: v for k, v in LookaheadConfig().to_dict().items() if not k.startswith("braking")}
    assert LookaheadConfig.from_dict(old) == LookaheadConfig()
    cfg = LookaheadConfig(braking_decel_mps2=1.5)
    assert LookaheadConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="braking"):
        LookaheadConfig(braking_decel_mps2=-1.0)
