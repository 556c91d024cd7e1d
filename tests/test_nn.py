"""The networks: shapes, the one preprocessing, scaling, training, checkpoints, freezing."""

from __future__ import annotations

import ast
import json
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.nn import functional as F

import ndst_app.nn
from ndst_app.nn import (
    BDM,
    NDST,
    PB,
    ActionScale,
    InputConfig,
    ModelError,
    Progress,
    TrainConfig,
    chunk_split,
    compute_features,
    crop_resize,
    file_sha256,
    load_bdm,
    load_pb,
    refit_pb_head,
    save_model,
    to_tensor,
    train_bdm,
    train_pb,
)
from ndst_app.nn.fit import action_loss
from ndst_app.nn.train import action_bounds

INPUT = InputConfig()
SCALE = ActionScale()


@pytest.fixture(autouse=True)
def _one_thread():
    # Tests share 2 cores with other work; one thread keeps them quick and predictable.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _seeded(seed: int, build):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def _frames(n: int, seed: int = 0) -> np.ndarray:
    """Source-size frames with a bright 'road' trapezoid whose position varies."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 60, size=(n, 160, 320, 3), dtype=np.uint8)
    for i in range(n):
        x = int(rng.integers(40, 280))
        frames[i, 80:, max(0, x - 30) : x + 30] = 200
    return frames


def _small_images(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(n, INPUT.height_px, INPUT.width_px, 3), dtype=np.uint8)


# --- shapes ---------------------------------------------------------------------------------


def test_bdm_pb_and_feature_shapes():
    bdm = BDM(INPUT)
    assert bdm.feature_shape == (64, 5, 22)
    assert bdm.road_features_size == 64 * 5 * 22 == 7040
    x = to_tensor(_small_images(4))
    speed = torch.tensor([0.0, 5.0, 20.0, 35.0])
    actions, road = bdm.forward_with_features(x, speed)
    assert actions.shape == (4, 3) and road.shape == (4, 7040)
    assert torch.equal(bdm(x, speed), actions)
    pb = PB(bdm.road_features_size).eval()
    assert pb(actions, road, speed, 20.0 - speed).shape == (4, 3)


def test_bdm_flatten_size_follows_input_config():
    cfg = InputConfig(width_px=160, height_px=160)  # the authors' size
    bdm = BDM(cfg)
    x = torch.zeros(2, 3, 160, 160)
    assert bdm.forward_with_features(x, torch.zeros(2))[1].shape == (2, bdm.road_features_size)
    assert bdm.feature_shape == (64, 17, 17)


# --- preprocessing --------------------------------------------------------------------------


def test_preprocessing_same_for_one_image_and_a_batch():
    frames = _frames(5)
    batch = crop_resize(frames, INPUT)
    one = crop_resize(frames[3], INPUT)
    assert batch.shape == (5, 66, 200, 3) and batch.dtype == np.uint8
    assert one.shape == (66, 200, 3)
    assert np.array_equal(one, batch[3])
    assert torch.equal(to_tensor(one)[0], to_tensor(batch)[3])


def test_crop_resize_rejects_wrong_size():
    with pytest.raises(ValueError, match=r"got shape \(120, 240, 3\)"):
        crop_resize(np.zeros((120, 240, 3), np.uint8), INPUT)
    with pytest.raises(ValueError, match="uint8"):
        crop_resize(np.zeros((160, 320, 3), np.float32), INPUT)


def test_normalisation_range_layout_and_constant_images():
    images = crop_resize(_frames(3), INPUT)
    images[1] = 77  # constant: nothing to stretch
    x = to_tensor(images)
    assert x.shape == (3, 3, 66, 200) and x.dtype == torch.float32
    assert x.is_contiguous(memory_format=torch.channels_last)
    for i in (0, 2):
        assert x[i].min().item() == pytest.approx(-1.0)
        assert x[i].max().item() == pytest.approx(1.0)
    assert torch.isfinite(x).all()
    assert torch.count_nonzero(x[1]) == 0
    # The stretch is per image: a darker copy of a frame normalises to the same tensor.
    dark = (images[0] // 2).astype(np.uint8)
    assert torch.allclose(to_tensor(dark), to_tensor(images[0]), atol=0.02)


def test_action_scale_round_trip_numpy_and_torch():
    raw = np.array([[0.011, 0.5, 0.0], [-1.0, 0.0, 1.0]], dtype=np.float32)
    scaled = SCALE.scale(raw)
    assert scaled[0, 0] == pytest.approx(0.11)
    assert np.allclose(SCALE.unscale(scaled), raw)
    t = torch.from_numpy(raw)
    assert torch.allclose(SCALE.unscale(SCALE.scale(t)), t)
    assert ActionScale.from_dict(SCALE.to_dict()) == SCALE
    with pytest.raises(ValueError, match="steering"):
        ActionScale(steering=0.0)


def test_configs_round_trip_and_reject_missing_fields():
    assert InputConfig.from_dict(INPUT.to_dict()) == INPUT
    partial = INPUT.to_dict()
    del partial["crop_top_px"]
    with pytest.raises(ValueError, match="crop_top_px"):
        InputConfig.from_dict(partial)
    with pytest.raises(ValueError, match="crop rows"):
        InputConfig(crop_top_px=170)


def test_nn_never_imports_sim_app_or_viser():
    package = Path(ndst_app.nn.__file__).parent
    for path in package.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            for name in names:
                assert not name.startswith(("ndst_app.sim", "ndst_app.app", "viser")), path


# --- freezing and the PB ----------------------------------------------------------------------


def test_frozen_bdm_gets_no_gradient_end_to_end():
    bdm = _seeded(0, lambda: BDM(INPUT))
    pb = _seeded(1, lambda: PB(bdm.road_features_size))
    policy = NDST(bdm, pb, SCALE).train()
    assert not bdm.training  # stays in eval even when the pair trains
    before = {k: v.clone() for k, v in bdm.state_dict().items()}
    pb_before = {k: v.clone() for k, v in pb.state_dict().items()}
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert len(trainable) == len(list(pb.parameters()))
    opt = torch.optim.Adam(trainable, lr=1e-2)
    x = to_tensor(_small_images(8))
    speed = torch.linspace(0, 30, 8)
    _, pb_out = policy(x, speed, torch.full((8,), 20.0))
    pb_out.pow(2).mean().backward()
    opt.step()
    assert all(p.grad is None for p in bdm.parameters())
    assert all(torch.equal(v, before[k]) for k, v in bdm.state_dict().items())
    assert any(not torch.equal(v, pb_before[k]) for k, v in pb.state_dict().items())


def _pb_dataset(bdm: BDM, n: int = 512, seed: int = 0):
    """Targets are a simple function of the PB's inputs: a speed controller on the error."""
    rng = np.random.default_rng(seed)
    images = _small_images(n, seed)
    speeds = rng.uniform(0, 30, n).astype(np.float32)
    targets = rng.uniform(0, 30, n).astype(np.float32)
    bdm_actions, feats = compute_features(bdm, images, speeds, batch_size=128)
    err = targets - speeds
    raw = np.stack(
        [
            0.05 * np.tanh(err / 10),
            np.clip(0.1 * err, 0, 1),
            np.clip(-0.1 * err, 0, 1),
        ],
        axis=1,
    ).astype(np.float32)
    groups = np.arange(n) // 32
    return feats, bdm_actions, speeds, targets, raw, groups, images


