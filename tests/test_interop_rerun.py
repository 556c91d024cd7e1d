"""Sessions and live drives as Rerun recordings (saved to a tmp .rrd: no viewer is spawned)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ndst_app.cli import main
from ndst_app.data.session import TELEMETRY_COLUMNS, SessionWriter, update_meta

RrdReader = pytest.importorskip("rerun.chunk").RrdReader


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def make_session(root: Path, source: str = "policy", rows: int = 30) -> Path:
    """A drive around a bit of circuit-test with images, and BDM/PB outputs if a policy."""
    policy = source == "policy"
    w = SessionWriter(root, "viewer", "circuit-test", source, 20.0, policy_columns=policy)
    numeric = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]
    for i in range(rows):
        row = {c: 0.0 for c in numeric}
        row.update(
            t_s=i / 20,
            steering=0.1,
            throttle=0.4,
            speed_mps=10 + i * 0.1,
            target_speed_mps=15,
            ax_mps2=1.0,
            ay_mps2=0.5,
            x_m=i * 0.5,
            y_m=-2.2,
        )
        if policy:
            for who in ("bdm", "pb"):
                row.update({f"{who}_steering": 0.1, f"{who}_throttle": 0.3, f"{who}_brake": 0.0})
            row.update(pb_weight=1.0, guard=0.0)
        w.append(row, np.full((160, 320, 3), 5 * i, np.uint8))
    return w.close()


def entity_rows(rrd: Path) -> dict[str, int]:
    """Rows per entity of the temporal (non-static) data in a recording."""
    rows: dict[str, int] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_view_saves_an_rrd_with_every_series(tmp_path, capsys):
    path = make_session(tmp_path / "s")
    update_meta(path, excluded=[(0.5, 0.8)])
    rrd = tmp_path / "out" / "drive.rrd"
    code, out, err = run(capsys, "view", str(path), "--save", str(rrd))
    assert code == 0, err
    assert out.strip().splitlines()[-1] == str(rrd)
    assert rrd.is_file() and rrd.stat().st_size > 10_000
    rows = entity_rows(rrd)
    for c in ("steering", "throttle", "brake"):
        for who in ("applied", "bdm", "pb"):
            assert rows[f"/controls/{c}/{who}"] == 30
    for name in ("speed/actual", "speed/target", "accel/ax", "accel/ay", "gg/points", "map/path"):
        assert rows[f"/{name}"] == 30
    assert rows["/camera"] == 30 and rows["/training/excluded"] == 30
    paths = set(RrdReader(rrd).store().schema().entity_paths())
    assert {"/map/track", "/map/path_full", "/gg/grid", "/info"} <= paths
    entry = RrdReader(rrd).recordings()[0]
    assert entry.application_id == "ndst-app"


def test_view_of_a_human_session_without_images(tmp_path, capsys):
    path = make_session(tmp_path / "s", source="human", rows=10)
    rrd = tmp_path / "drive.rrd"
    code, _, err = run(capsys, "view", str(path), "--save", str(rrd), "--no-images")
    assert code == 0, err
    rows = entity_rows(rrd)
    assert rows["/controls/steering/human"] == 10
    assert "/camera" not in rows and "/controls/steering/bdm" not in rows


def test_view_errors_are_one_line(tmp_path, capsys, monkeypatch):
    path = make_session(tmp_path / "s", rows=3)
    code, _, err = run(capsys, "view", str(path), "--save", str(tmp_path / "x.txt"))
    assert code == 2 and "--save wants a .rrd file" in err
    code, _, err = run(capsys, "view", "nobody/nothing", "--sessions-dir", str(tmp_path / "s"))
    assert code == 2 and "no session" in err
    if sys.platform.startswith("linux"):
        monkeypatch.delenv("DISPLAY", raising=False)
        monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
        code, _, err = run(capsys, "view", str(path))
        assert code == 2 and "no display" in err and "--save" in err and "--web" in err
        assert len(err.strip().splitlines()) == 1


def test_live_logger_writes_every_step(tmp_path):
    from ndst_app.interop.rerun_view import RerunLive
    from ndst_app.types import Control

    rrd = tmp_path / "live.rrd"
    with RerunLive(save_path=rrd, track="circuit-train", image_every=2) as live:
        for i in range(10):
            obs = {
                "speed_mps": 10.0 + i,
                "target_speed_mps": 20.0,
                "ax_mps2": 1.0,
                "ay_mps2": -0.5,
                "x_m": float(i),
                "y_m": 0.0,
            }
            live.log_step(
                i * 0.05,
                obs,
                Control(0.1, 0.5, 0.0),
                bdm=(0.1, 0.4, 0.0),
                pb={"steering": 0.1, "throttle": 0.6, "brake": 0.0},
                image=np.zeros((160, 320, 3), np.uint8),
            )
        # A broken step is counted, never raised into the driving loop.
        live.log_step(0.5, obs, (0.0, 0.0, 1.0), image=np.zeros((2, 2), np.uint8))
        assert live.errors == 1
    rows = entity_rows(rrd)
    assert rows["/controls/throttle/human"] == 10 and rows["/controls/throttle/pb"] == 10
    assert rows["/speed/actual"] == 10 and rows["/gg/points"] == 10 and rows["/map/path"] == 10
    assert rows["/camera"] == 5
    assert "/map/track" in set(RrdReader(rrd).store().schema().entity_paths())
