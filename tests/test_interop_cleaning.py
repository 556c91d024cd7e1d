"""Cleaning: exclude a time range or a whole session without deleting it, and personalize
honours it and says what it left out."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from conftest import untrained_baseline

from ndst_app.cli import main
from ndst_app.data.session import TELEMETRY_COLUMNS, Session, SessionWriter
from ndst_app.interop.cleaning import merge_ranges

PKG = Path(__file__).resolve().parents[1] / "ndst_app"


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def make_session(root: Path, rows: int = 40) -> Path:
    w = SessionWriter(root, "clean", "circuit-train", "human", 20.0)
    for i in range(rows):
        row = {c: 0.0 for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")}
        row["t_s"] = i / 20
        w.append(row, np.full((160, 320, 3), i, np.uint8))
    return w.close()


def test_merge_ranges():
    assert merge_ranges([(5, 6), (1, 2), (1.5, 3), (3, 4)]) == ((1.0, 4.0), (5.0, 6.0))
    assert merge_ranges([]) == ()


def test_exclude_from_the_cli(tmp_path, capsys):
    path = make_session(tmp_path)
    sid = f"clean/{path.name}"
    dirs = ["--sessions-dir", str(tmp_path)]
    code, out, err = run(capsys, "exclude", sid, *dirs)
    assert code == 0 and "no exclusions (40 rows" in out
    code, out, err = run(capsys, "exclude", sid, "--from", "0.5", "--to", "0.95", *dirs)
    assert code == 0, err
    assert "excluded 0.5-0.95 s; 10 of 40 rows left out of training" in out
    code, out, _ = run(capsys, "exclude", path.name, "--from", "0.9", "--to", "1.2", *dirs)
    assert "excluded 0.5-1.2 s; 15 of 40 rows" in out  # merged with the first range
    s = Session.open(path)
    assert s.meta.excluded == ((0.5, 1.2),) and int((~s.training_mask()).sum()) == 15
    assert len(s) == 40 and all((path / "frames" / f"{i:06d}.jpg").is_file() for i in range(40))
    code, out, _ = run(
        capsys, "exclude", str(path), "--clear", "--from", "0.6", "--to", "1.0", *dirs
    )
    assert "excluded 0.5-0.6 s, 1-1.2 s" in out
    code, out, _ = run(capsys, "exclude", sid, "--all", *dirs)
    assert "whole session excluded" in out and Session.open(path).meta.excluded_all
    code, out, _ = run(capsys, "exclude", sid, "--clear", "--all", *dirs)
    s = Session.open(path)
    assert not s.meta.excluded_all and s.meta.excluded == ((0.5, 0.6), (1.0, 1.2))
    code, out, _ = run(capsys, "exclude", sid, "--clear", *dirs)
    s = Session.open(path)
    assert s.meta.excluded == () and not s.meta.excluded_all and "no exclusions" in out


def test_exclude_errors_are_one_line(tmp_path, capsys):
    path = make_session(tmp_path)
    for argv, expect in (
        (["--from", "5", "--to", "6"], "matches no row"),
        (["--from", "1", "--to", "0.5"], "must be before --to"),
        (["--from", "1"], "--from and --to go together"),
        (["--from", "0", "--to", "1", "--all"], "either --from/--to or --all"),
    ):
        code, _, err = run(capsys, "exclude", str(path), *argv)
        assert code == 2 and expect in err and len(err.strip().splitlines()) == 1, err
    code, _, err = run(capsys, "exclude", "nobody/none", "--all", "--sessions-dir", str(tmp_path))
    assert code == 2 and "no session" in err
    assert Session.open(path).meta.excluded == ()


def test_a_session_still_recording_is_not_edited(tmp_path):
    from ndst_app.interop.cleaning import exclude_session

    w = SessionWriter(tmp_path, "live", "circuit-train", "human", 20.0)
    row = {c: 0.0 for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")}
    for i in range(25):  # past the first fsync, so the rows are on disk
        w.append({**row, "t_s": i / 20})
    try:
        with pytest.raises(ValueError, match="still being recorded"):
            exclude_session(w.path)
    finally:
        w.close()
    assert exclude_session(w.path).excluded_all


@pytest.mark.slow
def test_personalize_honours_and_reports_exclusions(tmp_path, capsys):
    pytest.importorskip("torch")
    from ndst_app.nn.checkpoint import load_pb
    from ndst_app.personalize import PersonalizeConfig, personalize

    models, sessions = tmp_path / "models", tmp_path / "sessions"
    untrained_baseline(models)
    for seed in (1, 2, 3):
        code = main(
            [
                "record",
                "--driver",
                "cleaner",
                "--track",
                "circuit-train",
                "--autodrive",
                "style-b",
                "--duration",
                "3",
                "--start-speed",
                "10",
                "--seed",
                str(seed),
                "--sessions-dir",
                str(sessions),
            ]
        )
        assert code == 0
    first, second, third = sorted(p.parent for p in sessions.glob("cleaner/*/meta.json"))
    dirs = ["--sessions-dir", str(sessions)]
    assert run(capsys, "exclude", first.name, "--all", *dirs)[0] == 0
    code, out, _ = run(capsys, "exclude", second.name, "--from", "1", "--to", "1.95", *dirs)
    assert code == 0 and "20 of 60 rows left out" in out

    messages: list[str] = []
    result = personalize(
        "cleaner",
        sessions,
        models,
        PersonalizeConfig(epochs=1, patience_epochs=1, threads=1),
        log=messages.append,
    )
    text = "\n".join(messages)
    assert f"left out {first.name}: excluded from training" in text
    left_out = "rows left out (excluded ranges, excursions off the road or no image)"
    assert f"{left_out}: {{'{second.name}': 20}}" in text
    assert "100 samples from 2 session(s)" in text
    _, card = load_pb(result["model_dir"])
    data = card["training_data"]
    assert data["sessions"] == [second.name, third.name] and data["samples"] == 100
    assert data["left_out_rows"] == {second.name: 20}
    assert any("excluded" in line for line in data["skipped_sessions"])
    # Nothing was deleted: both sessions are whole on disk.
    assert len(Session.open(first)) == 60 and len(Session.open(second)) == 60


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_interop_imports_neither_torch_viser_nor_the_app():
    files = [*sorted((PKG / "interop").glob("*.py")), PKG / "cli_interop.py"]
    bad = [
        f"{f.name} imports {n}"
        for f in files
        for n in _imports(f)
        if n.split(".")[0] in ("torch", "viser", "pybullet") or n.startswith("ndst_app.app")
    ]
    assert not bad, bad