def test_compute_features_match_the_bdm():
    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    images = _small_images(20)
    speeds = np.linspace(0, 30, 20).astype(np.float32)
    reports: list[Progress] = []
    actions, feats = compute_features(bdm, images, speeds, batch_size=8, progress=reports.append)
    assert actions.shape == (20, 3) and actions.dtype == np.float32
    assert feats.shape == (20, 7040) and feats.dtype == np.float16
    with torch.inference_mode():
        a, r = bdm.forward_with_features(to_tensor(images), torch.from_numpy(speeds))
    assert np.allclose(actions, a.numpy(), atol=1e-5)
    assert np.allclose(feats, r.numpy(), rtol=2e-3, atol=1e-3)
    assert reports[-1].stage == "features" and reports[-1].batch == reports[-1].batches == 3


@pytest.mark.slow
def test_train_pb_learns_and_leaves_the_bdm_unchanged(tmp_path):
    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    bdm_dir = tmp_path / "bdm"
    save_model(bdm_dir, bdm, {"action_scale": SCALE})
    before = {k: v.clone() for k, v in bdm.state_dict().items()}
    data = _pb_dataset(bdm)
    feats, bdm_actions, speeds, targets, raw, groups, _ = data
    cfg = TrainConfig(epochs=20, patience_epochs=20, lr=1e-3, num_threads=1, resumable=False)
    sha = file_sha256(bdm_dir / "model.pt")
    result = train_pb(*data[:6], cfg, tmp_path / "pb", SCALE, sha)
    scaled = SCALE.scale(raw)
    baseline = float(np.mean((scaled - scaled.mean(axis=0)) ** 2))  # predict-the-mean loss
    assert result["best_val_loss"] < 0.3 * baseline
    assert result["history"][-1]["train_loss"] < 0.5 * result["history"][0]["train_loss"]
    assert all(torch.equal(v, before[k]) for k, v in bdm.state_dict().items())
    assert file_sha256(bdm_dir / "model.pt") == sha
    assert not (tmp_path / "pb" / "last.pt").exists()
    pb, card = load_pb(tmp_path / "pb", bdm_sha256=sha)
    assert card["parent_bdm_sha256"] == sha
    refit = result["head_refit"]  # on by default; kept only if validation improved
    assert card["head_refit"] == refit
    assert refit["kept"] == (refit["val_loss_after"] < refit["val_loss_before"])
    assert card["training_data"]["split"] == "chunks"
    with pytest.raises(ModelError, match="trained on BDM"):
        load_pb(tmp_path / "pb", bdm_sha256="f" * 64)


