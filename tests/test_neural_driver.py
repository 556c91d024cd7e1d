"""The neural driver's run loop: post-processing, the guard, the PB switch."""

from dataclasses import replace

import numpy as np
import pytest

from ndst_app.data.session import as_stored
from ndst_app.drivers.guard_rules import rules_of
from ndst_app.drivers.neural import GuardConfig, NeuralDriver, PostProcess
from ndst_app.types import Observation

OBS = Observation(
    frame=0,
    t_s=0.0,
    image=np.zeros((160, 320, 3), np.uint8),
    speed_mps=20.0,
    vx_mps=20.0,
    vy_mps=0.0,
    ax_mps2=0.0,
    ay_mps2=0.0,
    yaw_rate_rps=0.0,
    x_m=0.0,
    y_m=0.0,
    yaw_rad=0.0,
    station_m=0.0,
    lateral_offset_m=0.0,
    road_offset_m=-2.2,
    target_speed_mps=20.0,
    lap=0,
    off_road=False,
    steer_angle_rad=0.0,
)


class FakePolicy:
    """Stands in for NDST: fixed raw BDM and PB actions."""

    def __init__(self, bdm, pb, lookahead_size=0):
        self.bdm_action, self.pb_action = np.array(bdm, float), pb
        self.pb = None if pb is None else object()
        self.lookahead_size = lookahead_size
        self.seen_lookahead = []

    def predict_frame(self, image, speed, target, lookahead=None):
        self.seen_lookahead.append(lookahead)
        self.seen_target = target
        self.seen_image = image
        pb = None if self.pb_action is None else np.array(self.pb_action, float)
        return self.bdm_action.copy(), pb


def test_post_process_follows_the_authors_thresholds():
    p = PostProcess()
    hard = p.apply(0.5, 0.7, 0.6)
    assert (hard.steering, hard.throttle, hard.brake) == pytest.approx((0.4, 0.0, 0.6))
    firm = p.apply(0.5, 0.7, 0.3)
    assert (firm.steering, firm.throttle) == pytest.approx((0.45, 0.0))
    light = p.apply(0.5, 0.7, 0.01)
    assert (light.throttle, light.brake) == pytest.approx((0.7, 0.0))
    clipped = p.apply(3.0, 1.5, -0.2)
    assert (clipped.steering, clipped.throttle, clipped.brake) == (1.0, 1.0, 0.0)


def test_the_networks_see_the_frame_as_a_session_stores_it():
    policy = FakePolicy([0.0, 0.2, 0.0], None)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (160, 320, 3), dtype=np.uint8)
    NeuralDriver(policy).act(replace(OBS, image=frame))
    np.testing.assert_array_equal(policy.seen_image, as_stored(frame))
    assert not np.array_equal(policy.seen_image, frame)  # noise does not survive the JPEG


def test_bdm_alone_passes_through():
    d = NeuralDriver(FakePolicy([0.1, 0.4, 0.0], None))
    u = d.act(OBS)
    assert (u.steering, u.throttle, u.brake) == pytest.approx((0.1, 0.4, 0.0))
    assert np.isnan(d.last["pb_throttle"]) and d.last["pb_weight"] == 0.0
    assert not d.has_pb and not d.pb_enabled


def test_pb_replaces_the_bdm_when_on():
    d = NeuralDriver(FakePolicy([0.02, 0.4, 0.0], [0.025, 0.9, 0.0]))
    u = d.act(OBS)
    assert (u.steering, u.throttle) == pytest.approx((0.025, 0.9))
    assert d.interventions == 0 and d.last["guard"] == 0.0


def test_a_pb_asking_past_the_pedal_range_blends_as_full_pedal():
    # A saturation-aware PB may ask throttle 1.6 for "full"; halfway through the switch the
    # blend is half of the BDM's and half of full throttle, not more.
    d = NeuralDriver(FakePolicy([0.0, 0.2, 0.0], [1.4, 1.6, -0.3]), pb_enabled=False)
    d.set_pb(True)
    for _ in range(5):
        u = d.act(OBS)
    assert d.pb_weight == pytest.approx(0.5)
    assert u.throttle == pytest.approx(0.5 * 0.2 + 0.5 * 1.0) and u.brake == 0.0
    assert (d.last["pb_throttle"], d.last["pb_brake"]) == (1.0, 0.0)
    assert abs(u.steering) <= 0.05 / 2 + 1e-9  # the steering bound holds on the clipped ask


def test_pb_switch_is_rate_limited_both_ways():
    d = NeuralDriver(FakePolicy([0.0, 0.2, 0.0], [0.0, 0.8, 0.0]), pb_enabled=False)
    d.set_pb(True)
    throttles = [d.act(OBS).throttle for _ in range(12)]
    # 2 per second at 20 Hz: 0.1 of the way per step, full after 10 steps.
    assert throttles[0] == pytest.approx(0.2 + 0.1 * 0.6)
    assert np.all(np.diff(throttles) <= 0.06 + 1e-9)
    assert throttles[-1] == pytest.approx(0.8)
    d.set_pb(False)
    back = [d.act(OBS).throttle for _ in range(12)]
    assert back[0] == pytest.approx(0.8 - 0.06) and back[-1] == pytest.approx(0.2)


def test_guard_keeps_a_bdm_brake():
    d = NeuralDriver(FakePolicy([0.0, 0.0, 0.4], [0.0, 0.5, 0.05]))
    u = d.act(OBS)
    assert u.brake == pytest.approx(0.4) and u.throttle == 0.0
    assert d.interventions == 1 and rules_of(d.last["guard"]) == ["bdm_brake"]


