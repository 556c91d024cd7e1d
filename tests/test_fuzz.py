"""Fuzzing the readers and the CLI with Hypothesis (issue 17): generated track files and session
folders (meta.json, telemetry.csv, frames) go through `load_track`, `Session.open`,
`scan_sessions` and `ndst-app sessions | metrics | tracks`.

Every example must end in exactly one of two outcomes: a correct result, or a clean error
(a TrackError/SessionError naming the file; on the command line exit code 2 and one line on
stderr naming the file). Anything else, a traceback included, fails the test.

Also model cards through `load_pb` and the driver's policy loader, and the authors' CSV
through `ndst-app import`.

The default tier tries a few dozen examples per case class; the `slow` tests try many more.
`python -m pytest -s tests/test_fuzz.py` prints how many examples each class tried and how
they ended (the counts include the examples Hypothesis replays while shrinking a failure).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ndst_app.cli import main
from ndst_app.data.meta import META_KEY_ORDER
from ndst_app.data.session import (
    TELEMETRY_COLUMNS,
    Session,
    SessionError,
    SessionWriter,
    scan_sessions,
)
from ndst_app.sim import track as track_module
from ndst_app.sim.track import TRACKS_DIR, TrackError, load_track

CORRECT, CLEAN = "correct result", "clean error"
COUNTS: dict[str, Counter] = {}
ROW_COLUMNS = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]
ROWS = 24


def tally(case: str, outcome: str) -> None:
    counter = COUNTS.setdefault(case, Counter())
    counter["tried"] += 1
    counter[outcome] += 1


@pytest.fixture(scope="module", autouse=True)
def print_counts() -> Iterator[None]:
    yield
    print(f"\n{'fuzz case class':<44} {'tried':>6} {'clean error':>12} {'correct':>8}")
    for case, c in sorted(COUNTS.items()):
        print(f"{case:<44} {c['tried']:>6} {c[CLEAN]:>12} {c[CORRECT]:>8}")
    # scripts/fuzz_counts.py reads the counts from here (docs/results.md, "Hardening").
    target = os.environ.get("NDST_FUZZ_COUNTS")
    if target:
        Path(target).write_text(json.dumps({k: dict(v) for k, v in COUNTS.items()}, indent=1))


def fuzz_settings(examples: int) -> Callable:
    return settings(
        max_examples=examples,
        deadline=None,
        database=None,  # no .hypothesis folder in the repository
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


FAST, LONG = fuzz_settings(30), fuzz_settings(600)


# -- outcome checks -----------------------------------------------------------------------------
def clean_message(message: str, names: Path) -> None:
    assert "\n" not in message.strip(), message
    assert str(names) in message, f"does not name {names}: {message}"
    assert len(message) < 2000, message[:300]


def run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def cli_outcome(command: str, names: Path, *argv: str) -> str:
    code, out, err = run_cli(command, *argv)
    if code == 0:
        assert out.strip() and "Traceback" not in err
        return CORRECT
    assert code == 2, (code, err)
    line = err.strip()
    assert line.startswith(f"ndst-app {command}: error:"), err
    clean_message(line, names)
    return CLEAN


def track_outcome(path: Path) -> str:
    try:
        t = load_track(path)
    except TrackError as e:
        clean_message(str(e), path)
        return CLEAN
    assert t.pieces and math.isfinite(t.length_m) and t.length_m > 0
    assert all(math.isfinite(p.length_m) and p.length_m > 0 for p in t.pieces)
    json.dumps(t.summary(), allow_nan=False)
    return CORRECT


def session_outcome(sdir: Path) -> str:
    try:
        s = Session.open(sdir)
    except SessionError as e:
        clean_message(str(e), sdir)
        return CLEAN
    m = s.meta
    assert math.isfinite(m.control_hz) and m.control_hz > 0
    assert m.frame_count == len(s) or m.complete
    if m.complete:
        assert m.frame_count == len(s) and not s.bad_frames.size
    assert all(len(s.column(c)) == len(s) for c in s.columns)
    for i in s.bad_frames.tolist():
        with pytest.raises(SessionError):
            s.image_path(i)
    return CORRECT


# -- generated values ---------------------------------------------------------------------------
HOSTILE_NUMBERS = [10**400, -(10**400), 1e308, -1e308, 5e-324, 0, -1, 1e-320, 2**63]
hostile = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.sampled_from(HOSTILE_NUMBERS),
    st.text(max_size=6),
    st.booleans(),
    st.none(),
    st.lists(st.integers(-5, 5), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(-5, 5), max_size=2),
)


# Plausible values too, so that some generated files are valid and must read correctly.
field_values = st.one_of(
    hostile, st.sampled_from(HOSTILE_NUMBERS), st.floats(0.5, 500.0), st.integers(1, 100)
)


def nested(depth: int, opener: str = "[") -> str:
    closer = {"[": "]", "{": "}"}[opener]
    inner = '"a": ' if opener == "{" else ""
    return (opener + inner) * depth + "1" + closer * depth


def _child(node: Any, key: Any) -> Any:
    if isinstance(node, dict):
        return node.get(key)
    if isinstance(node, list) and isinstance(key, int) and -len(node) <= key < len(node):
        return node[key]
    return None


@st.composite
def mutated_json(draw: Any, base: dict[str, Any], paths: list[tuple]) -> str:
    """`base` as JSON text with up to 2 fields replaced (hostile or plausible) or deleted, or a
    wholly hostile text (deep nesting, a truncated file, a bare value)."""
    kind = draw(st.sampled_from(["fields", "fields", "fields", "nesting", "truncated", "bare"]))
    text = json.dumps(base)
    if kind == "nesting":
        opener = draw(st.sampled_from("[{"))
        return nested(draw(st.sampled_from([10, 900, 5_000, 200_000])), opener)
    if kind == "truncated":
        return text[: draw(st.integers(0, len(text) - 1))]
    if kind == "bare":
        return json.dumps(draw(hostile))
    d = json.loads(text)
    for _ in range(draw(st.integers(0, 2))):
        path = draw(st.sampled_from(paths))
        parent = d
        for key in path[:-1]:
            parent = _child(parent, key)
        if not isinstance(parent, dict | list):
            continue
        last = path[-1]
        if isinstance(parent, list) and not (-len(parent) <= last < len(parent)):
            continue
        if draw(st.booleans()) and isinstance(parent, dict):
            parent.pop(last, None)
        else:
            parent[last] = draw(field_values)
    return json.dumps(d)


# -- tracks ---------------------------------------------------------------------------------------
OPEN_TRACK = {
    "name": "fuzz",
    "road_width_m": 8.0,
    "lane_offset_m": -2.0,
    "closed": False,
    "start": {"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0},
    "pieces": [
        {"type": "straight", "length_m": 100.0},
        {"type": "arc", "radius_m": 50.0, "angle_deg": 90.0, "direction": "left"},
        {"type": "straight", "length_m": 50.0},
    ],
    "speed_zones": [{"from_m": 0.0, "target_mps": 10.0}, {"from_m": 120.0, "target_mps": 15.0}],
    "edge_line_inset_m": 1.0,
}
CLOSED_TRACK = json.loads((TRACKS_DIR / "circuit-test.json").read_text())
TRACK_PATHS = [(k,) for k in (*OPEN_TRACK, "unknown") if k != "description"] + [
    ("start", "x_m"),
    ("start", "heading_deg"),
    ("pieces", 0),
    ("pieces", 1, "type"),
    ("pieces", 1, "radius_m"),
    ("pieces", 1, "angle_deg"),
    ("pieces", 1, "direction"),
    ("pieces", 0, "length_m"),
    ("speed_zones", 0),
    ("speed_zones", 1, "from_m"),
    ("speed_zones", 0, "target_mps"),
]
track_texts = st.one_of(
    mutated_json(OPEN_TRACK, TRACK_PATHS), mutated_json(CLOSED_TRACK, TRACK_PATHS)
)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def check_track_text(workdir: Path, text: str) -> None:
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        path = Path(d) / "fuzz.json"
        path.write_text(text)
        tally("track file: load_track", track_outcome(path))
        # `ndst-app tracks` lists the bundled folder: point it at one holding the fuzzed file.
        with mock.patch.object(track_module, "TRACKS_DIR", Path(d)):
            tally("track file: ndst-app tracks", cli_outcome("tracks", path, "--json"))


@FAST
@given(text=track_texts)
def test_fuzzed_track_files(workdir: Path, text: str) -> None:
    check_track_text(workdir, text)


@pytest.mark.slow
@LONG
@given(text=track_texts)
def test_fuzzed_track_files_long(workdir: Path, text: str) -> None:
    check_track_text(workdir, text)


# -- sessions -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A sessions folder with two drivers' sessions: `alice` is damaged per example, `bob`
    must always list normally beside it."""
    root = tmp_path_factory.mktemp("fuzz-template")
    image = np.full((12, 16, 3), 80, np.uint8)
    for driver in ("alice", "bob"):
        w = SessionWriter(root, driver, "circuit-train", "human", 20.0)
        for i in range(ROWS):
            row = {c: 0.0 for c in ROW_COLUMNS}
            row.update(t_s=i / 20, speed_mps=12.0, vx_mps=12.0, x_m=0.6 * i, station_m=0.6 * i)
            row.update(steering=0.01 * i, throttle=0.3, target_speed_mps=12.0)
            w.append(row, image)
        w.close()
    return root