@pytest.mark.slow
def test_retrain_all_rows_trains_again_on_every_row_for_the_chosen_epochs(tmp_path):
    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    data = _pb_dataset(bdm)
    cfg = TrainConfig(epochs=12, patience_epochs=2, lr=1e-3, num_threads=1, resumable=False)
    first = train_pb(*data[:6], cfg, tmp_path / "first", SCALE, "0" * 64, head_refit=False)
    out = tmp_path / "all"
    result = train_pb(*data[:6], cfg, out, SCALE, "0" * 64, head_refit=False, retrain_all_rows=True)
    # The first run is the normal one (same seed: same split, init and order); its figures
    # are kept, and the second run lasts exactly the epochs it chose, on all 512 rows.
    kept = {k: first[k] for k in ("best_val_loss", "best_epoch", "epochs_done")}
    assert {k: result["retrain_all_rows"][k] for k in kept} == kept
    assert result["epochs_done"] == first["best_epoch"]
    assert result["n_train"] == 512 and result["n_val"] == first["n_val"]
    card = load_pb(out)[1]
    assert card["training_data"]["n_train"] == 512
    assert card["training_data"]["split"] == "chunks, then all rows"
    assert card["retrain_all_rows"]["best_epoch"] == first["best_epoch"]
    assert card["train_config"]["epochs"] == first["best_epoch"]
    # A new network, not the first one continued: the saved weights differ from the first's.
    first_pb, second_pb = load_pb(tmp_path / "first")[0], load_pb(out)[0]
    assert not torch.equal(first_pb.head.weight, second_pb.head.weight)


@pytest.mark.slow
def test_train_pb_reports_seconds_per_stage_and_the_bench_flattens_them(tmp_path):
    from ndst_app.benches.personalize import personalize_figures

    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    data = _pb_dataset(bdm, n=256)
    cfg = TrainConfig(epochs=2, patience_epochs=2, num_threads=1, resumable=False)
    result = train_pb(*data[:6], cfg, tmp_path / "pb", SCALE, "0" * 64, retrain_all_rows=True)
    run = ("train_s", "validation_s", "checkpoint_s")
    expected = {*run, *(f"retrain_{k}" for k in run), "head_refit_s"}
    assert set(result["stages"]) == expected
    assert all(v >= 0 for v in result["stages"].values())
    # The best epoch is written once, at the end of each run, and is what load_pb reads.
    assert load_pb(tmp_path / "pb")[1]["metrics"]["best_epoch"] == result["best_epoch"]

    result["stages"] |= {"decode_s": 1.0, "total_s": 2.0}
    figures = personalize_figures(2, result, 3.0)
    assert figures["personalize_2thread_wall_s"] == 3.0
    assert figures["personalize_2thread_samples"] == 256
    assert figures["personalize_2thread_epochs"] == 2 + result["best_epoch"]
    assert {f"personalize_2thread_{k}" for k in expected | {"decode_s", "total_s"}} <= set(figures)


