"""The command line: one subcommand per step, clear one-line errors."""

import json

import pytest

from ndst_app.cli import main
from ndst_app.data.session import Session


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_record_writes_a_complete_session(tmp_path, capsys):
    code, out, err = run(
        capsys,
        "record",
        "--driver",
        "demo",
        "--track",
        "circuit-train",
        "--autodrive",
        "style-b:accel=1.4",
        "--duration",
        "3",
        "--sessions-dir",
        str(tmp_path),
        "--seed",
        "2",
    )
    assert code == 0, err
    folder = out.strip().splitlines()[-1]
    s = Session.open(folder)
    assert s.meta.complete and len(s) == 60 and s.meta.source == "scripted"
    assert s.meta.driver == "demo" and s.meta.extra["autodrive"] == "style-b:accel=1.4"
    assert s.image(59).shape == (160, 320, 3)
    speed = s.column("speed_mps")
    assert speed[-1] > speed[0]  # it drove off
    code, out, _ = run(capsys, "sessions", "--json", "--sessions-dir", str(tmp_path))
    rows = json.loads(out)
    assert rows[0]["frames"] == 60 and rows[0]["complete"] is True


def test_record_target_profile_and_distance(tmp_path, capsys):
    code, out, err = run(
        capsys,
        "record",
        "--driver",
        "z",
        "--track",
        "straight-10km",
        "--autodrive",
        "standard",
        "--distance",
        "30",
        "--target-profile",
        "random:3",
        "--start-station",
        "5",
        "--sessions-dir",
        str(tmp_path),
    )
    assert code == 0, err
    s = Session.open(out.strip().splitlines()[-1])
    assert s.column("station_m")[-1] >= 30 and s.meta.extra["target_profile"] == "random:3"


def test_record_and_drive_a_keyboard_persona(tmp_path, capsys):
    code, out, err = run(
        capsys,
        "record",
        "--driver",
        "kay",
        "--track",
        "circuit-train",
        "--autodrive",
        "persona:calm:throttle_duty=0.6",
        "--duration",
        "3",
        "--sessions-dir",
        str(tmp_path),
    )
    assert code == 0, err
    s = Session.open(out.strip().splitlines()[-1])
    assert s.meta.complete and len(s) == 60 and s.meta.source == "scripted"
    model = s.meta.extra["driver_model"]
    assert model["kind"] == "persona" and model["persona"]["throttle_duty"] == 0.6
    assert s.column("speed_mps")[-1] > 0.5  # it pressed W
    code, out, err = run(
        capsys,
        "drive",
        "--track",
        "circuit-test",
        "--policy",
        "scripted:persona:sporty",
        "--duration",
        "2",
        "--out",
        str(tmp_path / "drive"),
    )
    assert code == 0, err
    s = Session.open(out.strip().splitlines()[-1])
    assert s.path.parent.name == "scripted-persona-sporty" and len(s) == 40
    assert s.meta.extra["driver_model"]["persona"]["name"] == "sporty"


@pytest.mark.slow
def test_record_a_guided_take_names_its_seed_and_the_better_track(tmp_path, capsys):
    args = ["record", "--driver", "g", "--track", "circuit-train", "--autodrive", "style-b"]
    args += ["--duration", "20", "--target-profile", "guided", "--sessions-dir", str(tmp_path)]
    code, out, err = run(capsys, *args)
    assert code == 0, err
    s = Session.open(out.strip().splitlines()[-1])
    assert s.meta.extra["target_profile"] == "guided:0"
    # circuit-train's straights are too short for a gentle driver's top speed band.
    assert "ndst-train" in err and "gentle" in err
    code, _, err = run(capsys, *args[:-4], "--target-profile", "guided:x", *args[-2:])
    assert code != 0 and "seed must be an integer" in err


def test_tracks_listing(capsys):
    code, out, _ = run(capsys, "tracks", "--json")
    rows = {r["name"]: r for r in json.loads(out)}
    assert code == 0
    assert rows["ndst-train"]["length_m"] == pytest.approx(14909, abs=1)
    assert rows["ndst-test"]["curves"] == 8
    assert rows["straight-10km"]["closed"] is False
    code, out, _ = run(capsys, "tracks")
    assert "circuit-test" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--driver", "../evil", "--track", "circuit-train"], "driver name"),
        (["--driver", "", "--track", "circuit-train"], "driver name"),
        (["--driver", "a", "--track", "nowhere"], "unknown track"),
        (["--driver", "a", "--track", "/tmp/does-not-exist.json"], "not found"),
        (["--driver", "a", "--track", "straight-10km", "--laps", "1"], "open"),
        (["--driver", "a", "--track", "circuit-train", "--autodrive", "fast"], "preset"),
        (["--driver", "a", "--track", "circuit-train", "--autodrive", "persona:x"], "persona"),
        (
            ["--driver", "a", "--track", "circuit-train", "--autodrive", "persona:calm:w=1"],
            "bad persona parameter 'w=1'",
        ),
        (["--driver", "a", "--track", "circuit-train", "--target-profile", "wavy"], "profile"),
    ],
)
def test_record_errors_are_one_clear_line(tmp_path, capsys, argv, message):
    argv = ["record", *argv, "--sessions-dir", str(tmp_path)]
    if "--autodrive" not in argv:
        argv += ["--autodrive", "standard"]
    if "--laps" not in argv:
        argv += ["--duration", "1"]
    code, out, err = run(capsys, *argv)
    assert code == 2
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and message in lines[0], err
    assert not list(tmp_path.rglob("meta.json"))  # nothing half-written


def test_usage_errors_exit_nonzero(capsys):
    with pytest.raises(SystemExit) as e:
        main(["record", "--driver", "a"])
    assert e.value.code != 0


def test_every_subcommand_has_help(capsys):
    from ndst_app.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in sub.choices:
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        assert e.value.code == 0
        assert "usage" in capsys.readouterr().out


@pytest.mark.slow
def test_killed_recording_keeps_all_but_the_last_second(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ndst_app.cli",
            "record",
            "--driver",
            "crash",
            "--track",
            "circuit-train",
            "--autodrive",
            "standard",
            "--duration",
            "600",
            "--sessions-dir",
            str(tmp_path),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        csv = None
        rows_seen = 0
        while time.monotonic() < deadline:
            found = list(tmp_path.glob("crash/*/telemetry.csv"))
            if found:
                csv = found[0]
                rows_seen = max(0, csv.read_bytes().count(b"\n") - 1)
                if rows_seen > 100:
                    break
            time.sleep(0.2)
        assert csv is not None and rows_seen > 100, "the recorder did not start"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    s = Session.open(csv.parent)
    assert not s.meta.complete
    # Rows on disk when it died, less at most one second (20 rows) not yet synced.
    assert len(s) >= rows_seen - 20
    assert s.image(len(s) - 1).shape == (160, 320, 3)
