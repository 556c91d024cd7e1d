"""What `ndst-app record` and `drive` say on stderr when a drive ends: why it ended early."""

from __future__ import annotations

from pathlib import Path

from ndst_app.cli_drive import _DriveBar
from ndst_app.recording import DriveSummary


def summary(status: str, off_road: int = 0) -> DriveSummary:
    return DriveSummary(Path("s"), 5394, 269.7, 2555.5, 0, off_road, status)


def test_a_drive_that_ran_out_of_track_says_so(capsys):
    _DriveBar("record x").close(summary("end_of_track"))
    err = capsys.readouterr().err
    assert "the track ended after 2556 m and 269.7 s, before the asked limit" in err


def test_a_drive_that_reached_its_limit_adds_no_note(capsys):
    _DriveBar("record x").close(summary("limit"))
    assert capsys.readouterr().err == ""


def test_an_off_road_drive_still_warns(capsys):
    _DriveBar("drive x").close(summary("limit", off_road=2))
    assert "left the road 2 time(s)" in capsys.readouterr().err
