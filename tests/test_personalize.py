"""Personalize and drive end to end on tiny budgets, with a small untrained BDM."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import untrained_baseline

from ndst_app.cli import main
from ndst_app.data.session import (
    TELEMETRY_COLUMNS,
    Session,
    SessionError,
    SessionWriter,
    update_meta,
)
from ndst_app.nn.checkpoint import file_sha256, load_bdm, load_pb
from ndst_app.nn.preprocess import InputConfig
from ndst_app.personalize import PersonalizeConfig, personalize, training_sessions

pytestmark = pytest.mark.slow  # trains PBs


@pytest.fixture(scope="module")
def world_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ndst")
    models, sessions = root / "models", root / "sessions"
    untrained_baseline(models)
    for seed in (1, 2):
        code = main(
            [
                "record",
                "--driver",
                "alice",
                "--track",
                "circuit-train",
                "--autodrive",
                "style-b",
                "--duration",
                "6",
                "--target-profile",
                f"random:{seed}",
                "--seed",
                str(seed),
                "--sessions-dir",
                str(sessions),
            ]
        )
        assert code == 0
    return models, sessions


def test_personalize_trains_a_pb_on_the_frozen_bdm(world_dirs, capsys):
    models, sessions = world_dirs
    bdm_hash = file_sha256(models / "baseline" / "model.pt")
    messages = []
    result = personalize(
        "alice",
        sessions,
        models,
        PersonalizeConfig(epochs=2, patience_epochs=2),
        log=messages.append,
    )
    assert result["model_dir"] is not None
    assert file_sha256(models / "baseline" / "model.pt") == bdm_hash  # the BDM is untouched
    pb, card = load_pb(result["model_dir"], bdm_sha256=bdm_hash)
    assert card["parent_bdm_sha256"] == bdm_hash
    assert card["training_data"]["samples"] == 240
    assert len(card["training_data"]["sessions"]) == 2
    assert "coverage" in card and card["driver"] == "alice"
    # 12 s of driving cannot cover every situation: the gaps are named.
    assert any("warning" in m for m in messages)
    assert len(result["history"]) == 2
    stages = {"sessions_s", "baseline_s", "decode_s", "features_s", "lookahead_s", "train_pb_s"}
    stages |= {"train_s", "validation_s", "checkpoint_s", "head_refit_s", "total_s"}
    # The default recipe trains again on all rows: that run has its own stages.
    stages |= {"retrain_train_s", "retrain_validation_s", "retrain_checkpoint_s"}
    assert set(result["stages"]) == stages


def test_personalize_never_overwrites_a_model(world_dirs):
    models, sessions = world_dirs
    cfg = PersonalizeConfig(epochs=1)
    first = personalize("alice", sessions, models, cfg, log=lambda m: None)
    card_before = (Path(first["model_dir"]) / "card.json").read_bytes()
    with pytest.raises(FileExistsError, match="already exists"):
        personalize(
            "alice",
            sessions,
            models,
            cfg,
            log=lambda m: None,
            model_id=Path(first["model_dir"]).name,
        )
    assert (Path(first["model_dir"]) / "card.json").read_bytes() == card_before


def test_drive_with_the_personal_model_records_both_outputs(world_dirs, tmp_path, capsys):
    models, sessions = world_dirs
    personalize("alice", sessions, models, PersonalizeConfig(epochs=1), log=lambda m: None)
    code = main(
        [
            "drive",
            "--track",
            "circuit-test",
            "--policy",
            "personal:alice",
            "--duration",
            "2",
            "--target-speed",
            "15",
            "--out",
            str(tmp_path),
            "--models-dir",
            str(models),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    folder = out.strip().splitlines()[-1]
    s = Session.open(folder)
    assert s.meta.source == "policy" and len(s) == 40
    assert s.policy_columns
    assert (s.column("pb_weight") == 1.0).all()
    metrics = json.loads((s.path / "metrics.json").read_text())
    for key in ("distance_m", "off_road_events", "gg_area", "guard_interventions"):
        assert key in metrics


def test_drive_with_pb_off_and_baseline(world_dirs, tmp_path, capsys):
    models, _ = world_dirs
    code = main(
        [
            "drive",
            "--track",
            "straight-10km",
            "--policy",
            "personal:alice",
            "--pb",
            "off",
            "--duration",
            "1",
            "--start-station",
            "5",
            "--out",
            str(tmp_path),
            "--models-dir",
            str(models),
        ]
    )
    assert code == 0
    s = Session.open(capsys.readouterr().out.strip().splitlines()[-1])
    assert (s.column("pb_weight") == 0.0).all()
    code = main(
        [
            "drive",
            "--track",
            "straight-10km",
            "--policy",
            "baseline",
            "--distance",
            "5",
            "--start-station",
            "5",
            "--out",
            str(tmp_path),
            "--models-dir",
            str(models),
        ]
    )
    assert code == 0


def test_unusable_sessions_are_left_out_with_a_reason(world_dirs, tmp_path):
    models, sessions = world_dirs
    w = SessionWriter(tmp_path, "bob", "circuit-train", "human", 20.0)
    for i in range(5):
        row = {c: 0.0 for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")}
        row["t_s"] = i * 0.05
        w.append(row)
    w.close()
    chosen, skipped = training_sessions(tmp_path, "bob")
    assert not chosen and "telemetry only" in skipped[0]
    with pytest.raises(ValueError, match="no usable session"):
        personalize("bob", tmp_path, models, PersonalizeConfig(epochs=1), log=lambda m: None)
    # An excluded session is left out too.
    first = sorted(training_sessions(sessions, "alice")[0], key=lambda s: s.meta.session_id)[0]
    update_meta(first.path, excluded_all=True)
    try:
        chosen, skipped = training_sessions(sessions, "alice")
        assert len(chosen) == 1 and "excluded" in skipped[0]
    finally:
        update_meta(first.path, excluded_all=False)


def _script(name: str):
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(name, root / f"scripts/{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_an_excursion_off_the_road_is_left_out_of_training_and_the_envelope(
    world_dirs, tmp_path, capsys
):
    import csv
    import shutil

    from ndst_app.app.library import load_driver_data
    from ndst_app.personalize import measured_envelope

    models, sessions = world_dirs
    copied = tmp_path / "sessions"
    shutil.copytree(sessions, copied)
    first = sorted(training_sessions(copied, "alice")[0], key=lambda s: s.meta.session_id)[0]
    telemetry = first.path / "telemetry.csv"
    with telemetry.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows[50:60]:  # 0.5 s with the car 9 m beside its lane: off the road
        row["lateral_offset_m"] = "9.0"
    with telemetry.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    # Rows 50-59 off the road, 3 s (60 rows) before and 2 s (40 rows) after: rows 0-99.
    messages = []
    cfg = PersonalizeConfig(epochs=1)
    result = personalize("alice", copied, models, cfg, log=messages.append)
    assert result["excursion_s_left_out"] == pytest.approx(100 * 0.05)  # the app's Done says
    card = load_pb(result["model_dir"])[1]
    assert card["labels"]["excursion_rows_left_out"] == 100
    assert card["training_data"]["samples"] == 240 - 100
    assert _covered_s(card["coverage"]) == pytest.approx((240 - 100) * 0.05)  # rows it trains on
    assert any("100 rows of excursions off the road" in m for m in messages)
    chosen, _ = training_sessions(copied, "alice")
    assert card["envelope"] == json.loads(json.dumps(measured_envelope(chosen).to_dict()))
    # The app's Coverage view counts the rows Personalize trains on.
    shown = load_driver_data(copied, models, "alice", cfg.excursion_margins).coverage
    assert shown.left_out_s == pytest.approx(100 * 0.05)
    assert shown.cells == card["coverage"]["cells"]
    # scripts/label_bounds.py reports the same rows, and both envelopes.
    script = _script("label_bounds")
    assert script.main([str(first.path), "--envelope"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if first.meta.session_id in line and "|" in line)
    assert row.rstrip(" |").endswith("| 100")
    assert "excursions left out: top speed" in out and "every row: top speed" in out
    # The paper's method trains on every row.
    paper = PersonalizeConfig.paper(epochs=1)
    card = load_pb(personalize("alice", copied, models, paper, log=lambda m: None)["model_dir"])[1]
    assert card["training_data"]["samples"] == 240
    assert card["labels"]["excursion_rows_left_out"] == 0
    assert _covered_s(card["coverage"]) == pytest.approx(240 * 0.05)
    shown = load_driver_data(copied, models, "alice", paper.excursion_margins).coverage
    assert shown.left_out_s == 0.0 and shown.cells == card["coverage"]["cells"]


def _covered_s(coverage: dict) -> float:
    return coverage["standstill_s"] + sum(sum(p.values()) for p in coverage["cells"].values())


def test_personalize_cli_errors(world_dirs, tmp_path, capsys):
    models, sessions = world_dirs
    code = main(
        [
            "personalize",
            "--driver",
            "nobody",
            "--sessions-dir",
            str(sessions),
            "--models-dir",
            str(models),
        ]
    )
    assert code == 2 and "no usable session" in capsys.readouterr().err
    code = main(
        [
            "personalize",
            "--driver",
            "alice",
            "--sessions-dir",
            str(sessions),
            "--models-dir",
            str(tmp_path / "empty"),
        ]
    )
    assert code == 2 and "model" in capsys.readouterr().err.lower()


def test_the_longitudinal_scale_option_is_stored_and_undone_when_driving(world_dirs):
    from ndst_app.policies import load_ndst, parse_policy

    models, sessions = world_dirs
    result = personalize(
        "alice",
        sessions,
        models,
        PersonalizeConfig.paper(epochs=1, longitudinal_scale=4.0),
        log=lambda m: None,
    )
    pb, card = load_pb(result["model_dir"])
    assert card["action_scale"] == {"steering": 10.0, "throttle": 4.0, "brake": 4.0}
    assert card["personalize_config"]["longitudinal_scale"] == 4.0
    model_id = Path(result["model_dir"]).name
    policy, _ = load_ndst(models, parse_policy(f"personal:alice/{model_id}"))
    image = torch.zeros(1, 3, 66, 200)
    with torch.inference_mode():
        _, scaled = policy(image, torch.tensor([10.0]), torch.tensor([15.0]))
    _, raw = policy.predict_frame(np.zeros((160, 320, 3), np.uint8), 10.0, 15.0)
    # The raw throttle is the network's scaled output divided by 4, steering by 10.
    assert raw[1] == pytest.approx(float(scaled[0, 1]) / 4.0, rel=1e-4, abs=1e-6)
    with pytest.raises(ValueError, match="longitudinal_scale"):
        PersonalizeConfig(longitudinal_scale=0.0)


def test_the_lookahead_option_is_computed_stored_and_driven(world_dirs, tmp_path, capsys):
    from ndst_app.nn.dataset import load_drive_arrays
    from ndst_app.personalize import lookahead_inputs
    from ndst_app.sim.lookahead import LookaheadConfig, curvature_lookahead
    from ndst_app.sim.track import load_track

    models, sessions = world_dirs
    result = personalize(
        "alice", sessions, models, PersonalizeConfig(epochs=1, lookahead=True), log=lambda m: None
    )
    pb, card = load_pb(result["model_dir"])
    assert pb.lookahead_size == 8
    assert card["lookahead"] == LookaheadConfig().to_dict()
    assert card["personalize_config"]["lookahead"] is True
    # Training rows get the road ahead of their own recorded station.
    chosen, _ = training_sessions(sessions, "alice")
    input_cfg = InputConfig.from_dict(load_bdm(models / "baseline")[1]["input_config"])
    arrays = load_drive_arrays([c.path for c in chosen], input_cfg, threads=1)
    ahead = lookahead_inputs(chosen, arrays.session_rows, arrays.stations_m, LookaheadConfig())
    track = load_track("circuit-train")
    np.testing.assert_array_equal(
        ahead[:5], curvature_lookahead(track, arrays.stations_m[:5], LookaheadConfig())
    )
    # The CLI drives it, the track giving the road ahead.
    model_id = Path(result["model_dir"]).name
    code = main(
        [
            "drive",
            "--track",
            "circuit-test",
            "--policy",
            f"personal:alice/{model_id}",
            "--duration",
            "1",
            "--models-dir",
            str(models),
            "--out",
            str(tmp_path / "drive"),
        ]
    )
    assert code == 0
    # A session on a track that does not load cannot give the look-ahead: a clear error.
    lost = SimpleNamespace(meta=SimpleNamespace(track="no-such-track", session_id="x"))
    with pytest.raises(SessionError, match="look-ahead"):
        lookahead_inputs([lost], [3], np.zeros(3), LookaheadConfig())


def test_the_look_ahead_read_within_braking_is_measured_stored_and_driven(world_dirs):
    from ndst_app.policies import lookahead_of
    from ndst_app.sim.lookahead import LookaheadConfig

    models, sessions = world_dirs
    cfg = PersonalizeConfig(epochs=1, lookahead_braking_frac=0.5)
    result = personalize("alice", sessions, models, cfg, log=lambda m: None)
    _, card = load_pb(result["model_dir"])
    decel = max(1.0, 0.5 * card["envelope"]["decel_mps2"])
    ahead = LookaheadConfig.from_dict(card["lookahead"])
    assert ahead.braking_decel_mps2 == pytest.approx(decel, abs=1e-3)
    assert card["personalize_config"]["lookahead_braking_frac"] == 0.5
    # The drive reads the same config back from the card.
    assert lookahead_of({"pb": card, "pb_dir": result["model_dir"]}) == ahead
    with pytest.raises(ValueError, match="needs the look-ahead and the envelope"):
        PersonalizeConfig(lookahead_braking_frac=0.5, envelope=False)


def test_the_default_recipe_and_the_papers_method_from_the_cli(world_dirs, capsys):
    models, sessions = world_dirs
    common = ["--driver", "alice", "--epochs", "1", "--threads", "1"]
    dirs = ["--sessions-dir", str(sessions), "--models-dir", str(models)]
    assert main(["personalize", *common, *dirs]) == 0
    default = Path(capsys.readouterr().out.strip().splitlines()[-1])
    _, card = load_pb(default)
    cfg = card["personalize_config"]
    assert cfg["lookahead"] and cfg["retrain_all_rows"] and cfg["waits_target_zero"]
    assert cfg["pedal_window_s"] == 1.0
    env = card["envelope"]
    assert env["max_speed_mps"] > 0 and len(env["curve_ay_mps2"]) == 7
    # The progress pedal is measured on the sessions' own tracks: one value per speed band.
    assert len(env["progress_pedal"]) == len(env["config"]["progress_speed_edges_mps"]) + 1
    assert all(0.0 <= p <= 1.0 for p in env["progress_pedal"])
    # The own level is in the card: measured (under the target) or null (at it).
    assert "own_offset_mps" in env
    assert env["own_offset_mps"] is None or env["own_offset_mps"] < 0.0
    assert main(["personalize", *common, "--paper", *dirs]) == 0
    paper = Path(capsys.readouterr().out.strip().splitlines()[-1])
    _, card = load_pb(paper)
    cfg = card["personalize_config"]
    assert not cfg["lookahead"] and not cfg["retrain_all_rows"] and cfg["pedal_window_s"] == 0
    assert card["envelope"] is None and card["lookahead"] is None
    # One flag changes one part of a recipe.
    assert main(["personalize", *common, "--paper", "--envelope", *dirs]) == 0
    one = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert load_pb(one)[1]["envelope"] is not None
    assert main(["personalize", *common, "--pedal-window", "-1", *dirs]) == 2
    assert "pedal_window_s" in capsys.readouterr().err


def test_an_interrupted_run_leaves_no_model_and_the_previous_one_stays_the_newest(world_dirs):
    from ndst_app.policies import parse_policy, personal_dir

    models, sessions = world_dirs
    before = personal_dir(models, parse_policy("personal:alice"))
    driver_dir = models / "personal" / "alice"
    folders = set(driver_dir.iterdir())

    def interrupt(p):
        # Ctrl-C in the second epoch of the first run (the retrain and refit never start).
        if p.stage != "features" and p.epoch >= 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        personalize(
            "alice",
            sessions,
            models,
            PersonalizeConfig(epochs=4, patience_epochs=4),
            progress=interrupt,
            log=lambda m: None,
        )
    assert set(driver_dir.iterdir()) == folders  # nothing left behind, not even the id
    assert personal_dir(models, parse_policy("personal:alice")) == before
    # A complete run publishes model and card together, and leaves no work folder.
    r = personalize("alice", sessions, models, PersonalizeConfig(epochs=1), log=lambda m: None)
    out = Path(r["model_dir"])
    assert sorted(p.name for p in out.iterdir()) == ["card.json", "model.pt"]
    assert personal_dir(models, parse_policy("personal:alice")) == out


def test_remeasure_envelope_copies_a_pb_with_the_envelope_measured_again(world_dirs, tmp_path):
    from ndst_app.personalize import measured_envelope

    script = _script("remeasure_envelope")
    models, sessions = world_dirs
    result = personalize("alice", sessions, models, PersonalizeConfig(epochs=1), log=lambda m: None)
    src = Path(result["model_dir"])
    before = (src / "card.json").read_text()
    out = tmp_path / "models"
    assert script.main(["--sessions-dir", str(sessions), "--out-models", str(out), str(src)]) == 0
    copy = out / "personal" / "alice" / src.name
    card = json.loads((copy / "card.json").read_text())
    chosen, _ = training_sessions(sessions, "alice")
    assert card["envelope"] == json.loads(json.dumps(measured_envelope(chosen).to_dict()))
    assert card["envelope_remeasured"]["previous"] == json.loads(before)["envelope"]
    assert (src / "card.json").read_text() == before  # the source is not changed
    assert file_sha256(copy / "model.pt") == file_sha256(src / "model.pt")
    assert (out / "baseline").resolve() == (models / "baseline").resolve()
    # A second copy into the same folder, or a PB whose takes are elsewhere: one error line.
    assert script.main(["--sessions-dir", str(sessions), "--out-models", str(out), str(src)]) == 1
    empty = tmp_path / "no-sessions"
    empty.mkdir()
    assert (
        script.main(["--sessions-dir", str(empty), "--out-models", str(tmp_path / "m2"), str(src)])
        == 1
    )