def _trained_without_refit(tmp_path: Path, **train_kwargs):
    """A PB trained 3 epochs with no head refit, its folder, and the (inputs, scaled
    targets) batches `refit_pb_head` reads."""
    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    data = _pb_dataset(bdm)
    feats, bdm_actions, speeds, targets, raw, groups, _ = data
    cfg = TrainConfig(epochs=3, patience_epochs=3, lr=1e-3, num_threads=1, resumable=False)
    out = tmp_path / "pb"
    result = train_pb(*data[:6], cfg, out, SCALE, "0" * 64, head_refit=False, **train_kwargs)
    scaled = SCALE.scale(raw).astype(np.float32)

    def batch(idx, training):
        inputs = (
            torch.from_numpy(bdm_actions[idx]),
            torch.from_numpy(feats[idx].astype(np.float32)),
            torch.from_numpy(speeds[idx]),
            torch.from_numpy(targets[idx] - speeds[idx]),
        )
        return inputs, torch.from_numpy(scaled[idx])

    return result, out, cfg, batch, scaled, np.arange(len(speeds))


@pytest.mark.slow
def test_head_refit_removes_the_dropout_shift_and_is_recorded(tmp_path):
    result, out, cfg, batch, scaled, idx = _trained_without_refit(tmp_path)
    assert "head_refit" not in result and "head_refit" not in load_pb(out)[1]

    def outputs():
        pb = load_pb(out)[0]
        with torch.inference_mode():
            return pb(*batch(idx, False)[0]).numpy()

    before = outputs()
    # Validating on the fitted samples: least squares cannot do worse there, so it is kept.
    report = refit_pb_head(out, batch, idx, idx, cfg)
    after = outputs()
    assert report["kept"] and report["train_loss_after"] <= report["train_loss_before"]
    assert report["train_loss_after"] == pytest.approx(
        np.mean((after - scaled[idx]) ** 2), rel=1e-4
    )
    assert report["train_loss_before"] == pytest.approx(
        np.mean((before - scaled[idx]) ** 2), rel=1e-4
    )
    # An intercept fitted by least squares leaves no mean residual on the fitted samples.
    assert np.abs((after - scaled[idx]).mean(axis=0)).max() < 1e-4
    card = load_pb(out)[1]
    assert card["head_refit"]["kept"] is True
    assert card["metrics"]["val_loss_after_head_refit"] == report["val_loss_after"]


def test_the_saturation_aware_loss_leaves_a_prediction_past_its_labels_bound():
    assert action_bounds(SCALE, "off") is None
    low, high = action_bounds(SCALE, "all")
    target = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.9, 0.0]])
    pred = torch.tensor([[0.0, 1.3, -0.2], [0.0, 0.8, 0.1], [0.0, 1.3, 0.0]], requires_grad=True)
    loss = action_loss(pred, target, (low, high), "sum")
    # Row 0 asks past both bounds its labels sit at; row 1 short of full; row 2 past a label
    # that is not at the bound, which counts as in a plain MSE.
    assert float(loss.detach()) == pytest.approx(0.2**2 + 0.1**2 + 0.4**2)
    loss.backward()
    assert pred.grad[0].tolist() == [0.0, 0.0, 0.0]
    assert float(pred.grad[1, 1]) == pytest.approx(2 * -0.2)
    plain = action_loss(pred, target, None, "sum")
    assert float(plain) == pytest.approx(float(F.mse_loss(pred, target, reduction="sum")))
    # Steering's bound is full lock in scaled units (x10).
    assert low.tolist() == [-10.0, 0.0, 0.0] and high.tolist() == [10.0, 1.0, 1.0]
    # "full" leaves zero pedal a plain label: row 0's brake of -0.2 counts again.
    full = action_loss(pred, target, action_bounds(SCALE, "full"), "sum")
    assert float(full.detach()) == pytest.approx(float(loss.detach()) + 0.2**2)


