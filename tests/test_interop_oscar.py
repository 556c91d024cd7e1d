"""The authors' 15-column CSV: the sample file, a round trip, and clear errors."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from ndst_app.cli import main
from ndst_app.data.session import Session
from ndst_app.interop.oscar import OSCAR_COLUMNS, export_oscar, import_oscar, read_oscar_csv

# 150 rows of the authors' sample, in four stretches with jumps in time between them
# (tests/fixtures/README.md).
SAMPLE = Path(__file__).resolve().parent / "fixtures" / "oscar_sample_excerpt.csv"


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three seconds into a curve of circuit-train: yaw rate, sideslip and lateral g."""
    root = tmp_path_factory.mktemp("oscar-rec")
    code = main(
        [
            "record",
            "--driver",
            "rt",
            "--track",
            "circuit-train",
            "--autodrive",
            "style-b",
            "--duration",
            "3",
            "--start-station",
            "410",
            "--start-speed",
            "16",
            "--sessions-dir",
            str(root),
        ]
    )
    assert code == 0
    (path,) = [p.parent for p in root.glob("rt/*/meta.json")]
    return path


def test_sample_imports_as_telemetry_only_with_clipped_rows(tmp_path, capsys):
    code, out, err = run(
        capsys,
        "import",
        "--format",
        "oscar",
        str(SAMPLE),
        "--driver",
        "authors-a",
        "--sessions-dir",
        str(tmp_path),
    )
    assert code == 0, err
    assert "imported 150 rows" in out
    assert "clipped 36 row(s)" in out and "throttle 12" in out and "brake 25" in out
    assert "14.29 Hz" in out and "telemetry-only" in out
    s = Session.open(out.strip().splitlines()[-1])
    assert len(s) == 150 and s.meta.complete and s.meta.telemetry_only
    assert s.meta.source == "human" and s.meta.driver == "authors-a"
    # The median step: the jumps between the excerpt's stretches leave it at the sample's.
    assert s.meta.control_hz == pytest.approx(14.2857, abs=1e-3)
    info = s.meta.extra["imported_from"]
    assert info["clipped_rows"] == 36 and info["rows"] == 150
    assert info["mean_hz"] == pytest.approx(1.5287, abs=1e-3)  # the jumps count in the mean
    assert s.column("throttle").max() <= 1.0 and s.column("brake").max() <= 1.0
    assert s.column("t_s")[0] == 0.0 and s.column("t_s")[-1] == pytest.approx(97.47, abs=0.01)
    assert s.column("speed_mps").max() == pytest.approx(28.47, abs=0.01)
    assert set(np.unique(s.column("target_speed_mps"))) == {0.0, 10.0, 20.0, 30.0}
    assert np.isnan(s.column("station_m")).all()  # no --track
    # Moving forward along +x, as the sample does: heading near 0, vx the speed, vy about 0
    # (in the first three stretches; in the last one the car brakes hard and turns a little).
    moving = s.column("speed_mps")[:90] > 1.0
    assert moving.sum() > 50 and np.abs(s.column("yaw_rad")[:90][moving]).max() < 0.1
    assert np.abs(s.column("vy_mps")).max() < 0.05
    assert np.isfinite(s.column("ax_mps2")).all() and np.isfinite(s.column("ay_mps2")).all()


def test_personalize_refuses_a_telemetry_only_import(tmp_path):
    from ndst_app.personalize import PersonalizeConfig, personalize, training_sessions

    import_oscar(SAMPLE, tmp_path, "authors-a")
    chosen, skipped = training_sessions(tmp_path, "authors-a")
    assert not chosen and "telemetry only (no camera frames)" in skipped[0]
    messages: list[str] = []
    with pytest.raises(ValueError, match="no usable session.*telemetry-only"):
        personalize(
            "authors-a", tmp_path, tmp_path / "models", PersonalizeConfig(), log=messages.append
        )
    assert any("telemetry only" in m for m in messages)


def test_sample_with_a_track_and_an_image_folder_lacking_the_images(tmp_path):
    images = tmp_path / "imgs"
    images.mkdir()
    r = import_oscar(SAMPLE, tmp_path / "s", "authors-a", images_dir=images, track="ndst-train")
    assert r.telemetry_only and r.images_found == 0
    assert any("1 of 1 image name(s) not in" in n for n in r.notes)
    s = Session.open(r.path)
    assert s.meta.track == "ndst-train"
    station = s.column("station_m")
    # Along +x from the start of the track: the last stretch is 1.4 km on.
    assert np.isfinite(station).all() and station[-1] == pytest.approx(1447.35, abs=0.1)
    assert np.isfinite(s.column("lateral_offset_m")).all()