@contextlib.contextmanager
def copied(template: Path, workdir: Path) -> Iterator[tuple[Path, Path, Path]]:
    d = Path(tempfile.mkdtemp(dir=workdir))
    try:
        root = d / "sessions"
        shutil.copytree(template, root)
        (target,) = (root / "alice").iterdir()
        (neighbour,) = (root / "bob").iterdir()
        yield root, target, neighbour
    finally:
        shutil.rmtree(d, ignore_errors=True)


def check_session_everywhere(case: str, root: Path, target: Path, neighbour: Path) -> None:
    """The damaged session through every reader, and its neighbour unharmed."""
    tally(f"{case}: Session.open", session_outcome(target))
    sessions, broken = scan_sessions(root)
    assert neighbour in [s.path for s in sessions]
    assert [s.path for s in sessions].count(target) + [b.path for b in broken].count(target) == 1
    code, out, err = run_cli("sessions", "--json", "--sessions-dir", str(root))
    assert code == 0, err
    listed = {r["path"]: r for r in json.loads(out)}
    assert set(listed) == {str(target), str(neighbour)} and "damaged" not in listed[str(neighbour)]
    for problem in [listed[str(target)].get("damaged"), *listed[str(target)].get("problems", [])]:
        if problem is not None:
            clean_message(problem, target)
    tally(f"{case}: ndst-app sessions", CLEAN if "damaged" in listed[str(target)] else CORRECT)
    tally(f"{case}: ndst-app metrics", cli_outcome("metrics", target, str(target)))