@pytest.mark.slow
def test_a_saturation_aware_head_refit_fits_the_applied_command(tmp_path):
    result, out, cfg, batch, scaled, idx = _trained_without_refit(tmp_path, saturation="all")
    assert result["best_epoch"] >= 1
    card = load_pb(out)[1]
    assert card["metrics"]["loss"].endswith("saturated labels not pulled in")
    bounds = action_bounds(SCALE, "all")
    report = refit_pb_head(out, batch, idx, idx, cfg, bounds=bounds)
    pb = load_pb(out)[0]
    with torch.inference_mode():
        after = pb(*batch(idx, False)[0]).double()
    # The passes never raise the loss they fit (each solve minimises a bound on it that is
    # tight at the previous solve), and the report is that loss.
    assert report["kept"] and report["train_loss_after"] <= report["train_loss_before"]
    by_hand = float(action_loss(after, torch.from_numpy(scaled).double(), bounds, "mean"))
    assert report["train_loss_after"] == pytest.approx(by_hand, rel=1e-4)
    # The labels saturate (throttle = clip(0.1 x gap, 0, 1)): some predictions sit past 1.
    assert float(after[:, 1].max()) > 1.0


def test_chunk_split_takes_whole_chunks():
    groups = np.repeat(np.arange(10), 50)
    train_idx, val_idx = chunk_split(groups, 0.2, seed=3)
    assert len(np.intersect1d(train_idx, val_idx)) == 0
    assert len(train_idx) + len(val_idx) == 500
    assert not set(groups[train_idx]) & set(groups[val_idx])
    assert len(val_idx) == 100
    with pytest.raises(ValueError, match="2 chunks"):
        chunk_split(np.zeros(10), 0.2, 0)


# --- BDM training, resume, stop -----------------------------------------------------------------


def _bdm_data(n: int = 128):
    rng = np.random.default_rng(1)
    images = _small_images(n, 1)
    speeds = rng.uniform(0, 30, n).astype(np.float32)
    actions = np.stack(
        [rng.uniform(-0.1, 0.1, n), rng.uniform(0, 1, n), rng.uniform(0, 1, n)], axis=1
    ).astype(np.float32)
    return images, speeds, actions


@pytest.mark.slow
def test_train_bdm_writes_model_and_resumes(tmp_path):
    images, speeds, actions = _bdm_data()
    cfg2 = TrainConfig(epochs=2, batch_size=32, num_threads=1, patience_epochs=5)
    reports: list[Progress] = []
    out = tmp_path / "bdm"
    r2 = train_bdm(images, speeds, actions, cfg2, out, INPUT, SCALE, progress=reports.append)
    assert [h["epoch"] for h in r2["history"]] == [1, 2]
    assert (out / "model.pt").is_file() and (out / "card.json").is_file()
    assert (out / "last.pt").is_file()
    card = json.loads((out / "card.json").read_text())
    assert card["architecture"] == "BDM" and card["input_config"] == INPUT.to_dict()
    assert card["metrics"]["best_val_loss"] == pytest.approx(r2["best_val_loss"])
    assert reports[-1].done and reports[-1].epoch == 2
    assert any(p.val_loss is not None for p in reports)

    cfg4 = TrainConfig(epochs=4, batch_size=32, num_threads=1, patience_epochs=5)
    r4 = train_bdm(images, speeds, actions, cfg4, out, INPUT, SCALE, resume=True)
    assert [h["epoch"] for h in r4["history"]] == [1, 2, 3, 4]
    assert r4["history"][:2] == r2["history"]
    # Resuming gives the same run as training 4 epochs straight through.
    straight = train_bdm(images, speeds, actions, cfg4, tmp_path / "straight", INPUT, SCALE)
    resumed_val = [h["val_loss"] for h in r4["history"]]
    straight_val = [h["val_loss"] for h in straight["history"]]
    assert np.allclose(resumed_val, straight_val, rtol=1e-4)
    with pytest.raises(ModelError, match=r"last\.pt was written for other data"):
        train_bdm(images[:100], speeds[:100], actions[:100], cfg4, out, INPUT, SCALE, resume=True)