def test_round_trip_through_the_authors_format(recorded, tmp_path, capsys):
    original = Session.open(recorded)
    out = tmp_path / "oscar"
    code, stdout, err = run(
        capsys,
        "export",
        str(recorded),
        "--format",
        "oscar",
        "--out",
        str(out),
        "--start-epoch",
        "1728379427.22",
    )
    assert code == 0, err
    csv_path = Path(stdout.strip().splitlines()[-1])
    assert csv_path == out / f"{original.meta.session_id}.csv"
    rows = list(csv.reader(csv_path.open()))
    assert len(rows) == len(original) == 60
    assert {len(r) for r in rows} == {len(OSCAR_COLUMNS)}
    assert rows[0][0] == "000000.jpg" and rows[0][4] == "1728379427.22"  # no header
    assert all((out / r[0]).is_file() for r in rows)
    table = read_oscar_csv(csv_path)
    np.testing.assert_array_equal(table.column("vel_z"), 0.0)
    np.testing.assert_array_equal(table.column("accel_y"), original.column("yaw_rate_rps"))

    code, stdout, err = run(
        capsys,
        "import",
        "--format",
        "oscar",
        str(csv_path),
        "--images",
        str(out),
        "--driver",
        "back",
        "--track",
        "circuit-train",
        "--sessions-dir",
        str(tmp_path / "sessions"),
    )
    assert code == 0, err
    back = Session.open(stdout.strip().splitlines()[-1])
    assert len(back) == 60 and not back.meta.telemetry_only and back.has_images()
    assert back.meta.control_hz == pytest.approx(20.0, rel=1e-6)

    def same(name: str, **tol: float) -> None:
        np.testing.assert_allclose(back.column(name), original.column(name), **tol, err_msg=name)

    # Stored exactly (the CSV holds shortest round-trip reprs).
    for name in ("steering", "throttle", "brake", "speed_mps", "x_m", "y_m", "target_speed_mps"):
        same(name, rtol=0, atol=0)
    same("yaw_rate_rps", rtol=0, atol=0)  # through accel_y
    same("ax_mps2", rtol=0, atol=0)  # through accel_x
    same("t_s", rtol=0, atol=1e-5)  # through an epoch of 1.7e9 s
    same("station_m", rtol=0, atol=2e-3)  # re-projected onto the track
    same("lateral_offset_m", rtol=0, atol=2e-3)
    # The format has no heading: it comes back as the course (heading + sideslip), with the
    # body-frame velocity all along it.
    vx, vy = original.column("vx_mps"), original.column("vy_mps")
    course = original.column("yaw_rad") + np.arctan2(vy, vx)
    # (Sessions store 6 significant digits, hence the tolerances.)
    yaw_error = np.angle(np.exp(1j * (back.column("yaw_rad") - course)))
    np.testing.assert_allclose(yaw_error, 0, atol=1e-5)
    np.testing.assert_allclose(back.column("vx_mps"), np.hypot(vx, vy), rtol=1e-5)
    np.testing.assert_allclose(back.column("vy_mps"), 0, atol=1e-4)
    assert np.abs(original.column("vy_mps")).max() > 0.01  # so there was sideslip to lose
    # ay comes back as speed x yaw rate, close to the real one in a steady curve.
    np.testing.assert_allclose(
        back.column("ay_mps2"),
        original.column("speed_mps") * original.column("yaw_rate_rps"),
        rtol=1e-5,
        atol=1e-6,
    )
    assert np.abs(back.column("ay_mps2") - original.column("ay_mps2"))[20:].max() < 0.5
    # Frames: the same pictures, re-encoded once.
    for i in (0, 59):
        a, b = original.image(i).astype(int), back.image(i).astype(int)
        assert a.shape == b.shape and np.abs(a - b).mean() < 2.0


def test_export_refuses_to_overwrite_and_takes_one_session(recorded, tmp_path, capsys):
    export_oscar(recorded, tmp_path)
    code, _, err = run(capsys, "export", str(recorded), "--format", "oscar", "--out", str(tmp_path))
    assert code == 2 and "already exists" in err
    code, _, err = run(
        capsys, "export", str(recorded), str(recorded), "--format", "oscar", "--out", str(tmp_path)
    )
    assert code == 2 and "one session" in err


