"""Sessions on disk: the writer, the reader, crash safety, names, exclusions and listing."""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import ndst_app
from ndst_app.data.names import InvalidNameError, validate_driver_name, validate_session_id
from ndst_app.data.session import (
    POLICY_COLUMNS,
    SCHEMA_VERSION,
    TELEMETRY_COLUMNS,
    Session,
    SessionError,
    SessionMeta,
    SessionWriter,
    as_stored,
    list_sessions,
    new_id_dir,
    new_session_id,
    resolve_session,
    scan_sessions,
    update_meta,
)

REPO = Path(__file__).resolve().parents[1]
HZ = 20.0
ROW_COLUMNS = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]


def make_row(i: int, rng: np.random.Generator, policy: bool = False) -> dict[str, float]:
    row = {c: float(rng.normal(0.0, 10.0)) for c in ROW_COLUMNS}
    row["t_s"] = i / HZ
    row["x_m"] = 1000.0 + 3.0 * i + 0.123456
    row["station_m"] = 12000.0 + 1.5 * i
    # Values a recorder can write: commands within their travel, speeds not negative.
    row["steering"] = float(rng.uniform(-1.0, 1.0))
    row["throttle"], row["brake"] = (float(x) for x in rng.uniform(0.0, 1.0, 2))
    row["speed_mps"], row["target_speed_mps"] = abs(row["speed_mps"]), abs(row["target_speed_mps"])
    if policy:
        row.update({c: float(rng.uniform(0.0, 1.0)) for c in POLICY_COLUMNS})
        row["guard"] = float(i % 2)
    return row


def make_image(i: int) -> np.ndarray:
    # Smooth, so JPEG error stays small, and different per channel, so an RGB/BGR swap shows.
    h, w = 16, 32
    x = np.linspace(0, 1, w)[None, :]
    y = np.linspace(0, 1, h)[:, None]
    r = 40 + 150 * x + 0 * y
    g = 60 + 100 * y + 0 * x
    b = np.full((h, w), 20.0 + (3 * i) % 200)
    return np.stack([r, g, b], axis=-1).astype(np.uint8)


def record(
    root: Path,
    n: int,
    driver: str = "alice",
    images: bool = True,
    close: bool = True,
    seed: int = 0,
    **kwargs: object,
) -> tuple[Path, list[dict[str, float]]]:
    rng = np.random.default_rng(seed)
    rows = [make_row(i, rng, policy=bool(kwargs.get("policy_columns"))) for i in range(n)]
    w = SessionWriter(root, driver, "oval", kwargs.pop("source", "human"), HZ, **kwargs)
    for i, row in enumerate(rows):
        w.append(row, make_image(i) if images else None)
    if close:
        w.close()
    return w.path, rows


def test_as_stored_is_exactly_what_a_session_gives_back(tmp_path: Path) -> None:
    # The driver feeds the networks as_stored(frame): it must equal the training frame.
    path, _ = record(tmp_path, 3)
    s = Session.open(path)
    for i in range(3):
        np.testing.assert_array_equal(s.image(i), as_stored(make_image(i)))


def rewrite_lines(csv_path: Path, edit) -> None:
    lines = csv_path.read_text().split("\n")
    csv_path.write_text("\n".join(edit(lines)))


# ----------------------------------------------------------------------------- round trip