def test_train_bdm_early_stops(tmp_path):
    images, speeds, actions = _bdm_data()
    # No later epoch can beat the first by 1e9, so patience 1 ends the run after epoch 2.
    cfg = TrainConfig(epochs=10, batch_size=64, num_threads=1, patience_epochs=1, min_delta=1e9)
    result = train_bdm(images, speeds, actions, cfg, tmp_path / "bdm", INPUT, SCALE)
    assert result["early_stopped"] and result["epochs_done"] == 2
    assert result["best_epoch"] == 1


def test_stop_event_stops_training_cleanly(tmp_path):
    images, speeds, actions = _bdm_data()
    stop = threading.Event()
    seen: list[Progress] = []

    def progress(p: Progress) -> None:
        seen.append(p)
        if p.batch >= 2:
            stop.set()

    cfg = TrainConfig(epochs=2, batch_size=16, num_threads=1, progress_interval_s=0.0)
    out = tmp_path / "bdm"
    result = train_bdm(
        images, speeds, actions, cfg, out, INPUT, SCALE, progress=progress, stop=stop
    )
    assert result["stopped"] and result["epochs_done"] == 0
    assert result["model_path"] is None  # no epoch was validated, so no model.pt yet
    assert seen[-1].done and (out / "last.pt").is_file()
    resumed = train_bdm(images, speeds, actions, cfg, out, INPUT, SCALE, resume=True)
    assert not resumed["stopped"] and resumed["epochs_done"] == 2


# --- checkpoints ----------------------------------------------------------------------------------


def test_save_load_round_trip_gives_identical_outputs(tmp_path):
    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    pb = _seeded(1, lambda: PB(bdm.road_features_size)).eval()
    save_model(tmp_path / "bdm", bdm, {"action_scale": SCALE, "metrics": {"x": float("nan")}})
    sha = file_sha256(tmp_path / "bdm" / "model.pt")
    save_model(tmp_path / "pb", pb, {"action_scale": SCALE, "parent_bdm_sha256": sha})
    bdm2, card = load_bdm(tmp_path / "bdm")
    pb2, pb_card = load_pb(tmp_path / "pb")
    assert card["code_version"] == ndst_app.__version__
    assert card["metrics"]["x"] is None  # strict JSON
    assert pb_card["parent_bdm_sha256"] == sha
    x = to_tensor(_small_images(3))
    s = torch.tensor([1.0, 10.0, 30.0])
    with torch.inference_mode():
        a, r = bdm.forward_with_features(x, s)
        a2, r2 = bdm2.forward_with_features(x, s)
        assert torch.equal(a, a2) and torch.equal(r, r2)
        assert torch.equal(pb(a, r, s, 20 - s), pb2(a, r, s, 20 - s))
    policy = NDST(bdm2, pb2, ActionScale.from_dict(card["action_scale"]))
    bdm_raw, pb_raw = policy.predict_frame(_frames(1)[0], 12.0, 20.0)
    assert bdm_raw.shape == (3,) and pb_raw is not None and pb_raw.shape == (3,)