@pytest.fixture
def small_csv(tmp_path: Path) -> Path:
    lines = []
    for i in range(20):
        t = 1000.0 + i / 15
        lines.append(f"img{i % 3}.jpg,0.01,{0.5 + i * 0.05},0,{t},5,5,0,0,0,0,{5 * i / 15},0,0,10")
    p = tmp_path / "run.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_truncated_csv_is_a_clear_error_unless_allowed(small_csv, tmp_path, capsys):
    small_csv.write_text(small_csv.read_text()[:-30])  # an interrupted copy
    argv = ["import", "--format", "oscar", str(small_csv), "--driver", "d"]
    code, _, err = run(capsys, *argv, "--sessions-dir", str(tmp_path / "s"))
    assert code == 2
    assert "line 20:" in err and "truncated" in err and "--allow-truncated" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s" / "d").exists() or not any((tmp_path / "s" / "d").iterdir())
    code, out, err = run(capsys, *argv, "--allow-truncated", "--sessions-dir", str(tmp_path / "s"))
    assert code == 0, err
    assert "imported 19 rows" in out and "dropped the truncated last line 20" in out
    # throttle 0.5 + 0.05 i exceeds 1 from row 11 on: 8 of the 19 rows are clipped.
    assert "clipped 8 row(s)" in out


def test_missing_image_folder_and_unknown_formats_are_clear_errors(small_csv, tmp_path, capsys):
    base = ["--driver", "d", "--sessions-dir", str(tmp_path / "s")]
    code, _, err = run(
        capsys,
        "import",
        "--format",
        "oscar",
        str(small_csv),
        "--images",
        str(tmp_path / "no"),
        *base,
    )
    assert code == 2 and "image folder" in err and "does not exist" in err
    code, _, err = run(capsys, "import", "--format", "rosbag", str(small_csv), *base)
    assert code == 2 and "unknown import format 'rosbag': use oscar" in err
    code, _, err = run(capsys, "import", "--format", "oscar", str(tmp_path / "none.csv"), *base)
    assert code == 2 and "no such file" in err
    code, _, err = run(capsys, "export", str(small_csv), "--format", "mcap", "--out", str(tmp_path))
    assert code == 2 and "unknown export format 'mcap': use oscar or lerobot" in err


def test_bad_cells_name_the_line_and_column(small_csv, tmp_path):
    lines = small_csv.read_text().splitlines()
    bad = lines[4].split(",")
    bad[5] = "fast"
    lines[4] = ",".join(bad)
    small_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"line 5: column vel: 'fast' is not a number"):
        read_oscar_csv(small_csv)
    lines[4] = "img.jpg,0,0"
    small_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"line 5: 3 fields, expected 15"):
        read_oscar_csv(small_csv)


def test_time_going_back_and_an_empty_file_are_errors(small_csv, tmp_path):
    lines = small_csv.read_text().splitlines()
    lines[3], lines[4] = lines[4], lines[3]
    small_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="line 5: linux_time goes back"):
        read_oscar_csv(small_csv)
    empty = tmp_path / "empty.csv"
    empty.write_text("\n")
    with pytest.raises(ValueError, match="no data rows"):
        read_oscar_csv(empty)


def test_header_repeated_and_partly_missing_images(small_csv, tmp_path):
    import cv2

    small_csv.write_text(",".join(OSCAR_COLUMNS) + "\n" + small_csv.read_text())
    images = tmp_path / "imgs"
    images.mkdir()
    for k in (0, 1):  # img2.jpg is missing
        cv2.imwrite(str(images / f"img{k}.jpg"), np.full((160, 320, 3), 40 * (k + 1), np.uint8))
    r = import_oscar(small_csv, tmp_path / "s", "d", images_dir=images)
    assert r.rows == 20 and r.images_found == 14 and not r.telemetry_only
    assert any("header" in n for n in r.notes)
    s = Session.open(r.path)
    assert (s.column("image") != "").sum() == 14 and s.has_images()
    assert s.image(0).mean() == pytest.approx(40, abs=2) and s.image(1).mean() == pytest.approx(
        80, abs=2
    )
    assert s.image_path(2) is None