# Every key of the on-disk schema, and one it does not know.
meta_paths: list[tuple] = [(k,) for k in (*META_KEY_ORDER, "unknown")]
meta_paths += [("excluded", 0), ("excluded", 0, "from_s"), ("excluded", 0, "to_s")]


def meta_texts(template: Path) -> st.SearchStrategy[str]:
    (sdir,) = (template / "alice").iterdir()
    base = json.loads((sdir / "meta.json").read_text())
    base["excluded"] = [{"from_s": 0.1, "to_s": 0.2}]
    return mutated_json(base, meta_paths)


def check_meta(template: Path, workdir: Path, text: str) -> None:
    with copied(template, workdir) as (root, target, neighbour):
        (target / "meta.json").write_text(text)
        check_session_everywhere("meta.json", root, target, neighbour)


@FAST
@given(data=st.data())
def test_fuzzed_meta_json(template: Path, workdir: Path, data: st.DataObject) -> None:
    check_meta(template, workdir, data.draw(meta_texts(template)))


@pytest.mark.slow
@LONG
@given(data=st.data())
def test_fuzzed_meta_json_long(template: Path, workdir: Path, data: st.DataObject) -> None:
    check_meta(template, workdir, data.draw(meta_texts(template)))


CELLS = st.one_of(
    st.sampled_from(
        ["nan", "inf", "-inf", "1e308", "-1e308", "1e400", "5e-324", "-3", "50", "", "abc"]
        + ["1" * 400, "0x10", " 1", "frames/../meta.json", "/etc/passwd", "human", "policy"]
    ),
    st.text(max_size=8),
)
telemetry_edit = st.one_of(
    st.tuples(st.just("cell"), st.integers(0, ROWS), st.integers(0, 25), CELLS),
    st.tuples(st.just("drop"), st.integers(1, ROWS)),
    st.tuples(st.just("duplicate"), st.integers(1, ROWS)),
    st.tuples(st.just("swap"), st.integers(1, ROWS), st.integers(1, ROWS)),
    st.tuples(st.just("truncate"), st.integers(0, 4000)),
    st.tuples(st.just("append"), st.binary(max_size=40)),
    st.tuples(st.just("delete frame"), st.integers(0, ROWS - 1)),
    st.tuples(st.just("symlink frame"), st.integers(0, ROWS - 1)),
)


