"""`reproduce` and `compare` end to end on a tiny budget, with a small untrained BDM.

The numbers mean nothing here; what is checked is that every stage runs, every file the
report promises exists, results.json holds only finite numbers or null, and every figure is
a non-empty PNG of the size the report states.
"""

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import untrained_baseline

from ndst_app.cli import _dirs
from ndst_app.cli_reproduce import add_parsers
from ndst_app.reproduce import TINY, ExperimentConfig, compare_drives, compare_metrics, reproduce
from ndst_app.reproduce.drives import FromZero, StallStop
from ndst_app.reproduce.table import Column, Row, build_table, table_markdown

pytestmark = pytest.mark.slow  # runs the reproduce pipeline end to end

# TINY, with drives short enough for a loaded test machine (the untrained BDM stalls).
TEST_BUDGET = replace(
    TINY, ndst_test_distance_m=60.0, straight_distance_m=40.0, stall_s=4.0, time_slack_s=0.0
)


def _tree(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("reproduce")
    models = root / "models"
    untrained_baseline(models)
    before = _tree(models)
    out = root / "report"
    cfg = ExperimentConfig(
        out_dir=out,
        budget=TEST_BUDGET,
        models_dir=models,
        sessions_dir=root / "no-sessions",
        jobs=1,
        threads=1,
    )
    messages: list[str] = []
    results = reproduce(cfg, messages.append, "test")
    return {
        "root": root,
        "out": out,
        "models": models,
        "before": before,
        "results": results,
        "messages": messages,
    }


def _finite_or_null(x, where="results"):
    if isinstance(x, dict):
        for k, v in x.items():
            _finite_or_null(v, f"{where}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            _finite_or_null(v, f"{where}[{i}]")
    elif isinstance(x, float):
        assert math.isfinite(x), where


def _check_figures(out: Path, figures: list[dict]) -> None:
    assert figures
    for fig in figures:
        path = out / "figures" / fig["file"]
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
        img = cv2.imread(str(path))
        assert img is not None, path
        assert img.shape[:2] == (fig["height_px"], fig["width_px"]), path
        assert float(np.std(img)) > 1.0, f"{path} is blank"


def test_every_file_of_the_report_exists(run):
    out = run["out"]
    for name in ("report.html", "table.md", "results.json", "reproduce.log"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    files = {f["file"] for f in results["figures"]}
    assert files == {
        "gg_training.png",
        "gg_test.png",
        "straight_speed.png",
        "curve_exits.png",
        "ndst_test_speed.png",
        "track_training.png",
        "track_test.png",
        "training_curves.png",
    }
    _check_figures(out, results["figures"])
    # Every drive of the test is a session with its metrics, inside the report folder.
    for name, by_test in results["drives"].items():
        assert set(by_test) == {"ndst_test", "straight"}, name
        for d in by_test.values():
            assert (out / d["session"] / "metrics.json").is_file()
    for slot in ("PB1", "PB2"):
        assert (out / results["training"][slot]["model_dir"] / "model.pt").is_file()
        assert results["training"][slot]["history"]


def test_results_hold_finite_numbers_or_null(run):
    text = (run["out"] / "results.json").read_text()

    def no_constant(name):
        raise AssertionError(f"results.json holds {name}")

    results = json.loads(text, parse_constant=no_constant)
    _finite_or_null(results)
    table = results["table"]
    names = [c["name"] for c in table["columns"]]
    assert names == ["A (source)", "BDM + PB1", "B (source)", "BDM + PB2", "BDM"]
    for col in table["columns"]:
        for row in table["rows"]:
            v = col["values"][row["id"]]
            assert v is None or (isinstance(v, int | float) and math.isfinite(v))
    # The counts are always known; a distance may be null (never reached), never a sentinel.
    for col in table["columns"]:
        assert col["values"]["*:off_road_events"] is not None
        assert col["values"]["straight:distance_m"] is not None
    assert results["budget"]["name"] == "tiny" and "Tiny run" in results["banner"]
    assert results["timings_s"]["total"] > 0
    assert {"record", "train", "test", "figures"} <= set(results["timings_s"])


def test_report_opens_from_disk_and_says_what_ran(run):
    html = (run["out"] / "report.html").read_text()
    assert html.count('src="data:image/png;base64,') == len(run["results"]["figures"])
    assert "http://" not in html and "https://" not in html and "<script" not in html
    for text in ("Style fidelity", "Beside the paper", "2250", "Duration:", "circuit-train"):
        assert text in html, text
    md = (run["out"] / "table.md").read_text()
    assert "| metric |" in md and "paper A / PB1" in md


def test_nothing_is_written_outside_the_report_folder(run):
    assert _tree(run["models"]) == run["before"]
    assert not (run["root"] / "no-sessions").exists()
    assert (run["out"] / "models" / "baseline" / "model.pt").is_file()


def test_a_rerun_reuses_what_is_complete(run):
    cfg = ExperimentConfig(
        out_dir=run["out"], budget=TEST_BUDGET, models_dir=run["models"], jobs=1, threads=1
    )
    results = reproduce(cfg, lambda m: None, "test again")
    assert results["timings_s"]["record"] < 5 and results["timings_s"]["test"] < 5
    assert results["training"]["PB1"]["model_dir"] == run["results"]["training"]["PB1"]["model_dir"]


def test_compare_writes_the_same_kind_of_report(run, tmp_path):
    drives = run["results"]["drives"]
    ref = run["out"] / drives["A (source)"]["ndst_test"]["session"]
    other = [run["out"] / drives[n]["ndst_test"]["session"] for n in ("BDM + PB1", "BDM")]
    results = compare_drives(other, tmp_path / "cmp", reference=ref)
    out = tmp_path / "cmp"
    for name in ("report.html", "table.md", "results.json"):
        assert (out / name).is_file()
    _check_figures(out, results["figures"])
    saved = json.loads((out / "results.json").read_text())
    _finite_or_null(saved)
    cols = saved["table"]["columns"]
    assert cols[0]["name"] == saved["reference"] and not cols[0]["references"]
    assert all(c["references"] == [saved["reference"]] for c in cols[1:])


def test_cli_parsers(run, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="ndst-app")
    sub = parser.add_subparsers(dest="command")
    add_parsers(sub, _dirs)
    for cmd in ("reproduce", "compare"):
        with pytest.raises(SystemExit):
            parser.parse_args([cmd, "--help"])
        assert "--out" in capsys.readouterr().out
    args = parser.parse_args(["reproduce", "--out", "x", "--quick", "--driver", "alice"])
    assert args.quick and args.driver == "alice" and args.jobs == 2
    with pytest.raises(SystemExit):
        parser.parse_args(["reproduce", "--out", "x", "--quick", "--tiny"])
    drives = run["results"]["drives"]
    a = str(run["out"] / drives["A (source)"]["straight"]["session"])
    b = str(run["out"] / drives["BDM"]["straight"]["session"])
    args = parser.parse_args(["compare", a, b, "--reference", a, "--out", str(tmp_path / "c")])
    assert args.func(args) == 0
    assert capsys.readouterr().out.strip().endswith("report.html")


# ----------------------------------------------------------------------------- units


def test_table_errors_floors_and_markdown():
    rows = [Row("x_m", "x | y", "m"), Row("n", "count", "", style=False)]
    cols = [
        Column("ref", {"": {"x_m": 200.0, "n": 1}}),
        Column("a", {"": {"x_m": 150.0, "n": 2}}, references=("ref",)),
        Column("tiny-ref", {"": {"x_m": 1e-30}}),
        Column("b", {"": {"x_m": 5.0}}, references=("tiny-ref",)),
    ]
    t = build_table(rows, cols)
    a = t["columns"][1]
    assert a["rel_errors"]["ref"]["x_m"] == pytest.approx(0.25)
    assert a["mean_rel_error"]["ref"] == pytest.approx(0.25)
    # A reference of about 0 gives no error at all rather than a huge one.
    assert t["columns"][3]["rel_errors"]["tiny-ref"]["x_m"] is None
    md = table_markdown(t)
    assert "x \\| y" in md and "150 (25%)" in md
    never = compare_metrics({"you": {"gg_area": 2.0}, "pb": {"gg_area": None}}, reference="you")
    assert never["columns"][1]["values"]["gg_area"] is None
    assert never["columns"][1]["mean_rel_error"]["you"] is None


class _Obs:
    def __init__(self, t, v, target=30.0):
        self.t_s, self.speed_mps, self.target_speed_mps = t, v, target


class _Rule:
    def done(self, world, obs):
        return False

    def fraction(self, world, obs):
        return 0.0


def test_stall_stop_and_the_zero_progress_workaround():
    stop = StallStop(_Rule(), stall_s=3.0)
    assert not stop.done(None, _Obs(0.0, 0.0))
    assert not stop.done(None, _Obs(2.9, 0.0))
    assert stop.done(None, _Obs(3.0, 0.0)) and stop.stalled
    moving = StallStop(_Rule(), stall_s=3.0)
    assert not moving.done(None, _Obs(5.0, 10.0)) and not moving.done(None, _Obs(7.0, 0.0))
    # Standing at a zero target is a stop, not a stall.
    parked = StallStop(_Rule(), stall_s=3.0)
    assert not parked.done(None, _Obs(10.0, 0.0, target=0.0))

    from ndst_app.sim.targets import RandomZones

    profile = FromZero(RandomZones(seed=7))
    profile.reset()
    # The world can start a car at progress -0.0005 m; the first zone must still open.
    assert profile.target(-0.0005, 0.0, 0.0, 0.0) > 0


def test_a_person_takes_b_s_place(tmp_path):
    from ndst_app.cli import main
    from ndst_app.data.session import SessionError
    from ndst_app.reproduce.experiment import Experiment

    sessions = tmp_path / "sessions"
    for track in ("circuit-train", "ndst-test"):
        code = main(
            [
                "record",
                "--driver",
                "alice",
                "--track",
                track,
                "--autodrive",
                "style-b",
                "--duration",
                "1",
                "--sessions-dir",
                str(sessions),
            ]
        )
        assert code == 0
    cfg = ExperimentConfig(
        out_dir=tmp_path / "out", budget=TEST_BUDGET, sessions_dir=sessions, driver="alice"
    )
    exp = Experiment(cfg, lambda m: None)
    train, refs = exp.person_sessions()
    assert [s.meta.track for s in train] == ["circuit-train"]  # never a test track
    assert set(refs) == {"ndst-test"}
    assert {t.label for t in exp.record_tasks()} == {"style-a"}
    fake = {"driver": "alice", "model_id": "m1"}
    tasks = exp.test_tasks({"PB1": fake | {"driver": "style-a"}, "PB2": fake}, "0" * 64)
    assert "B-source" not in {t.label for t in tasks}
    assert "personal:alice/m1" in {t.policy for t in tasks}
    nobody = Experiment(replace(cfg, driver="bob"), lambda m: None)
    with pytest.raises(SessionError, match="no usable session"):
        nobody.person_sessions()
