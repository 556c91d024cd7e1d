"""The shipped baseline: it loads without executing code and drives a stretch of an unseen track."""

from pathlib import Path

import pytest

from ndst_app.config import WorldConfig
from ndst_app.nn.checkpoint import file_sha256, load_bdm, read_card
from ndst_app.policies import PolicySpec, make_driver
from ndst_app.recording import StopRule, run_drive
from ndst_app.sim.targets import ConstantTarget
from ndst_app.sim.track import load_track
from ndst_app.sim.world import World

pytestmark = pytest.mark.slow  # closed-loop drives of the shipped baseline

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_card_describes_the_weights():
    card = read_card(MODELS / "baseline")
    assert card["architecture"] == "BDM"
    assert card["weights_sha256"] == file_sha256(MODELS / "baseline" / "model.pt")
    data = card["training_data"]
    assert data["samples"] >= 85910  # at least the paper's BDM set
    assert set(data["tracks"]) <= {"ndst-train", "circuit-train"}  # never the test tracks
    assert data["recipe"]["seed"] == 0
    load_bdm(MODELS / "baseline")


def test_shipped_baseline_launches_and_keeps_its_lane_on_an_unseen_circuit():
    track = load_track("circuit-test")
    config = WorldConfig()
    driver, _ = make_driver(PolicySpec("baseline"), MODELS, track, config)
    with World(track, config, profiles=[ConstantTarget(20.0)]) as world:
        summary = run_drive(world, driver, StopRule(duration_s=30.0))
        obs = world.observe(0)
    assert summary.off_road_events == 0
    assert summary.distance_m > 200.0  # it moved off from standstill by itself
    assert abs(obs.lateral_offset_m) < 1.0
    assert 5.0 < obs.speed_mps < 25.0