def edit_telemetry(sdir: Path, edits: list[tuple]) -> None:
    csv_path = sdir / "telemetry.csv"
    lines = csv_path.read_bytes().split(b"\n")
    for edit in edits:
        op = edit[0]
        if op == "cell" and edit[1] < len(lines):
            cells = lines[edit[1]].split(b",")
            if edit[2] < len(cells):
                cells[edit[2]] = edit[3].encode("utf-8", "replace")
                lines[edit[1]] = b",".join(cells)
        elif op == "drop" and edit[1] < len(lines):
            del lines[edit[1]]
        elif op == "duplicate" and edit[1] < len(lines):
            lines.insert(edit[1], lines[edit[1]])
        elif op == "swap" and max(edit[1:]) < len(lines):
            a, b = edit[1:]
            lines[a], lines[b] = lines[b], lines[a]
        elif op == "truncate":
            lines = b"\n".join(lines)[: edit[1]].split(b"\n")
        elif op == "append":
            lines[-1] += edit[1]
        elif op in ("delete frame", "symlink frame"):
            frame = sdir / "frames" / f"{edit[1]:06d}.jpg"
            frame.unlink(missing_ok=True)
            if op == "symlink frame":
                frame.symlink_to("/etc/passwd")
    csv_path.write_bytes(b"\n".join(lines))


def check_telemetry(template: Path, workdir: Path, edits: list[tuple]) -> None:
    with copied(template, workdir) as (root, target, neighbour):
        edit_telemetry(target, edits)
        check_session_everywhere("telemetry.csv + frames", root, target, neighbour)


@FAST
@given(edits=st.lists(telemetry_edit, min_size=1, max_size=4))
def test_fuzzed_telemetry_and_frames(template: Path, workdir: Path, edits: list[tuple]) -> None:
    check_telemetry(template, workdir, edits)


@pytest.mark.slow
@LONG
@given(edits=st.lists(telemetry_edit, min_size=1, max_size=6))
def test_fuzzed_telemetry_and_frames_long(
    template: Path, workdir: Path, edits: list[tuple]
) -> None:
    check_telemetry(template, workdir, edits)


# -- model cards ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pb_template(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A models folder with a baseline and one personal model of driver `x`."""
    pytest.importorskip("torch")
    from conftest import untrained_baseline

    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.checkpoint import file_sha256, save_model
    from ndst_app.nn.pb import PB
    from ndst_app.nn.preprocess import ActionScale

    models = tmp_path_factory.mktemp("fuzz-models")
    untrained_baseline(models)
    sha = file_sha256(models / "baseline" / "model.pt")
    folder = models / "personal" / "x" / "20260101-000000-0000"
    card = {"action_scale": ActionScale(), "parent_bdm_sha256": sha}
    save_model(folder, PB(BDM().road_features_size), card)
    return folder, sha


CARD_PATHS = [
    (k,)
    for k in (
        "format_version",
        "architecture",
        "action_scale",
        "training_data",
        "metrics",
        "code_version",
        "weights_sha256",
        "road_features_size",
        "lookahead_size",
        "parent_bdm_sha256",
        "lookahead",
        "envelope",
        "unknown",
    )
] + [("action_scale", "steering"), ("action_scale", "throttle"), ("action_scale", "brake")]


def card_outcome(folder: Path, sha: str) -> str:
    from ndst_app.nn.checkpoint import ModelError, load_pb
    from ndst_app.policies import envelope_of, lookahead_of, parse_policy, personal_dir

    try:
        _, loaded = load_pb(folder, bdm_sha256=sha)
        # What driving reads from the card next: the look-ahead and envelope settings.
        cards = {"pb": loaded, "pb_dir": str(folder)}
        lookahead_of(cards)
        envelope_of(cards)
    except ModelError as e:
        # The card, or the weights it does not describe (model.pt beside it).
        clean_message(str(e), folder)
        return CLEAN
    assert personal_dir(folder.parents[2], parse_policy("personal:x")) == folder
    return CORRECT