@pytest.mark.slow
def test_a_lookahead_pb_trains_saves_and_needs_its_input(tmp_path):
    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    data = _pb_dataset(bdm)
    feats, bdm_actions, speeds, targets, raw, groups, _ = data
    rng = np.random.default_rng(3)
    ahead = rng.uniform(0.0, 1.0, (len(speeds), 8)).astype(np.float32)
    # The label's throttle depends on the road ahead only: the fifth input has to carry it.
    raw = raw.copy()
    raw[:, 1] = 0.4 - 0.3 * ahead[:, 5]
    cfg = TrainConfig(epochs=20, patience_epochs=20, lr=1e-3, num_threads=1, resumable=False)
    sha = "a" * 64
    result = train_pb(*data[:4], raw, groups, cfg, tmp_path / "pb", SCALE, sha, lookahead=ahead)
    pb, card = load_pb(tmp_path / "pb")
    assert card["lookahead_size"] == 8 and pb.lookahead_size == 8
    scaled = SCALE.scale(raw)
    assert result["best_val_loss"] < 0.3 * float(np.mean((scaled - scaled.mean(axis=0)) ** 2))
    a = torch.from_numpy(bdm_actions[:4])
    r = torch.from_numpy(feats[:4].astype(np.float32))
    s = torch.from_numpy(speeds[:4])
    with torch.inference_mode():
        out = pb(a, r, s, 20 - s, torch.from_numpy(ahead[:4]))
        assert out.shape == (4, 3)
        with pytest.raises(ValueError, match="look-ahead"):
            pb(a, r, s, 20 - s)
    policy = NDST(bdm, pb, SCALE)
    assert policy.lookahead_size == 8
    _, pb_raw = policy.predict_frame(_frames(1)[0], 12.0, 20.0, ahead[0])
    assert pb_raw.shape == (3,)
    # A paper PB's card (no lookahead_size) still loads as one.
    plain = tmp_path / "plain"
    save_model(plain, PB(bdm.road_features_size), {"action_scale": SCALE, "parent_bdm_sha256": sha})
    card_path = plain / "card.json"
    card = json.loads(card_path.read_text())
    del card["lookahead_size"]
    card_path.write_text(json.dumps(card))
    assert load_pb(plain)[0].lookahead_size == 0
    with pytest.raises(ValueError, match="lookahead"):
        train_pb(*data[:6], cfg, tmp_path / "x", SCALE, sha, lookahead=ahead[:-1])


def test_bad_model_folders_raise_model_error_naming_the_file(tmp_path):
    bdm = _seeded(0, lambda: BDM(INPUT))
    good = tmp_path / "bdm"
    weights = save_model(good, bdm, {"action_scale": SCALE})
    card_path = good / "card.json"

    with pytest.raises(ModelError, match="does not exist"):
        load_bdm(tmp_path / "nowhere")

    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="model.pt"):
        load_bdm(good)
    card = json.loads(card_path.read_text())
    card["weights_sha256"] = file_sha256(weights)  # a truncated file the card agrees with
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"model\.pt cannot be read"):
        load_bdm(good)

    # A PB's weights behind a BDM card: the wrong architecture.
    torch.save(PB(bdm.road_features_size).state_dict(), weights)
    card["weights_sha256"] = file_sha256(weights)
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"model\.pt is not a BDM"):
        load_bdm(good)

    del card["action_scale"]
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"card\.json is missing field\(s\): action_scale"):
        load_bdm(good)

    card_path.write_text("{not json")
    with pytest.raises(ModelError, match=r"card\.json is not valid JSON"):
        load_bdm(good)

    pb_dir = tmp_path / "pb"
    save_model(pb_dir, PB(7040), {"action_scale": SCALE, "parent_bdm_sha256": "0" * 64})
    with pytest.raises(ModelError, match="not a BDM"):
        load_bdm(pb_dir)
    with pytest.raises(ModelError, match="parent_bdm_sha256"):
        save_model(pb_dir, PB(7040), {"action_scale": SCALE})


@pytest.mark.slow
def test_balanced_training_reweights_training_rows_only(tmp_path):
    bdm = _seeded(0, lambda: BDM(INPUT)).eval()
    data = _pb_dataset(bdm, n=256)
    bands = (data[2] > 25).astype(np.int64)  # fast rows are the rare band
    cfg = TrainConfig(epochs=2, patience_epochs=2, num_threads=1, resumable=False)
    plain = train_pb(*data[:6], cfg, tmp_path / "plain", SCALE, "0" * 64, head_refit=False)
    out = tmp_path / "balanced"
    result = train_pb(
        *data[:6], cfg, out, SCALE, "0" * 64, head_refit=False, bands=bands, balance_strength=1.0
    )
    assert result["n_val"] == plain["n_val"]  # validation rows are never repeated
    assert result["n_train"] == plain["n_train"]  # the same cost per epoch
    card = load_pb(out)[1]
    assert card["training_data"]["balance_strength"] == 1.0
    assert card["training_data"]["split"] == "chunks"
