"""Finite budgets (issue 17): durations, distances and tracks have documented limits, a car
that makes no progress ends its drive with that status, and no progress bar says "eta nan"."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ndst_app.cli import main
from ndst_app.config import WorldConfig
from ndst_app.limits import MAX_DISTANCE_M, MAX_DURATION_S, MAX_LAPS
from ndst_app.progress import ProgressBar
from ndst_app.recording import StopRule, run_drive
from ndst_app.sim.track import MAX_PIECES, MAX_TRACK_FILE_BYTES, TrackError, load_track
from ndst_app.sim.world import World
from ndst_app.types import Control, Observation

REPO = Path(__file__).resolve().parents[1]
RECORD = ["record", "--driver", "a", "--track", "circuit-test", "--autodrive", "standard"]


def parse_error(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "".join(lines)
    return lines[-1]


@pytest.mark.parametrize(
    ("option", "value", "says"),
    [
        ("--duration", "inf", "must be a finite number, got inf"),
        ("--duration", "nan", "must be a finite number, got nan"),
        ("--duration", "1e9", f"must be at most {MAX_DURATION_S:g} s"),
        ("--distance", "1e308", f"must be at most {MAX_DISTANCE_M:g} m"),
        ("--laps", "1" + "0" * 30, f"must be at most {MAX_LAPS}"),
        ("--duration", "-3", "must be > 0"),
    ],
)
@pytest.mark.parametrize("command", ["record", "drive"])
def test_drive_budgets_are_refused_while_parsing(tmp_path, capsys, command, option, value, says):
    if command == "record":
        argv = [*RECORD, "--sessions-dir", str(tmp_path)]
    else:
        argv = ["drive", "--track", "circuit-test", "--policy", "baseline", "--out", str(tmp_path)]
    line = parse_error(capsys, [*argv, f"{option}={value}"])
    assert f"argument {option}: {says}" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "option", ["--start-speed", "--start-station", "--noise", "--target-speed"]
)
def test_drive_refuses_non_finite_numbers(tmp_path, capsys, option):
    argv = ["drive", "--track", "circuit-test", "--policy", "baseline", "--out", str(tmp_path)]
    line = parse_error(capsys, [*argv, "--duration", "1", f"{option}=nan"])
    assert line.endswith(f"argument {option}: must be a finite number, got nan")


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"duration_s": float("inf")}, "duration must be a finite number"),
        ({"distance_m": 1e308}, "distance must be at most"),
        ({"laps": MAX_LAPS + 1}, "laps must be at most"),
        ({"duration_s": 10.0, "no_progress_s": float("nan")}, "no-progress time must be"),
    ],
)
def test_the_stop_rule_is_the_boundary_for_every_caller(kwargs, says):
    with pytest.raises(ValueError, match=says):
        StopRule(**kwargs)


def write_track(path: Path, pieces: int) -> Path:
    d = {"name": "many", "road_width_m": 8.0, "lane_offset_m": -2.0, "closed": False}
    d["pieces"] = [{"type": "straight", "length_m": 1.0}] * pieces
    path.write_text(json.dumps(d))
    return path


def test_a_track_of_too_many_pieces_is_refused_at_load(tmp_path):
    path = write_track(tmp_path / "many.json", MAX_PIECES + 1)
    with pytest.raises(TrackError, match=f"more than the limit of {MAX_PIECES}") as e:
        load_track(path)
    assert str(e.value).startswith(f"{path}: field 'pieces'")
    assert len(load_track(write_track(tmp_path / "ok.json", MAX_PIECES)).pieces) == MAX_PIECES


def test_a_track_file_beyond_the_size_limit_is_refused_before_parsing(tmp_path, capsys):
    path = tmp_path / "huge.json"
    with path.open("wb") as f:
        f.truncate(MAX_TRACK_FILE_BYTES + 1)  # sparse: a million one-metre pieces' size
    with pytest.raises(TrackError, match="more than the limit") as e:
        load_track(path)
    assert str(path) in str(e.value)
    code = main([*RECORD[:3], "--track", str(path), *RECORD[5:], "--duration", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(path) in err[0]


def test_a_track_longer_than_the_limit_is_refused(tmp_path):
    d = {"name": "long", "road_width_m": 8.0, "lane_offset_m": -2.0, "closed": False}
    d["pieces"] = [{"type": "straight", "length_m": 600_000.0}] * 2
    (tmp_path / "long.json").write_text(json.dumps(d))
    with pytest.raises(TrackError, match=r"pieces\[1\]: the track grows longer than the limit"):
        load_track(tmp_path / "long.json")


def test_projection_on_a_track_of_many_pieces_looks_near_the_hint_only(tmp_path):
    track = load_track(write_track(tmp_path / "many.json", MAX_PIECES))
    x, y, _ = track.pose_at(5000.3, 1.0)
    near = track._pieces_near(5000.3, 150.0)
    assert len(near) <= 302 and near[0] >= 4849
    station, offset = track.project(x, y, hint_station_m=5000.0)
    assert station[0] == pytest.approx(5000.3) and offset[0] == pytest.approx(1.0)
    # The same answer as the search over every piece, with the hint's window applied.
    everything = np.arange(len(track.pieces))
    px, py = np.atleast_2d(x).T, np.atleast_2d(y).T
    for hint in (100.0, 4900.0, 9990.0):
        got = track.project(x, y, hint_station_m=hint)
        ref = track._project_on(everything, px, py, hint, 150.0, every_piece=True)
        assert got[0][0] == ref[0][0] and got[1][0] == ref[1][0]


def test_windowed_projection_matches_the_search_over_every_piece_on_a_closed_track():
    track = load_track("circuit-test")
    everything = np.arange(len(track.pieces))
    for s in (0.5, 100.0, track.length_m - 3.0, 1400.0):
        x, y, _ = track.pose_at(s, -2.0)
        px, py = np.atleast_2d(x).T, np.atleast_2d(y).T
        for hint in (s, s + 90.0, s - 140.0, s + track.length_m / 2):
            hint %= track.length_m
            got = track.project(x, y, hint_station_m=hint)
            ref = track._project_on(everything, px, py, hint, 150.0, every_piece=True)
            assert got[0][0] == ref[0][0] and got[1][0] == ref[1][0]
        assert track.project(x, y, hint_station_m=s)[0][0] == pytest.approx(s % track.length_m)


class Brakes:
    """A driver that never launches."""

    def reset(self) -> None:
        pass

    def act(self, obs: Observation) -> Control:
        return Control(0.0, 0.0, 1.0)


def test_a_car_that_makes_no_progress_ends_the_drive_with_that_status():
    with World(load_track("circuit-test"), WorldConfig(render=False)) as world:
        stop = StopRule(distance_m=4000.0, no_progress_s=5.0)
        summary = run_drive(world, Brakes(), stop)
    assert summary.status == "no_progress"
    assert summary.duration_s == pytest.approx(5.0) and summary.distance_m < 0.5


def test_a_drive_that_reaches_its_limit_says_so():
    with World(load_track("circuit-test"), WorldConfig(render=False)) as world:
        summary = run_drive(world, Brakes(), StopRule(duration_s=2.0))
    assert summary.status == "limit" and summary.duration_s == pytest.approx(2.0)


def test_the_drive_workflow_writes_the_status_into_its_metrics(tmp_path):
    from ndst_app.workflows.drive import DriveConfig, drive

    cfg = DriveConfig(
        track="circuit-test",
        policy="scripted:standard",
        out_dir=tmp_path,
        distance_m=4000.0,
        target_speed_mps=0.0,
        no_progress_s=1.0,
    )
    result = drive(cfg)
    assert result.metrics["status"] == "no_progress"
    assert json.loads((result.path / "metrics.json").read_text())["status"] == "no_progress"


@pytest.mark.slow  # 60 s of simulated, rendered driving in a spawned process
def test_drive_of_a_car_that_stands_still_ends_after_60_s(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ndst_app.cli", "drive", "--track", "circuit-test"]
        + ["--policy", "scripted:standard", "--target-speed", "0", "--distance", "4000"]
        + ["--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr
    assert "status no_progress" in proc.stderr and "Traceback" not in proc.stderr
    metrics = json.loads((Path(proc.stdout.strip().splitlines()[-1]) / "metrics.json").read_text())
    assert metrics["status"] == "no_progress" and metrics["duration_s"] == pytest.approx(60, abs=1)


def test_no_progress_bar_prints_eta_nan():
    stream = io.StringIO()
    bar = ProgressBar(100, label="x", unit="%", stream=stream)
    bar.update(0.0)
    bar.update(float("nan"))
    bar.close()
    text = stream.getvalue()
    assert "nan" not in text and "eta    ?s" in text
    with pytest.raises(ValueError, match="finite total"):
        ProgressBar(float("inf"))


def test_a_car_creeping_in_stops_and_starts_makes_no_progress():
    # 0.3 m every 4 s (a PB that brakes to a stand each time the launch rule lets go) is
    # 4.5 m a minute: going nowhere, and the drive ends.
    from ndst_app.recording import ProgressWatch

    watch = ProgressWatch(60.0)
    stalled_at = None
    for step in range(2 * 60 * 20):
        t = step * 0.05
        obs = SimpleNamespace(t_s=t, progress_m=0.3 * (step // 80))
        if watch.stalled(obs):
            stalled_at = t
            break
    assert stalled_at == pytest.approx(60.0, abs=0.1)
    # Driving on at a walking pace is progress.
    watch = ProgressWatch(60.0)
    assert not any(
        watch.stalled(SimpleNamespace(t_s=s * 0.05, progress_m=s * 0.05 * 1.5))
        for s in range(3 * 60 * 20)
    )
