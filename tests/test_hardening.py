"""Issue 17's hostile cases: no clobbered --out, no half export, `serve` fails fast, one bad
session never hides the others, no read outside a session, one line instead of a traceback."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ndst_app.app.address import bind_problem
from ndst_app.cli import main
from ndst_app.data.publish import OutputError, publishing, publishing_file
from ndst_app.data.session import (
    TELEMETRY_COLUMNS,
    Session,
    SessionError,
    SessionWriter,
    frame_file,
    scan_sessions,
)
from ndst_app.sim.track import TRACKS_DIR, TrackError, load_track

REPO = Path(__file__).resolve().parents[1]
HZ = 20.0
ROW_COLUMNS = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]


def make_session(
    root: Path, n: int = 30, driver: str = "alice", images: bool = True, full_size: bool = False
) -> Path:
    w = SessionWriter(root, driver, "circuit-train", "human", HZ)
    image = np.full((160, 320, 3) if full_size else (16, 32, 3), 90, np.uint8)
    for i in range(n):
        row = {c: 0.0 for c in ROW_COLUMNS}
        row.update(t_s=i / HZ, speed_mps=10.0, vx_mps=10.0, x_m=0.5 * i, station_m=0.5 * i)
        w.append(row, image if images else None)
    return w.close()


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def set_image_cell(session: Path, row: int, value: str) -> None:
    csv_path = session / "telemetry.csv"
    lines = csv_path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row + 1].split(",")
    cells[header.index("image")] = value
    lines[row + 1] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")


def tree_bytes(root: Path) -> bytes:
    return b"".join(p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file())


# -- 1. refuse to clobber; publish only when complete -------------------------------------------
def test_oscar_export_refuses_a_folder_holding_the_users_files(tmp_path, capsys):
    session = make_session(tmp_path / "s")
    out = tmp_path / "out"
    out.mkdir()
    (out / "000005.jpg").write_bytes(b"the user's own file")
    code, _, err = run(capsys, "export", str(session), "--format", "oscar", "--out", str(out))
    assert code == 2 and str(out) in one_error_line(err)
    assert (out / "000005.jpg").read_bytes() == b"the user's own file"
    assert sorted(p.name for p in out.iterdir()) == ["000005.jpg"]


def test_a_second_oscar_export_into_the_same_folder_is_refused(tmp_path, capsys):
    session = make_session(tmp_path / "s")
    out = tmp_path / "out"
    code, _, _ = run(capsys, "export", str(session), "--format", "oscar", "--out", str(out))
    assert code == 0
    before = tree_bytes(out)
    code, _, err = run(capsys, "export", str(session), "--format", "oscar", "--out", str(out))
    assert code == 2 and "already exists" in one_error_line(err)
    assert tree_bytes(out) == before


def test_an_empty_existing_folder_is_accepted_and_filled(tmp_path, capsys):
    session = make_session(tmp_path / "s", n=5)
    out = tmp_path / "out"
    out.mkdir()
    code, stdout, _ = run(capsys, "export", str(session), "--format", "oscar", "--out", str(out))
    assert code == 0 and len(list(out.glob("*.jpg"))) == 5 and len(list(out.glob("*.csv"))) == 1
    assert stdout.strip().splitlines()[-1] == str(out / f"{session.name}.csv")


def test_a_failed_export_leaves_no_half_folder(tmp_path, monkeypatch):
    from ndst_app.interop import oscar

    session = make_session(tmp_path / "s", n=40)
    copied = []

    def copy_then_fail(src, dst, follow_symlinks=True):
        if len(copied) == 20:
            raise OSError(28, "No space left on device")
        copied.append(dst)
        Path(dst).write_bytes(Path(src).read_bytes())

    monkeypatch.setattr(oscar.shutil, "copyfile", copy_then_fail)
    with pytest.raises(OutputError, match="No space left"):
        oscar.export_oscar(session, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["s"]  # no .partial folder either


def test_an_interrupted_lerobot_export_leaves_nothing(tmp_path, monkeypatch):
    from ndst_app.interop import lerobot

    session = make_session(tmp_path / "s", n=10)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(lerobot, "_write_jsonl", interrupted)
    with pytest.raises(KeyboardInterrupt):
        lerobot.export_lerobot([session], tmp_path / "ds")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_publishing_refuses_a_file_and_renames_on_success(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="not a folder"), publishing(tmp_path / "f"):
        pass
    with publishing(tmp_path / "new") as tmp:
        (tmp / "a").write_text("a")
        assert not (tmp_path / "new").exists()
    assert (tmp_path / "new" / "a").read_text() == "a"


def test_view_save_refuses_an_existing_file(tmp_path, capsys):
    session = make_session(tmp_path / "s", n=5)
    rrd = tmp_path / "mine.rrd"
    rrd.write_bytes(b"user data")
    code, _, err = run(capsys, "view", str(session), "--save", str(rrd))
    assert code == 2 and str(rrd) in one_error_line(err)
    assert rrd.read_bytes() == b"user data"


def test_compare_refuses_a_folder_holding_files(tmp_path, capsys):
    a, b = make_session(tmp_path / "s", n=5), make_session(tmp_path / "s", n=5)
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    code, _, err = run(capsys, "compare", str(a), str(b), "--out", str(out))
    assert code == 2 and "already exists" in one_error_line(err)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_export_to_proc_self_is_one_line(tmp_path, capsys):
    session = make_session(tmp_path / "s", n=3)
    for fmt in ("oscar", "lerobot"):
        code, _, err = run(capsys, "export", str(session), "--format", fmt, "--out", "/proc/self")
        assert code == 2 and "/proc/self" in one_error_line(err)


# -- 2. serve fails fast ------------------------------------------------------------------------
def test_bind_problem_names_bad_hosts_and_ports():
    assert bind_problem("127.0.0.1", 0) is None
    assert "70000" in bind_problem("127.0.0.1", 70000)
    assert "256.1.1.1" in bind_problem("256.1.1.1", 8080)
    assert "8.8.8.8" in bind_problem("8.8.8.8", 8080)


@pytest.mark.slow  # spawns processes
@pytest.mark.parametrize(
    ("option", "value", "named"),
    [
        ("--port", "70000", "--port"),
        ("--port", "-1", "--port"),
        ("--host", "8.8.8.8", "8.8.8.8"),
        ("--host", "256.1.1.1", "256.1.1.1"),
        ("--host", "no-such-host.invalid", "no-such-host.invalid"),
    ],
)
def test_serve_with_a_bad_host_or_port_exits_within_5_s(tmp_path, option, value, named):
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "ndst_app.cli", "serve", "--no-browser", f"{option}={value}"]
        + ["--sessions-dir", str(tmp_path / "s"), "--models-dir", str(tmp_path / "m")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=30,
    )
    assert time.monotonic() - t0 < 5.0
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("ndst-app serve: error:") and named in last
    if option == "--host":
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


# -- 3. one bad file never hides the others -----------------------------------------------------
def damage_meta(session: Path, text: str) -> None:
    (session / "meta.json").write_text(text)


@pytest.mark.parametrize(
    ("edit", "named"),
    [
        (lambda m: "[" * 200_000 + "]" * 200_000, "nested too deeply"),
        (lambda m: m.replace('"control_hz": 20.0', '"control_hz": 1e400'), "control_hz"),
        (lambda m: m.replace('"control_hz": 20.0', '"control_hz": 1' + "0" * 400), "control_hz"),
        (
            lambda m: m.replace('"camera": {}', '"camera": ' + '{"a": ' * 900 + "1" + "}" * 900),
            "nested too deeply",
        ),
    ],
)
def test_one_damaged_meta_is_listed_and_the_others_normally(tmp_path, capsys, edit, named):
    root = tmp_path / "s"
    bad = make_session(root, n=5, driver="alice")
    good_same = make_session(root, n=5, driver="alice")
    good_other = make_session(root, n=5, driver="bob")
    damage_meta(bad, edit((bad / "meta.json").read_text()))
    code, out, err = run(capsys, "sessions", "--sessions-dir", str(root))
    assert code == 0 and "Traceback" not in err
    assert good_same.name in out and good_other.name in out
    damaged = [line for line in out.splitlines() if bad.name in line]
    assert len(damaged) == 1 and "DAMAGED" in damaged[0] and "meta.json" in damaged[0]
    assert named in damaged[0]
    code, out, _ = run(capsys, "sessions", "--json", "--sessions-dir", str(root))
    rows = {r["session"]: r for r in json.loads(out)}
    assert "damaged" in rows[bad.name] and rows[good_other.name]["complete"] is True
    code, _, err = run(capsys, "metrics", str(bad))
    assert code == 2 and "meta.json" in one_error_line(err)


def test_the_apps_session_list_shows_the_good_sessions_beside_a_damaged_one(tmp_path):
    from ndst_app.app.library import load_driver_data

    root = tmp_path / "s"
    bad, good = make_session(root, n=5), make_session(root, n=5)
    damage_meta(bad, (bad / "meta.json").read_text().replace("20.0", "1" + "0" * 400, 1))
    data = load_driver_data(root, tmp_path / "models", "alice")
    assert [r["id"] for r in data.rows] == [good.name]
    assert len(data.broken) == 1 and bad.name in data.broken[0]


def test_missing_frames_in_the_middle_are_reported_everywhere(tmp_path, capsys):
    root = tmp_path / "s"
    session = make_session(root, n=300)
    for i in range(100, 200):
        (session / "frames" / f"{i:06d}.jpg").unlink()
    s = Session.open(session)
    assert len(s) == 300 and not s.meta.complete
    assert s.bad_frames.tolist() == list(range(100, 200))
    assert "rows 100-199" in s.frames_problem
    code, out, _ = run(capsys, "sessions", "--sessions-dir", str(root))
    (row,) = [line for line in out.splitlines() if line.startswith("alice")]
    assert row.rstrip().endswith("NO") and "rows 100-199" in out
    for fmt in ("oscar", "lerobot"):
        code, _, err = run(
            capsys, "export", str(session), "--format", fmt, "--out", str(tmp_path / fmt)
        )
        assert code == 2 and "rows 100-199" in one_error_line(err)
        assert not (tmp_path / fmt).exists()
    code, _, err = run(capsys, "view", str(session), "--save", str(tmp_path / "v.rrd"))
    assert code == 2 and "rows 100-199" in one_error_line(err)
    assert not (tmp_path / "v.rrd").exists()
    code, _, _ = run(capsys, "view", str(session), "--save", str(tmp_path / "v.rrd"), "--no-images")
    assert code == 0  # the telemetry alone is intact


# -- 4. no read outside the session -------------------------------------------------------------
def outside_jpeg(tmp_path: Path) -> Path:
    src = make_session(tmp_path / "elsewhere", n=1, driver="other")
    secret = tmp_path / "secret.jpg"
    secret.write_bytes((src / "frames" / "000000.jpg").read_bytes() + b"SECRET")
    return secret


@pytest.mark.parametrize("kind", ["absolute", "dotdot", "symlink", "frames-symlink"])
def test_frames_outside_the_session_are_never_read(tmp_path, capsys, kind):
    secret = outside_jpeg(tmp_path)
    session = make_session(tmp_path / "s", n=10)
    if kind == "absolute":
        set_image_cell(session, 4, str(secret))
    elif kind == "dotdot":
        set_image_cell(session, 4, "frames/../../../../secret.jpg")
    elif kind == "symlink":
        frame = session / "frames" / "000004.jpg"
        frame.unlink()
        frame.symlink_to("/etc/passwd")
    else:
        real = tmp_path / "real-frames"
        (session / "frames").rename(real)
        (session / "frames").symlink_to(real)
    s = Session.open(session)
    assert s.frames_problem is not None and not s.meta.complete
    with pytest.raises(SessionError):
        s.image_path(4)
    for fmt in ("oscar", "lerobot"):
        out = tmp_path / fmt
        code, _, err = run(capsys, "export", str(session), "--format", fmt, "--out", str(out))
        assert code == 2 and str(session) in one_error_line(err)
        assert not out.exists()
    code, _, err = run(capsys, "view", str(session), "--save", str(tmp_path / "v.rrd"))
    assert code == 2 and not (tmp_path / "v.rrd").exists()


def test_frame_file_accepts_only_regular_files_in_frames(tmp_path):
    session = make_session(tmp_path / "s", n=2)
    assert frame_file(session, "frames/000001.jpg") == session / "frames" / "000001.jpg"
    for rel in ("/etc/passwd", "frames/../meta.json", "meta.json", "frames/x/../000001.jpg"):
        with pytest.raises(SessionError, match="not a file in the session's frames folder"):
            frame_file(session, rel, "row 1")
    with pytest.raises(SessionError, match="is missing"):
        frame_file(session, "frames/000009.jpg")
    (session / "frames" / "link.jpg").symlink_to(session / "frames" / "000001.jpg")
    with pytest.raises(SessionError, match="symlink"):
        frame_file(session, "frames/link.jpg")


def test_training_data_never_reads_an_outside_image(tmp_path):
    pytest.importorskip("torch")
    from ndst_app.nn.dataset import load_drive_arrays
    from ndst_app.nn.preprocess import InputConfig

    secret = outside_jpeg(tmp_path)
    session = make_session(tmp_path / "s", n=10)
    set_image_cell(session, 4, str(secret))
    with pytest.raises(SessionError, match="not a file in the session's frames folder"):
        load_drive_arrays([session], InputConfig(), threads=1)


# -- 5. one line instead of a traceback ---------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[" * 200_000, "nested too deeply"),
        (None, "road_width_m"),
        (None, "speed_zones"),
    ],
)
def test_hostile_track_files_are_one_error_naming_the_file(tmp_path, capsys, text, named):
    good = json.loads((TRACKS_DIR / "circuit-test.json").read_text())
    if named == "road_width_m":
        text = json.dumps(good).replace(f'"road_width_m": {good["road_width_m"]}', "§")
        text = text.replace("§", '"road_width_m": 1' + "0" * 400)
    elif named == "speed_zones":
        text = json.dumps(good | {"speed_zones": 5})
    path = tmp_path / "t.json"
    path.write_text(text)
    with pytest.raises(TrackError, match=named) as e:
        load_track(path)
    assert str(path) in str(e.value) and len(str(e.value)) < 300
    code, _, err = run(
        capsys,
        "record",
        "--driver",
        "a",
        "--track",
        str(path),
        "--autodrive",
        "standard",
        "--duration",
        "1",
        "--sessions-dir",
        str(tmp_path / "s"),
    )
    assert code == 2 and str(path) in one_error_line(err)


@pytest.mark.parametrize("option", ["--start-speed", "--start-station", "--dart"])
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_record_refuses_non_finite_numbers_while_parsing(tmp_path, capsys, option, value):
    argv = ["record", "--driver", "a", "--track", "circuit-test", "--autodrive", "standard"]
    with pytest.raises(SystemExit) as e:
        main([*argv, "--duration", "1", f"{option}={value}", "--sessions-dir", str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert (
        err.strip()
        .splitlines()[-1]
        .endswith(f"argument {option}: must be a finite number, got {value}")
    )
    assert not tmp_path.joinpath("a").exists()


def test_import_of_an_existing_session_id_is_one_line(tmp_path, capsys):
    existing = make_session(tmp_path / "s", n=3, driver="imp")
    csv_path = tmp_path / "run.csv"
    rows = [f"img{i}.jpg,0.01,0.5,0,{1000 + i / 15},5,5,0,0,0,0,{i},0,0,10" for i in range(5)]
    csv_path.write_text("\n".join(rows) + "\n")
    before = tree_bytes(existing)
    code, _, err = run(
        capsys,
        "import",
        "--format",
        "oscar",
        str(csv_path),
        "--driver",
        "imp",
        "--session-id",
        existing.name,
        "--sessions-dir",
        str(tmp_path / "s"),
    )
    assert code == 2 and existing.name in one_error_line(err)
    assert tree_bytes(existing) == before


class _ClosedPipe:
    """stdout after `| head` has exited: every write fails with EPIPE."""

    def __init__(self, fd: int) -> None:
        self._fd = fd

    def write(self, text: str) -> int:
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self) -> None:
        raise BrokenPipeError(32, "Broken pipe")

    def fileno(self) -> int:
        return self._fd


def test_sessions_into_a_closed_pipe_exits_quietly(tmp_path, capsys, monkeypatch):
    make_session(tmp_path / "s", n=2)
    r, w = os.pipe()
    os.close(r)
    monkeypatch.setattr(sys, "stdout", _ClosedPipe(w))
    try:
        assert main(["sessions", "--sessions-dir", str(tmp_path / "s")]) == 141
    finally:
        os.close(w)
    assert capsys.readouterr().err == ""


@pytest.mark.slow  # spawns a process
def test_sessions_piped_to_head_prints_no_traceback(tmp_path):
    root = tmp_path / "s"
    for _ in range(3):
        make_session(root, n=2)
    cmd = f"{sys.executable} -m ndst_app.cli sessions --json --sessions-dir {root} | head -c 10"
    proc = subprocess.run(cmd, shell=True, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert proc.stderr == "" and len(proc.stdout) == 10


def test_metrics_of_a_damaged_session_names_it(tmp_path, capsys):
    session = make_session(tmp_path / "s", n=30)
    csv_path = session / "telemetry.csv"
    csv_path.write_text(csv_path.read_text().replace(",10,10,", ",nan,inf,"))
    code, out, err = run(capsys, "metrics", str(session))
    assert code == 0 or str(session) in one_error_line(err)


def test_scan_sessions_survives_values_no_check_foresaw(tmp_path, monkeypatch):
    good = make_session(tmp_path / "s", n=3)
    bad = make_session(tmp_path / "s", n=3)
    real = Session._read

    def explode(path):
        if path == bad:
            raise OverflowError("math range error")
        return real(path)

    monkeypatch.setattr(Session, "_read", staticmethod(explode))
    sessions, broken = scan_sessions(tmp_path / "s")
    assert [s.path for s in sessions] == [good]
    assert broken[0].path == bad and "OverflowError" in broken[0].error


def test_lerobot_export_names_a_non_finite_command(tmp_path, capsys):
    session = make_session(tmp_path / "s", n=10)
    csv_path = session / "telemetry.csv"
    lines = csv_path.read_text().splitlines()
    steering = lines[0].split(",").index("steering")
    cells = lines[4].split(",")
    cells[steering] = "inf"
    lines[4] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "ds"
    code, _, err = run(capsys, "export", str(session), "--format", "lerobot", "--out", str(out))
    line = one_error_line(err)
    assert code == 2 and str(csv_path) in line and "steering" in line and "row 3" in line
    assert not out.exists()


@pytest.mark.parametrize(
    ("piece", "field", "value", "named"),
    [
        (1, "angle_deg", 5e-324, "pieces[1]: its length 0.0 m"),
        (0, "length_m", 1e308, "pieces[0]: the track grows longer than the limit of 1000000 m"),
    ],
)
def test_track_geometry_at_the_ends_of_float_is_refused(tmp_path, piece, field, value, named):
    # Found by tests/test_fuzz.py: each number is finite, the piece or the sum is not.
    d = {
        "name": "edge",
        "road_width_m": 8.0,
        "lane_offset_m": -2.0,
        "closed": False,
        "pieces": [
            {"type": "straight", "length_m": 1e308},
            {"type": "arc", "radius_m": 50.0, "angle_deg": 90.0, "direction": "left"},
            {"type": "straight", "length_m": 1e308},
        ],
    }
    d["pieces"][piece][field] = value
    if field == "angle_deg":
        d["pieces"][0]["length_m"] = d["pieces"][2]["length_m"] = 10.0
    path = tmp_path / "edge.json"
    path.write_text(json.dumps(d))
    with pytest.raises(TrackError, match=re.escape(named)) as e:
        load_track(path)
    assert str(e.value).startswith(str(path))


def test_an_interrupted_file_save_leaves_no_file(tmp_path):
    target = tmp_path / "v.rrd"
    with pytest.raises(KeyboardInterrupt), publishing_file(target, "--save") as tmp:
        tmp.write_bytes(b"half a recording")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    with publishing_file(target, "--save") as tmp:
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole" and [p.name for p in tmp_path.iterdir()] == ["v.rrd"]


def test_a_failed_compare_leaves_no_report_folder(tmp_path, monkeypatch):
    from ndst_app.reproduce import compare

    def half_written(sessions, out_dir, reference, command):
        (out_dir / "table.md").write_text("half")
        raise RuntimeError("figure failed")

    monkeypatch.setattr(compare, "_write_comparison", half_written)
    with pytest.raises(RuntimeError, match="figure failed"):
        compare.compare_drives([tmp_path / "x"], tmp_path / "cmp")
    assert list(tmp_path.iterdir()) == []


def _damaged_copy(tmp_path, column, row, value):
    """A complete recorded session with one telemetry cell replaced."""
    from ndst_app.cli import main as cli_main

    sessions = tmp_path / "s"
    args = ["record", "--driver", "dmg", "--track", "circuit-train", "--autodrive", "style-b"]
    assert cli_main([*args, "--duration", "2", "--sessions-dir", str(sessions)]) == 0
    (path,) = (sessions / "dmg").iterdir()
    csv_path = path / "telemetry.csv"
    lines = csv_path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[1 + row].split(",")
    cells[header.index(column)] = value
    lines[1 + row] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")
    return sessions, path


@pytest.mark.parametrize(
    ("column", "value", "what"),
    [
        ("speed_mps", "nan", "speed_mps has impossible values"),
        ("x_m", "1e308", "x_m has impossible values"),
        ("steering", "50", "steering has impossible values"),
        ("brake", "-3", "brake has impossible values"),
        ("t_s", "-30", "t_s does not increase"),
    ],
)
def test_impossible_values_make_a_session_damaged_untrainable_and_unscored(
    tmp_path, capsys, column, value, what
):
    from ndst_app.cli import main as cli_main
    from ndst_app.data.session import Session
    from ndst_app.personalize import training_sessions

    sessions, path = _damaged_copy(tmp_path, column, 10, value)
    s = Session.open(path)
    assert not s.meta.complete and any(what in d for d in s.damage)
    chosen, skipped = training_sessions(sessions, "dmg")
    assert not chosen and "damaged" in skipped[0] and what in skipped[0]
    capsys.readouterr()
    assert cli_main(["metrics", str(path)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and what in err[0] and "telemetry.csv" in err[0]


# -- 6. messages that named no file (issue 17, item 7) ------------------------------------------
def test_a_one_row_session_cannot_personalize_and_the_message_names_it(
    tmp_path, capsys, baseline_models
):
    session = make_session(tmp_path / "s", n=1, full_size=True)
    code, _, err = run(
        capsys,
        "personalize",
        "--driver",
        "alice",
        "--epochs",
        "1",
        "--no-lookahead",
        "--sessions-dir",
        str(tmp_path / "s"),
        "--models-dir",
        str(baseline_models),
    )
    line = [x for x in err.strip().splitlines() if x.startswith("ndst-app")]
    assert code == 2 and len(line) == 1 and "Traceback" not in err
    assert str(session) in line[0] and "chunk_split" not in line[0]
    assert "needs at least 2" in line[0]
    assert not (baseline_models / "personal" / "alice").exists() or not any(
        (baseline_models / "personal" / "alice").iterdir()
    )


def test_training_arrays_name_the_file_of_a_non_finite_speed(tmp_path):
    pytest.importorskip("torch")
    from ndst_app.nn.dataset import load_drive_arrays
    from ndst_app.nn.preprocess import InputConfig

    session = make_session(tmp_path / "s", n=10, full_size=True)
    csv_path = session / "telemetry.csv"
    lines = csv_path.read_text().splitlines()
    speed = lines[0].split(",").index("speed_mps")
    cells = lines[5].split(",")
    cells[speed] = "nan"
    lines[5] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError) as e:
        load_drive_arrays([session], InputConfig(), threads=1)
    message = str(e.value)
    assert message.startswith(str(csv_path)) and "speed_mps" in message and "row 4" in message
    assert "contains NaN" not in message


def test_an_analysis_error_deep_in_metrics_names_the_session(tmp_path, capsys, monkeypatch):
    from ndst_app.analysis import metrics

    session = make_session(tmp_path / "s", n=10)

    def domain_error(_):
        raise ValueError("math domain error")

    monkeypatch.setattr(metrics, "session_metrics", domain_error)
    code, _, err = run(capsys, "metrics", str(session))
    line = one_error_line(err)
    assert code == 2 and str(session) in line and "math domain error" in line


def set_cell(session: Path, row: int, column: str, value: str) -> Path:
    csv_path = session / "telemetry.csv"
    lines = csv_path.read_text().splitlines()
    cells = lines[row + 1].split(",")
    cells[lines[0].split(",").index(column)] = value
    lines[row + 1] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")
    return csv_path


def test_lerobot_export_of_values_beyond_json_names_the_file(tmp_path, capsys):
    # 1e300 is finite, its variance is not: "Out of range float values are not JSON compliant".
    session = make_session(tmp_path / "s", n=10)
    csv_path = set_cell(session, 3, "yaw_rate_rps", "1e300")
    out = tmp_path / "ds"
    code, _, err = run(capsys, "export", str(session), "--format", "lerobot", "--out", str(out))
    line = one_error_line(err)
    assert code == 2 and str(csv_path) in line and "yaw_rate_rps" in line
    assert "JSON" not in line and not out.exists()


def test_oscar_import_of_values_beyond_a_measurement_names_the_line(tmp_path, capsys):
    csv_path = tmp_path / "run.csv"
    rows = [f"img{i}.jpg,0.01,0.5,0,{1000 + i / 15},5,5,0,0,0,0,{i},0,0,10" for i in range(5)]
    rows[2] = rows[2].replace(",0,0,10", ",1e300,0,10")
    csv_path.write_text("\n".join(rows) + "\n")
    code, _, err = run(
        capsys,
        "import",
        "--format",
        "oscar",
        str(csv_path),
        "--driver",
        "imp",
        "--sessions-dir",
        str(tmp_path / "s"),
    )
    line = one_error_line(err)
    assert code == 2 and f"{csv_path}: line 3: column pos_y" in line
    assert not (tmp_path / "s").exists() or not list((tmp_path / "s").rglob("meta.json"))


@pytest.mark.parametrize("value", ["nan", "inf", "1e308", "-5"])
def test_export_start_epoch_must_be_a_time_import_can_read(tmp_path, capsys, value):
    session = make_session(tmp_path / "s", n=3)
    with pytest.raises(SystemExit) as e:
        main(
            ["export", str(session), "--format", "oscar", "--out", str(tmp_path / "o")]
            + [f"--start-epoch={value}"]
        )
    assert e.value.code == 2
    assert "argument --start-epoch:" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "o").exists()


def test_a_meta_claiming_an_impossible_rate_is_damaged_naming_the_field(tmp_path):
    session = make_session(tmp_path / "s", n=3)
    damage_meta(session, (session / "meta.json").read_text().replace("20.0", "1e308", 1))
    sessions, broken = scan_sessions(tmp_path / "s")
    assert not sessions and "control_hz" in broken[0].error and "meta.json" in broken[0].error


def pb_card_dir(tmp_path: Path, baseline_models: Path) -> tuple[Path, str]:
    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.checkpoint import file_sha256, save_model
    from ndst_app.nn.pb import PB
    from ndst_app.nn.preprocess import ActionScale

    sha = file_sha256(baseline_models / "baseline" / "model.pt")
    folder = baseline_models / "personal" / "x" / "20260101-000000-0000"
    card = {"action_scale": ActionScale(), "parent_bdm_sha256": sha}
    save_model(folder, PB(BDM().road_features_size), card)
    return folder, sha


@pytest.mark.parametrize(
    ("edit", "named"),
    [
        (lambda t, c: "[" * 100_000 + "]" * 100_000, "nested too deeply"),
        (lambda t, c: t.replace('"format_version": ', '"x": 1' + "0" * 5000 + ', "y": '), "JSON"),
        (lambda t, c: json.dumps(c | {"parent_bdm_sha256": 12345}), "parent_bdm_sha256"),
        (lambda t, c: json.dumps(c | {"parent_bdm_sha256": None}), "parent_bdm_sha256"),
        (lambda t, c: json.dumps(c | {"road_features_size": 10**12}), "road_features_size"),
        (lambda t, c: json.dumps(c | {"lookahead_size": 10**12}), "lookahead_size"),
        (lambda t, c: json.dumps(c | {"lookahead_size": "abc"}), "lookahead_size"),
    ],
)
def test_hostile_cards_are_one_line_naming_the_card(tmp_path, capsys, baseline_models, edit, named):
    pytest.importorskip("torch")
    from ndst_app.nn.checkpoint import ModelError, load_pb

    folder, sha = pb_card_dir(tmp_path, baseline_models)
    text = (folder / "card.json").read_text()
    (folder / "card.json").write_text(edit(text, json.loads(text)))
    with pytest.raises(ModelError, match=named) as e:
        load_pb(folder, bdm_sha256=sha)
    assert str(e.value).startswith(str(folder / "card.json"))
    code, _, err = run(
        capsys,
        "drive",
        "--track",
        "circuit-test",
        "--policy",
        "personal:x",
        "--duration",
        "1",
        "--out",
        str(tmp_path / "d"),
        "--models-dir",
        str(baseline_models),
    )
    lines = [x for x in err.strip().splitlines() if x.startswith("ndst-app")]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err
    assert str(folder / "card.json") in lines[0]


def test_training_arrays_name_a_frame_of_the_wrong_size(tmp_path):
    pytest.importorskip("torch")
    from ndst_app.nn.dataset import load_drive_arrays
    from ndst_app.nn.preprocess import InputConfig

    session = make_session(tmp_path / "s", n=3)
    with pytest.raises(SessionError, match="the frame is 32x16 pixels") as e:
        load_drive_arrays([session], InputConfig(), threads=1)
    assert str(e.value).startswith(str(session / "frames"))


# -- 7. minor: loopback hosts, the real bind address ---------------------------------------------
@pytest.mark.parametrize(
    ("host", "loop"),
    [("127.0.0.1", True), ("127.0.0.2", True), ("127.255.0.9", True), ("::1", True)]
    + [("localhost", True), ("", False), ("0.0.0.0", False), ("::", False), ("10.0.0.1", False)]
    + [("example.invalid", False)],
)
def test_only_loopback_addresses_count_as_loopback(host, loop):
    from ndst_app.app.address import is_loopback
    from ndst_app.app.settings import AppConfig

    assert is_loopback(host) is loop and AppConfig(host=host).loopback is loop


def test_the_ready_line_says_where_the_server_really_listens():
    from ndst_app.app.address import listening_on

    assert listening_on("", 8080) == "every IPv4 and IPv6 address, port 8080"
    assert listening_on("0.0.0.0", 80) == "every IPv4 address (0.0.0.0), port 80"
    assert listening_on("10.1.2.3", 80) == "10.1.2.3:80"
    assert listening_on("fe80::1", 80) == "[fe80::1]:80"


@pytest.mark.slow  # spawns the server
@pytest.mark.parametrize(("host", "warns"), [("127.0.0.2", False), ("", True)])
def test_serve_warns_only_off_loopback_and_prints_the_bind_address(tmp_path, host, warns):
    proc = subprocess.Popen(
        [sys.executable, "-m", "ndst_app.cli", "serve", "--no-browser", "--port", "0"]
        + [f"--host={host}", "--sessions-dir", str(tmp_path / "s")]
        + ["--models-dir", str(tmp_path / "m")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        ready = ""
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and "is ready at" not in ready:
            ready = proc.stdout.readline()
            if not ready and proc.poll() is not None:
                break
        assert "is ready at" in ready, proc.stderr.read()
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    assert ("warning: serving on" in err) is warns
    if host == "":
        assert "listening on every IPv4 and IPv6 address" in ready
        assert "serving on every IPv4 and IPv6 address" in err
    else:
        assert "listening on" not in ready and "127.0.0.2" in ready