def test_guard_bounds_the_steering_correction():
    d = NeuralDriver(FakePolicy([0.1, 0.3, 0.0], [0.4, 0.3, 0.0]))
    # At 5 m/s the lateral envelope is wide: only the correction bound applies.
    assert d.act(replace(OBS, speed_mps=5.0)).steering == pytest.approx(0.15)
    assert d.interventions == 1


def test_guard_lateral_envelope():
    # Cornering beyond the envelope: no more throttle than the BDM's.
    d = NeuralDriver(FakePolicy([0.05, 0.2, 0.0], [0.05, 0.9, 0.0]))
    hot = replace(OBS, ay_mps2=6.0)
    assert d.act(hot).throttle == pytest.approx(0.2)
    # At 30 m/s a 5 m/s^2 envelope allows about 0.0158 rad of road-wheel angle.
    g = GuardConfig(max_steer_correction=1.0)
    d = NeuralDriver(FakePolicy([0.0, 0.2, 0.0], [0.5, 0.2, 0.0]), guard=g)
    u = d.act(replace(OBS, speed_mps=30.0))
    assert 0.02 < u.steering < 0.03


def test_needs_images():
    d = NeuralDriver(FakePolicy([0.0, 0.0, 0.0], None))
    with pytest.raises(ValueError, match="images"):
        d.act(replace(OBS, image=None))


def test_a_lookahead_pb_gets_the_road_ahead_of_the_car():
    from ndst_app.sim.lookahead import LookaheadConfig, curvature_lookahead
    from ndst_app.sim.track import load_track

    cfg = LookaheadConfig()
    policy = FakePolicy([0.0, 0.3, 0.0], [0.0, 0.3, 0.0], lookahead_size=cfg.size)
    with pytest.raises(ValueError, match="look-ahead"):
        NeuralDriver(policy)  # the PB's card gave no config
    with pytest.raises(ValueError, match="look-ahead"):
        NeuralDriver(policy, lookahead=LookaheadConfig(horizon_m=200.0))  # 4 bins, not 8
    d = NeuralDriver(policy, lookahead=cfg)
    with pytest.raises(ValueError, match="needs the track"):
        d.act(OBS)
    track = load_track("ndst-train")
    d.track = track
    obs = replace(OBS, station_m=2100.0)  # the arc at 2364 m is 264 m ahead
    d.act(obs)
    got = policy.seen_lookahead[-1]
    np.testing.assert_array_equal(got, curvature_lookahead(track, 2100.0, cfg)[0])
    assert got[:5].max() == 0.0 and got[6:].min() > 0.0
    # Read within braking: the driver passes the car's speed (10 m/s: the arc is too far).
    braking = LookaheadConfig(braking_decel_mps2=2.0)
    d = NeuralDriver(policy, lookahead=braking, track=track)
    d.act(replace(obs, speed_mps=10.0))
    assert not policy.seen_lookahead[-1].any()
    d.act(replace(obs, speed_mps=30.0))
    np.testing.assert_array_equal(
        policy.seen_lookahead[-1], curvature_lookahead(track, 2100.0, braking, 30.0)[0]
    )
    assert policy.seen_lookahead[-1][5] > 0.0
    # The paper's PB gets no look-ahead, whatever the driver was given.
    plain = FakePolicy([0.0, 0.3, 0.0], [0.0, 0.3, 0.0])
    NeuralDriver(plain, lookahead=cfg, track=track).act(obs)
    assert plain.seen_lookahead == [None]


def test_a_network_that_outputs_nan_stops_the_drive_with_a_clear_error():
    from ndst_app.drivers.neural import PolicyError

    for bdm, pb in (([np.nan, 0.1, 0.0], None), ([0.0, 0.1, 0.0], [0.0, np.nan, 0.0])):
        d = NeuralDriver(FakePolicy(bdm, pb))
        with pytest.raises(PolicyError, match="not a number"):
            d.act(OBS)


def test_a_b_in_one_forward_pass_gives_each_car_its_own_command():
    import torch

    from ndst_app.drivers.neural import act_pair, shares_bdm
    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.pb import NDST, PB
    from ndst_app.nn.preprocess import ActionScale

    torch.manual_seed(0)
    bdm = BDM()
    bdm_b = BDM()
    bdm_b.load_state_dict(bdm.state_dict())  # B's own copy of the same baseline
    pb = PB(bdm.road_features_size).eval()
    a = NeuralDriver(NDST(bdm, None, ActionScale()), pb_enabled=False)
    b = NeuralDriver(NDST(bdm_b, pb, ActionScale()))
    assert shares_bdm(b, a)
    rng = np.random.default_rng(1)
    obs_b = replace(OBS, image=rng.integers(0, 255, (160, 320, 3), dtype=np.uint8))
    obs_a = replace(OBS, image=rng.integers(0, 255, (160, 320, 3), dtype=np.uint8), speed_mps=9.0)
    u_b, u_a = act_pair(b, a, obs_b, obs_a)
    last_b, last_a = dict(b.last), dict(a.last)
    a.reset(), b.reset()
    alone_b, alone_a = b.act(obs_b), a.act(obs_a)
    for pair, alone in ((u_b, alone_b), (u_a, alone_a)):
        assert (pair.steering, pair.throttle, pair.brake) == pytest.approx(
            (alone.steering, alone.throttle, alone.brake), abs=1e-6
        )
    assert last_b["pb_throttle"] == pytest.approx(b.last["pb_throttle"], abs=1e-6)
    assert np.isnan(last_a["pb_throttle"])  # A drove on the BDM alone
    # Another baseline's weights cannot share B's pass.
    other = BDM()
    assert not shares_bdm(b, NeuralDriver(NDST(other, None, ActionScale())))
