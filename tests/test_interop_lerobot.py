"""The LeRobotDataset-style export: layout, a round trip through the parquet files, and the
readers people use (Rerun's LeRobot loader)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ndst_app.cli import main
from ndst_app.data.session import TELEMETRY_COLUMNS, Session, SessionWriter, update_meta
from ndst_app.interop.lerobot import ACTION_NAMES, IMAGE_KEY, STATE_NAMES, export_lerobot

SAMPLE = Path(__file__).resolve().parent / "fixtures" / "oscar_sample_excerpt.csv"


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("lerobot-rec")
    # In recording order (2 s, then 3 s): two ids made in the same second sort by their
    # random suffix, so sorting the folders would be a coin flip.
    made: list[Path] = []
    for seed, seconds in ((1, "2"), (2, "3")):
        code = main(
            [
                "record",
                "--driver",
                "lr",
                "--track",
                "circuit-train",
                "--autodrive",
                "style-a",
                "--duration",
                seconds,
                "--start-speed",
                "12",
                "--seed",
                str(seed),
                "--sessions-dir",
                str(root),
            ]
        )
        assert code == 0
        (new,) = {p.parent for p in root.glob("lr/*/meta.json")} - set(made)
        made.append(new)
    return made


def policy_session(root: Path) -> Path:
    """A small autopilot-like session with BDM and PB outputs (no simulator needed)."""
    w = SessionWriter(root, "policy-x", "circuit-test", "policy", 20.0, policy_columns=True)
    rng = np.random.default_rng(0)
    numeric = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]
    for i in range(12):
        row = {c: float(rng.normal()) for c in numeric}
        row.update(t_s=i / 20, throttle=0.5, brake=0.0, pb_weight=1.0, guard=0.0)
        for who in ("bdm", "pb"):
            row.update({f"{who}_{c}": float(rng.uniform()) for c in ACTION_NAMES})
        w.append(row, np.full((160, 320, 3), 10 * i, np.uint8))
    return w.close()


def read_episode(root: Path, ep: int) -> dict:
    info = json.loads((root / "meta/info.json").read_text())
    path = root / info["data_path"].format(
        episode_chunk=ep // info["chunks_size"], episode_index=ep
    )
    return pq.read_table(path).to_pydict()


def test_layout_and_round_trip(sessions, tmp_path, capsys):
    out = tmp_path / "ds"
    code, stdout, err = run(
        capsys, "export", *map(str, sessions), "--format", "lerobot", "--out", str(out)
    )
    assert code == 0, err
    assert "wrote 2 episode(s), 100 frames at 20 fps" in stdout
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["fps"] == 20
    assert info["total_episodes"] == 2 and info["total_frames"] == 100
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    feats = info["features"]
    assert feats["observation.state"]["names"] == list(STATE_NAMES)
    assert feats["action"] == {"dtype": "float32", "shape": [3], "names": list(ACTION_NAMES)}
    assert feats[IMAGE_KEY]["dtype"] == "image" and feats[IMAGE_KEY]["shape"] == [160, 320, 3]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in feats
    episodes = [json.loads(line) for line in (out / "meta/episodes.jsonl").read_text().splitlines()]
    assert [e["length"] for e in episodes] == [40, 60]
    tasks = [json.loads(line) for line in (out / "meta/tasks.jsonl").read_text().splitlines()]
    assert tasks == [{"task_index": 0, "task": "drive in the style of lr"}]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [100] and len(stats[IMAGE_KEY]["mean"]) == 3
    assert len((out / "meta/episodes_stats.jsonl").read_text().splitlines()) == 2

    index = 0
    for ep, path in enumerate(sessions):
        s = Session.open(path)
        d = read_episode(out, ep)
        n = len(s)
        assert d["frame_index"] == list(range(n)) and d["episode_index"] == [ep] * n
        assert d["index"] == list(range(index, index + n))
        index += n
        np.testing.assert_allclose(d["timestamp"], s.column("t_s") - s.column("t_s")[0], atol=1e-6)
        state = np.array(d["observation.state"])
        for k, name in enumerate(STATE_NAMES):
            np.testing.assert_allclose(state[:, k], s.column(name), rtol=1e-6, atol=1e-3)
        action = np.array(d["action"])
        for k, name in enumerate(ACTION_NAMES):
            np.testing.assert_allclose(action[:, k], s.column(name), rtol=1e-6, atol=1e-7)
        # The frames are the session's JPEGs, byte for byte, embedded and as files.
        for k in (0, n - 1):
            jpeg = s.image_path(k).read_bytes()
            assert d[IMAGE_KEY][k]["bytes"] == jpeg
            assert (
                out / f"images/{IMAGE_KEY}/episode_{ep:06d}/frame_{k:06d}.jpg"
            ).read_bytes() == jpeg
    # The parquet files carry the Hugging Face schema, so `datasets` decodes images as images.
    schema = pq.read_schema(out / "data/chunk-000/episode_000000.parquet")
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf[IMAGE_KEY] == {"_type": "Image"}
    assert hf["observation.state"]["length"] == len(STATE_NAMES)
    sources = [json.loads(x) for x in (out / "meta/ndst_sources.jsonl").read_text().splitlines()]
    assert [x["session_id"] for x in sources] == [p.name for p in sessions]


def test_rerun_reads_the_export_as_a_lerobot_dataset(sessions, tmp_path):
    experimental = pytest.importorskip("rerun.experimental")
    out = tmp_path / "ds"
    export_lerobot(sessions, out, images="embedded")
    assert not (out / "images").exists()
    reader = experimental.LeRobotReader(out)
    assert reader.version == "v2" and reader.episodes() == [0, 1]
    rows: dict[str, int] = {}
    for chunk in reader.stream(1).to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert (
        rows[f"/{IMAGE_KEY}"] == 60 and rows["/action"] == 60 and rows["/observation.state"] == 60
    )


def test_exclusions_split_episodes_and_excluded_sessions_are_left_out(sessions, tmp_path):
    a, b = sessions
    update_meta(a, excluded_all=True)
    update_meta(b, excluded=[(1.0, 1.5)])
    try:
        r = export_lerobot([a, b], tmp_path / "ds")
        assert r.episodes == 2 and r.frames == 60 - 11  # rows at 1.00, 1.05, ..., 1.50 go
        assert any("excluded from training" in n for n in r.notes)
        first, second = read_episode(tmp_path / "ds", 0), read_episode(tmp_path / "ds", 1)
        assert len(first["index"]) == 20 and len(second["index"]) == 29
        assert second["timestamp"][0] == 0.0 and second["frame_index"][0] == 0
        sources = (tmp_path / "ds/meta/ndst_sources.jsonl").read_text().splitlines()
        assert json.loads(sources[1])["from_s"] == pytest.approx(1.55)
        r = export_lerobot([a, b], tmp_path / "all", include_excluded=True)
        assert r.episodes == 2 and r.frames == 100
    finally:
        update_meta(a, excluded_all=False)
        update_meta(b, excluded=[])


def test_policy_outputs_are_features_and_files_mode(tmp_path):
    path = policy_session(tmp_path / "s")
    r = export_lerobot([path], tmp_path / "ds", task="follow the lane", images="files")
    assert {"bdm.action", "pb.action", "pb.weight"} <= set(r.features)
    d = read_episode(tmp_path / "ds", 0)
    s = Session.open(path)
    np.testing.assert_allclose(np.array(d["pb.action"])[:, 1], s.column("pb_throttle"), rtol=1e-6)
    image = d[IMAGE_KEY][3]
    assert image["bytes"] is None and (tmp_path / "ds" / image["path"]).is_file()
    tasks = (tmp_path / "ds/meta/tasks.jsonl").read_text()
    assert json.loads(tasks) == {"task_index": 0, "task": "follow the lane"}


def test_telemetry_only_export_drops_unknown_state_and_notes_irregular_time(tmp_path):
    from ndst_app.interop.oscar import import_oscar

    imported = import_oscar(SAMPLE, tmp_path / "s", "authors-a").path
    r = export_lerobot([imported], tmp_path / "ds")
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert IMAGE_KEY not in info["features"] and info["fps"] == 14
    names = info["features"]["observation.state"]["names"]
    assert "station_m" not in names and "speed_mps" in names
    assert any("do not step by 1/fps" in n for n in r.notes)
    assert r.frames == 150


def test_errors_are_clear(sessions, tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("x")
    code, _, err = run(
        capsys, "export", str(sessions[0]), "--format", "lerobot", "--out", str(busy)
    )
    assert code == 2 and "not an empty folder" in err
    odd = SessionWriter(tmp_path / "s", "odd", "circuit-train", "human", 30.0)
    odd.append({c: 0.0 for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")})
    odd_path = odd.close()
    with pytest.raises(ValueError, match="different rates"):
        export_lerobot([sessions[0], odd_path], tmp_path / "mixed")
    update_meta(odd_path, control_hz=20.0)
    with pytest.raises(ValueError, match="telemetry-only session"):
        export_lerobot([sessions[0], odd_path], tmp_path / "mixed")
    code, _, err = run(
        capsys,
        "export",
        str(sessions[0]),
        "--format",
        "lerobot",
        "--out",
        str(tmp_path / "o"),
        "--start-epoch",
        "5",
    )
    assert code == 2 and "--start-epoch is for --format oscar" in err