def test_round_trip_values_images_and_meta(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    rows = [make_row(i, rng) for i in range(50)]
    camera = {"width": 32, "height": 16, "fov_deg": 60.0}
    with SessionWriter(
        tmp_path, "alice", "assets/tracks/oval.json", "human", HZ, camera=camera, extra={"seed": 7}
    ) as w:
        for i, row in enumerate(rows):
            w.append(row, make_image(i))
        assert w.frame_count == 50
    assert w.path == tmp_path / "alice" / w.session_id

    s = Session.open(w.path)
    assert len(s) == 50
    assert s.columns == TELEMETRY_COLUMNS
    assert s.warnings == ()
    m = s.meta
    assert (m.schema_version, m.driver, m.source, m.control_hz) == (1, "alice", "human", HZ)
    assert m.track == "assets/tracks/oval.json"
    assert m.camera == camera and m.extra == {"seed": 7} and m.vehicle == {}
    assert m.app_version == ndst_app.__version__
    assert m.complete and not m.telemetry_only and s.has_images()
    assert m.frame_count == 50
    assert m.duration_s == pytest.approx(50 / HZ)
    assert m.excluded == () and not m.excluded_all

    np.testing.assert_array_equal(s.column("frame"), np.arange(50))
    assert s.column("frame").dtype == np.float64
    for c in ROW_COLUMNS:
        want = np.array([r[c] for r in rows])
        if c in ("x_m", "y_m", "station_m"):
            np.testing.assert_allclose(s.column(c), want, atol=6e-4, err_msg=c)
        elif c == "t_s":
            np.testing.assert_allclose(s.column(c), want, atol=6e-5, err_msg=c)
        else:
            np.testing.assert_allclose(s.column(c), want, rtol=1e-5, atol=1e-9, err_msg=c)
    assert list(s.column("source")) == ["human"] * 50
    assert s.column("image")[7] == "frames/000007.jpg"

    for i in (0, 23, 49, -1):
        img = s.image(i)
        assert img.dtype == np.uint8 and img.shape == (16, 32, 3)
        diff = np.abs(img.astype(int) - make_image(i % 50).astype(int))
        assert diff.mean() < 4, i
    # On disk the JPEG must be a normal BGR-encoded file: red channel left-to-right gradient.
    bgr = cv2.imread(str(w.path / "frames" / "000000.jpg"))
    assert abs(float(bgr[..., 2].mean()) - float(make_image(0)[..., 0].mean())) < 4

    raw = json.loads((w.path / "meta.json").read_text())
    assert raw["schema_version"] == SCHEMA_VERSION
    assert raw["excluded"] == [] and raw["excluded_all"] is False
    assert SessionMeta.from_dict(raw, w.path / "meta.json") == m
    with pytest.raises(KeyError, match="nonexistent"):
        s.column("nonexistent")
    with pytest.raises(ValueError):
        s.column("t_s")[0] = 5.0  # read-only: shared views of the session's data


def test_rows_without_images_and_source_override(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    w = SessionWriter(tmp_path, "bob", "oval", "policy", HZ)
    w.append(make_row(0, rng), make_image(0))
    row = make_row(1, rng)
    row["source"] = "human"  # a takeover step inside a policy drive
    w.append(row)
    w.close()
    s = Session.open(w.path)
    assert list(s.column("image")) == ["frames/000000.jpg", ""]
    assert list(s.column("source")) == ["policy", "human"]
    assert s.image_path(1) is None
    with pytest.raises(SessionError, match="has no image"):
        s.image(1)
    with pytest.raises(IndexError):
        s.image(2)


def test_telemetry_only_session(tmp_path: Path) -> None:
    path, _ = record(tmp_path, 30, images=False, source="scripted")
    s = Session.open(path)
    assert s.meta.telemetry_only and not s.has_images()
    assert s.meta.complete and len(s) == 30


def test_policy_columns(tmp_path: Path) -> None:
    path, rows = record(tmp_path, 25, source="policy", policy_columns=True)
    s = Session.open(path)
    assert s.columns == TELEMETRY_COLUMNS + POLICY_COLUMNS
    assert s.policy_columns
    for c in POLICY_COLUMNS:
        np.testing.assert_allclose(s.column(c), [r[c] for r in rows], rtol=1e-5, err_msg=c)
    header = (path / "telemetry.csv").read_text().split("\n")[0]
    assert header.split(",")[-len(POLICY_COLUMNS) :] == list(POLICY_COLUMNS)

    w = SessionWriter(tmp_path, "alice", "oval", "policy", HZ, policy_columns=True)
    row = make_row(0, np.random.default_rng(0))  # no policy values
    with pytest.raises(ValueError, match="bdm_steering"):
        w.append(row)
    w.discard()


def test_append_rejects_bad_rows(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    w = SessionWriter(tmp_path, "alice", "oval", "human", HZ)
    row = make_row(0, rng)
    del row["speed_mps"], row["yaw_rad"]
    with pytest.raises(ValueError, match="speed_mps, yaw_rad"):
        w.append(row)
    with pytest.raises(ValueError, match="speeed"):
        w.append({**make_row(0, rng), "speeed": 1.0})
    with pytest.raises(ValueError, match="frame"):
        w.append({**make_row(0, rng), "frame": 0})
    with pytest.raises(TypeError, match="throttle"):
        w.append({**make_row(0, rng), "throttle": "full"})
    with pytest.raises(ValueError, match="source"):
        w.append({**make_row(0, rng), "source": "robot"})
    with pytest.raises(ValueError, match="RGB uint8"):
        w.append(make_row(0, rng), np.zeros((16, 32), np.uint8))
    assert w.frame_count == 0  # nothing half-written by the rejected rows
    w.append(make_row(0, rng), make_image(0))
    w.close()
    assert len(Session.open(w.path)) == 1
    with pytest.raises(ValueError, match="closed"):
        w.append(make_row(1, rng))


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("old", "new", "expect"),
    [
        ("throttle", "throtle", "throtle"),  # a typo is named
        (",brake,", ",", "brake"),  # a missing column is named
        ("speed_mps,vx_mps", "vx_mps,speed_mps", "speed_mps"),  # order matters
    ],
)
def test_header_error_names_the_column(tmp_path: Path, old: str, new: str, expect: str) -> None:
    path, _ = record(tmp_path, 5)

    def edit(lines: list[str]) -> list[str]:
        lines[0] = lines[0].replace(old, new, 1)
        return lines

    rewrite_lines(path / "telemetry.csv", edit)
    with pytest.raises(SessionError, match="telemetry.csv") as e:
        Session.open(path)
    assert repr(expect) in str(e.value)


def test_corrupt_meta_json_names_the_file(tmp_path: Path) -> None:
    path, _ = record(tmp_path, 5)
    meta_path = path / "meta.json"
    good = json.loads(meta_path.read_text())

    meta_path.write_text('{"schema_version": 1, "driver": ')
    with pytest.raises(SessionError, match="meta.json.*not valid JSON"):
        Session.open(path)

    for change, key in [
        ({"frame_count": "many"}, "frame_count"),
        ({"complete": "yes"}, "complete"),
        ({"source": "robot"}, "source"),
        ({"control_hz": 0}, "control_hz"),
        ({"driver": "../etc"}, "driver"),
        ({"excluded": [{"from_s": 5, "to_s": 1}]}, "excluded"),
        ({"schema_version": 99}, "schema_version"),
        ({"bogus": 1}, "bogus"),
    ]:
        meta_path.write_text(json.dumps({**good, **change}))
        with pytest.raises(SessionError, match="meta.json") as e:
            Session.open(path)
        assert key in str(e.value), (change, str(e.value))

    meta_path.write_text(json.dumps({k: v for k, v in good.items() if k != "track"}))
    with pytest.raises(SessionError, match="meta.json.*track"):
        Session.open(path)
    meta_path.unlink()
    with pytest.raises(SessionError, match="meta.json"):
        Session.open(path)


def test_damage_in_the_middle_raises_with_line_and_column(tmp_path: Path) -> None:
    path, _ = record(tmp_path, 20)

    def edit(lines: list[str]) -> list[str]:
        cells = lines[5].split(",")
        cells[TELEMETRY_COLUMNS.index("brake")] = "oops"
        lines[5] = ",".join(cells)
        return lines

    rewrite_lines(path / "telemetry.csv", edit)
    with pytest.raises(SessionError, match=r"telemetry.csv: line 6: column brake"):
        Session.open(path)


# ----------------------------------------------------------------------------- crash tolerance


def test_truncated_last_line_is_dropped(tmp_path: Path) -> None:
    path, rows = record(tmp_path, 50)
    csv_path = path / "telemetry.csv"
    data = csv_path.read_bytes()
    csv_path.write_bytes(data[: len(data) - 25])  # cut inside the last row
    s = Session.open(path)
    assert len(s) == 49
    assert not s.meta.complete and s.meta.frame_count == 49
    assert any("truncated" in w for w in s.warnings)
    np.testing.assert_allclose(s.column("steering"), [r["steering"] for r in rows[:49]], rtol=1e-5)
    assert s.image(48).shape == (16, 32, 3)


def test_garbage_tail_and_missing_trailing_images_are_dropped(tmp_path: Path) -> None:
    path, _ = record(tmp_path, 40, close=False)
    # Power-loss style damage: a NUL-filled tail and the newest images gone or cut short.
    with open(path / "telemetry.csv", "ab") as f:
        f.write(b"\x00" * 40 + b"\n")
    s = Session.open(path)
    # The writer had synced 40 rows (2 seconds at 20 Hz) when the tail was added.
    assert len(s) == 40 and not s.meta.complete

    (path / "frames" / "000039.jpg").unlink()
    data = (path / "frames" / "000038.jpg").read_bytes()
    (path / "frames" / "000038.jpg").write_bytes(data[: len(data) // 2])
    s = Session.open(path)
    assert len(s) == 38
    assert any("image" in w for w in s.warnings)
    for i in range(len(s)):
        s.image(i)


def test_reading_a_session_while_it_records(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    w = SessionWriter(tmp_path, "alice", "oval", "human", HZ)
    for i in range(45):
        w.append(make_row(i, rng), make_image(i))
    assert w.synced_frame_count == 40
    s = Session.open(w.path)
    # Rows 40-44 may still sit in the writer's buffer; everything synced must be there.
    assert 40 <= len(s) <= 45
    assert not s.meta.complete and s.meta.frame_count == len(s)
    assert json.loads((w.path / "meta.json").read_text())["complete"] is False
    w.close()
    assert len(Session.open(w.path)) == 45


def test_exception_inside_with_marks_incomplete_and_keeps_rows(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    with (
        pytest.raises(RuntimeError, match="boom"),
        SessionWriter(tmp_path, "alice", "oval", "human", HZ) as w,
    ):
        for i in range(33):
            w.append(make_row(i, rng), make_image(i))
        raise RuntimeError("boom")
    s = Session.open(w.path)
    assert len(s) == 33
    assert not s.meta.complete
    assert json.loads((w.path / "meta.json").read_text())["frame_count"] == 33
    assert s.image(32).shape == (16, 32, 3)


def test_discard_removes_the_folder(tmp_path: Path) -> None:
    path, _ = record(tmp_path, 10, close=False)
    w = SessionWriter(tmp_path, "alice", "oval", "human", HZ)
    w.append(make_row(0, np.random.default_rng(0)), make_image(0))
    w.discard()
    assert not w.path.exists()
    assert path.exists()  # other takes stay

    w = SessionWriter(tmp_path, "alice", "oval", "human", HZ)
    w.close()
    w.discard()  # "Discard take" after Stop
    assert not w.path.exists()
    with pytest.raises(ValueError, match="discarded"):
        w.close()


# ----------------------------------------------------------------------------- names


@pytest.mark.parametrize(
    "bad",
    ["", "../x", "..", "a/b", "a\\b", "x" * 65, ".hidden", "-rf", "a..b", "naïve", "a b", "a\n"],
)
def test_bad_names_are_rejected(tmp_path: Path, bad: str) -> None:
    for validate in (validate_driver_name, validate_session_id):
        with pytest.raises(InvalidNameError) as e:
            validate(bad)
        assert repr(bad) in str(e.value) and "characters" in str(e.value)
        assert isinstance(e.value, ValueError)
    with pytest.raises(InvalidNameError):
        SessionWriter(tmp_path / "s", bad, "oval", "human", HZ)
    with pytest.raises(InvalidNameError):
        SessionWriter(tmp_path / "s", "alice", "oval", "human", HZ, session_id=bad)
    leftovers = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert leftovers == []


@pytest.mark.parametrize("good", ["alice", "Bob_2", "a", "x" * 64, "lap.3-fast", "7"])
def test_good_names_pass(good: str) -> None:
    assert validate_driver_name(good) == good
    assert validate_session_id(good) == good


def test_new_session_ids_are_sortable_and_valid() -> None:
    ids = [new_session_id() for _ in range(50)]
    # 4 hex digits: two ids of one second clash with p = 1/65536 (SessionWriter then draws
    # again), so 50 of them hold a clash 2 % of the time; three clashes would mean no entropy.
    assert len(set(ids)) >= 48
    for sid in ids:
        assert validate_session_id(sid) == sid
        date, clock, suffix = sid.split("-")
        assert len(date) == 8 and len(clock) == 6 and len(suffix) == 4
    assert sorted(i[:15] for i in ids) == [i[:15] for i in ids]


def test_new_id_dir_draws_again_on_a_clash(tmp_path: Path, monkeypatch) -> None:
    import ndst_app.data.ids as session_mod

    ids = iter(["20261217-120000-aaaa", "20261217-120000-aaaa", "20261217-120000-bbbb"])
    monkeypatch.setattr(session_mod, "new_session_id", lambda: next(ids))
    first = new_id_dir(tmp_path / "alice")
    second = new_id_dir(tmp_path / "alice")
    assert (first.name, second.name) == ("20261217-120000-aaaa", "20261217-120000-bbbb")
    assert first.is_dir() and second.is_dir()


def test_existing_session_id_is_refused(tmp_path: Path) -> None:
    SessionWriter(tmp_path, "alice", "oval", "human", HZ, session_id="take1").close()
    with pytest.raises(FileExistsError, match="take1"):
        SessionWriter(tmp_path, "alice", "oval", "human", HZ, session_id="take1")
    assert len(Session.open(tmp_path / "alice" / "take1")) == 0


# ----------------------------------------------------------------------------- exclusions


def test_exclusion_mask(tmp_path: Path) -> None:
    path, _ = record(tmp_path, 40, images=False)
    s = Session.open(path)
    assert s.training_mask().all()

    meta = update_meta(path, excluded=[(0.5, 1.0), {"from_s": 1.8, "to_s": 1.9}])
    assert meta.excluded == ((0.5, 1.0), (1.8, 1.9))
    raw = json.loads((path / "meta.json").read_text())
    assert raw["excluded"] == [{"from_s": 0.5, "to_s": 1.0}, {"from_s": 1.8, "to_s": 1.9}]
    s = Session.open(path)
    t = s.column("t_s")
    mask = s.training_mask()
    want = ~(((t >= 0.5) & (t <= 1.0)) | ((t >= 1.8) & (t <= 1.9)))
    np.testing.assert_array_equal(mask, want)
    assert mask.sum() == 40 - 11 - 3
    assert s.meta.complete and len(s) == 40  # editing meta keeps the session whole

    update_meta(path, excluded_all=True)
    assert not Session.open(path).training_mask().any()
    update_meta(path, excluded_all=False, excluded=[])
    assert Session.open(path).training_mask().all()

    with pytest.raises(SessionError, match="excluded"):
        update_meta(path, excluded=[(2.0, 1.0)])
    with pytest.raises(ValueError, match="driver"):
        update_meta(path, driver="mallory")
    with pytest.raises(TypeError, match="colour"):
        update_meta(path, colour="red")
    assert Session.open(path).meta.excluded == ()


# ----------------------------------------------------------------------------- listing


def test_list_and_resolve_sessions(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = tmp_path / "sessions"
    a1, _ = record(root, 3, driver="alice", session_id="20240101-000000-aaaa")
    a2, _ = record(root, 3, driver="alice", session_id="20240102-000000-bbbb")
    b1, _ = record(root, 3, driver="bob", session_id="20240101-120000-cccc")
    b2, _ = record(root, 3, driver="bob", session_id="20240102-000000-bbbb")  # same id as a2
    broken, _ = record(root, 3, driver="bob", session_id="20240103-000000-dddd")
    (broken / "meta.json").write_text("not json")
    (root / "bob" / "stray-folder").mkdir()  # no meta.json: silently skipped

    with caplog.at_level(logging.WARNING, logger="ndst_app.data.session"):
        sessions = list_sessions(root)
    assert [s.path for s in sessions] == [a1, a2, b1, b2]
    assert "20240103-000000-dddd" in caplog.text and "meta.json" in caplog.text
    assert [s.path for s in list_sessions(root, driver="bob")] == [b1, b2]
    assert list_sessions(root, driver="carol") == []
    assert list_sessions(tmp_path / "nowhere") == []

    ok, bad = scan_sessions(root)
    assert len(ok) == 4
    assert [b.path for b in bad] == [broken] and "meta.json" in bad[0].error

    assert resolve_session(root, str(a1)) == a1
    assert resolve_session(root, str(a1 / "meta.json")) == a1
    assert resolve_session(root, "bob/20240101-120000-cccc") == b1
    assert resolve_session(root, "20240101-120000-cccc") == b1
    with pytest.raises(SessionError, match="ambiguous.*alice/20240102-000000-bbbb"):
        resolve_session(root, "20240102-000000-bbbb")
    for ref in ("20990101-000000-ffff", "carol/x", "../etc", "a/b/c"):
        with pytest.raises(SessionError, match="no session"):
            resolve_session(root, ref)


# ----------------------------------------------------------------------------- speed


def test_100k_rows_load_quickly(tmp_path: Path) -> None:
    w = SessionWriter(tmp_path, "alice", "oval", "scripted", HZ, session_id="long")
    w.close()
    n = 100_000
    rng = np.random.default_rng(6)
    vals = rng.normal(size=(n, len(ROW_COLUMNS)))
    for name in ("steering", "throttle", "brake", "speed_mps", "target_speed_mps"):
        k = ROW_COLUMNS.index(name)
        vals[:, k] = rng.uniform(0.0, 1.0, n)  # values a recorder can write
    lines = [",".join(TELEMETRY_COLUMNS)]
    for i in range(n):
        cells = [f"{v:.6g}" for v in vals[i]]
        cells[0] = f"{i / HZ:.4f}"
        lines.append(f"{i},{cells[0]},,{','.join(cells[1:])},scripted")
    (w.path / "telemetry.csv").write_text("\n".join(lines) + "\n")
    update_meta(w.path, frame_count=n, duration_s=n / HZ, telemetry_only=True)

    best = float("inf")
    for _ in range(2):  # best of two keeps a busy machine from failing the test
        t0 = time.perf_counter()
        s = Session.open(w.path)
        best = min(best, time.perf_counter() - t0)
    assert len(s) == n and s.meta.complete
    np.testing.assert_allclose(s.column("steering"), vals[:, 1], rtol=1e-5)
    assert best < 2.0, f"100k rows took {best:.2f} s to load"


# ----------------------------------------------------------------------------- real crash

CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from ndst_app.data.session import SessionWriter, TELEMETRY_COLUMNS

    cols = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]
    w = SessionWriter(sys.argv[1], "crash", "oval", "scripted", 20.0, session_id="take")
    print("PATH", w.path, flush=True)
    img = np.zeros((16, 32, 3), np.uint8)
    deadline = time.monotonic() + 120  # never outlive a parent that failed to kill us
    i = 0
    while time.monotonic() < deadline:
        row = {c: i * 0.01 for c in cols}
        row["t_s"] = i / 20.0
        img[:] = (7 * i) % 256
        w.append(row, img)
        i += 1
        print("ROW", w.frame_count, w.synced_frame_count, flush=True)
        time.sleep(0.005)
    sys.exit(3)
    """
)


def test_sigkill_while_recording_loses_at_most_a_second(tmp_path: Path) -> None:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    path: Path | None = None
    appended = synced = 0
    try:
        deadline = time.monotonic() + 90
        # Kill mid-second, so rows that were written but not yet synced exist.
        while synced <= 100 or appended % int(HZ) != 13:
            try:
                line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail("the recording child stopped reporting")
            if line is None:
                pytest.fail(f"the recording child exited early: {proc.stderr.read()}")
            kind, *rest = line.split()
            if kind == "PATH":
                path = Path(rest[0])
            else:
                appended, synced = int(rest[0]), int(rest[1])
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    reader.join(timeout=30)
    # Lines printed before the kill still count: each was printed after its rows were written.
    while (line := lines.get_nowait() if not lines.empty() else None) is not None:
        _, a, y = line.split()
        appended, synced = max(appended, int(a)), max(synced, int(y))

    assert path is not None
    s = Session.open(path)
    print(f"appended >= {appended}, synced >= {synced}, read {len(s)}: {s.warnings}")
    assert not s.meta.complete
    assert s.meta.frame_count == len(s)
    assert len(s) >= synced  # every fsync'ed row survives
    assert len(s) >= appended - int(HZ)  # at most one second of rows is lost
    assert len(s) <= appended + 1
    assert json.loads((path / "meta.json").read_text())["frame_count"] <= len(s)
    np.testing.assert_array_equal(s.column("frame"), np.arange(len(s)))
    for i in range(len(s)):
        img = s.image(i)
        assert img.shape == (16, 32, 3)
        assert abs(float(img.mean()) - (7 * i) % 256) < 3, i


# ----------------------------------------------------------------------------- layering


def test_data_layer_imports_no_heavy_modules() -> None:
    code = (
        "import sys, ndst_app.data.session, ndst_app.data.names;"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'viser', 'pybullet')"
        " or m.startswith(('ndst_app.sim', 'ndst_app.nn', 'ndst_app.app'))];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stdout + out.stderr