def check_card(pb_template: tuple[Path, str], text: str) -> None:
    folder, sha = pb_template
    card = folder / "card.json"
    original = card.read_text()
    try:
        card.write_text(text)
        tally("card.json: load_pb + the driver's settings", card_outcome(folder, sha))
    finally:
        card.write_text(original)


def card_texts(pb_template: tuple[Path, str]) -> st.SearchStrategy[str]:
    folder, _ = pb_template
    return mutated_json(json.loads((folder / "card.json").read_text()), CARD_PATHS)


@FAST
@given(data=st.data())
def test_fuzzed_cards(pb_template: tuple[Path, str], data: st.DataObject) -> None:
    check_card(pb_template, data.draw(card_texts(pb_template)))


@pytest.mark.slow
@LONG
@given(data=st.data())
def test_fuzzed_cards_long(pb_template: tuple[Path, str], data: st.DataObject) -> None:
    check_card(pb_template, data.draw(card_texts(pb_template)))


# -- the authors' CSV (`ndst-app import`) -----------------------------------------------------
OSCAR_ROWS = [
    [f"img{i}.jpg", "0.01", "0.5", "0", f"{1000 + i / 15:.4f}", "5", "5", "0", "0", "0", "0"]
    + [f"{i * 0.33:.2f}", "0", "0", "10"]
    for i in range(20)
]
csv_edit = st.one_of(
    st.tuples(st.just("cell"), st.integers(0, 19), st.integers(0, 14), CELLS),
    st.tuples(st.just("drop"), st.integers(0, 19)),
    st.tuples(st.just("swap"), st.integers(0, 19), st.integers(0, 19)),
    st.tuples(st.just("truncate"), st.integers(0, 2000)),
    st.tuples(st.just("extra cell"), st.integers(0, 19)),
)


def csv_text(edits: list[tuple]) -> str:
    rows = [list(r) for r in OSCAR_ROWS]
    for edit in edits:
        op = edit[0]
        if op == "cell" and edit[1] < len(rows):
            rows[edit[1]][edit[2]] = edit[3].replace(",", ";").replace("\n", " ")
        elif op == "drop" and edit[1] < len(rows):
            del rows[edit[1]]
        elif op == "swap" and max(edit[1:]) < len(rows):
            a, b = edit[1:]
            rows[a], rows[b] = rows[b], rows[a]
        elif op == "extra cell" and edit[1] < len(rows):
            rows[edit[1]].append("1")
    text = "\n".join(",".join(r) for r in rows) + "\n"
    truncate = [e[1] for e in edits if e[0] == "truncate"]
    return text[: truncate[0]] if truncate else text


def check_csv(workdir: Path, edits: list[tuple], track: bool) -> None:
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        path = Path(d) / "run.csv"
        path.write_text(csv_text(edits), encoding="utf-8")
        argv = [str(path), "--format", "oscar", "--driver", "imp", "--sessions-dir", f"{d}/s"]
        outcome = cli_outcome("import", path, *argv, *(["--track", "circuit-train"] * track))
        if outcome == CORRECT:
            # What was imported reads back, damaged or not, and never with a traceback.
            sessions, broken = scan_sessions(Path(d) / "s")
            assert len(sessions) + len(broken) == 1
            for b in broken:
                clean_message(b.error, b.path)
        tally("oscar CSV: ndst-app import" + (" --track" if track else ""), outcome)


@FAST
@given(edits=st.lists(csv_edit, min_size=1, max_size=4), track=st.booleans())
def test_fuzzed_oscar_csv(workdir: Path, edits: list[tuple], track: bool) -> None:
    check_csv(workdir, edits, track)


@pytest.mark.slow
@LONG
@given(edits=st.lists(csv_edit, min_size=1, max_size=6), track=st.booleans())
def test_fuzzed_oscar_csv_long(workdir: Path, edits: list[tuple], track: bool) -> None:
    check_csv(workdir, edits, track)
