"""The fault suite of issue 17: kill -9, Ctrl-C (SIGINT) and a full disk during `record` and
during `personalize`. Whatever the fault, nothing half-written is ever loaded, and what was
already written is not lost: a killed recording reads back incomplete with all its rows but
the last second's; a killed training leaves the previous complete model the newest one (or
`drive` says there is none); a full disk is one line naming the file, no traceback.

The disk-full cases patch the writer to raise OSError(ENOSPC) (no tmpfs without root); the
fast ones run in-process, the ones that spawn processes or train are marked slow.
"""

from __future__ import annotations

import errno
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ndst_app.cli import main
from ndst_app.data import writer as writer_module
from ndst_app.data.session import TELEMETRY_COLUMNS, Session, SessionWriter
from ndst_app.modelstore import OWNER_FILE, TRAINING_DIR

REPO = Path(__file__).resolve().parents[1]
HZ = 20
RECORD = ["record", "--driver", "crash", "--track", "circuit-train", "--autodrive", "standard"]
ENOSPC = OSError(errno.ENOSPC, "No space left on device")


def error_line(err: str, command: str) -> str:
    """The one error line; progress-bar lines may precede it, a traceback may not."""
    assert "Traceback" not in err, err
    errors = [line for line in err.strip().splitlines() if line.startswith("ndst-app")]
    assert len(errors) == 1, err
    assert errors[0].startswith(f"ndst-app {command}: error:"), err
    assert err.strip().splitlines()[-1] == errors[0]
    return errors[0]


def only_session(root: Path) -> Path:
    (path,) = [p for p in root.glob("*/*") if p.is_dir()]
    return path


def assert_reads_back_incomplete(path: Path, at_least_rows: int) -> Session:
    s = Session.open(path)
    assert not s.meta.complete and s.frames_problem is None and not s.damage
    assert len(s) >= at_least_rows
    t = s.column("t_s")
    assert np.all(np.diff(t) > 0) and t[0] == 0.0
    assert s.image(len(s) - 1).shape == (160, 320, 3)
    return s


# -- disk full during record (in-process, fast) -------------------------------------------------
def full_after(limit: int, suffix: str):
    """Path.write_bytes that fails like a full disk after `limit` files ending in `suffix`."""
    real = Path.write_bytes
    written = []

    def write_bytes(self: Path, data: bytes) -> int:
        if self.name.endswith(suffix):
            if len(written) >= limit:
                raise OSError(ENOSPC.errno, ENOSPC.strerror)
            written.append(self)
        return real(self, data)

    return write_bytes


def test_disk_full_while_writing_a_frame_is_one_line_and_the_rows_survive(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(Path, "write_bytes", full_after(30, ".jpg"))
    # The disk stays full: finishing meta.json fails too, which must not add a traceback.
    real_meta = writer_module.write_json
    calls = []

    def meta_then_full(path, obj, **kw):
        calls.append(path)
        if len(calls) > 1:
            raise OSError(ENOSPC.errno, ENOSPC.strerror)
        real_meta(path, obj, **kw)

    monkeypatch.setattr(writer_module, "write_json", meta_then_full)
    code = main([*RECORD, "--duration", "10", "--sessions-dir", str(tmp_path)])
    line = error_line(capsys.readouterr().err, "record")
    path = only_session(tmp_path)
    assert code == 2 and str(path) in line and "No space left on device" in line
    assert "rows written so far are kept" in line
    s = assert_reads_back_incomplete(path, 30)
    assert len(s) == 30


class FillingFile:
    """A text file that raises ENOSPC once `limit` characters have been written to it."""

    def __init__(self, real, limit: int) -> None:
        self._real, self._left = real, limit

    def write(self, text: str) -> int:
        if len(text) > self._left:
            raise OSError(ENOSPC.errno, ENOSPC.strerror)
        self._left -= len(text)
        return self._real.write(text)

    def __getattr__(self, name: str):
        return getattr(self._real, name)


def test_disk_full_while_writing_telemetry_is_one_line_and_the_rows_survive(
    tmp_path, capsys, monkeypatch
):
    def open_filling(file, *args, **kwargs):
        real = open(file, *args, **kwargs)  # noqa: SIM115 (the writer closes it)
        return FillingFile(real, 12_000) if Path(file).name == "telemetry.csv" else real

    monkeypatch.setattr(writer_module, "open", open_filling, raising=False)
    code = main([*RECORD, "--duration", "30", "--sessions-dir", str(tmp_path)])
    line = error_line(capsys.readouterr().err, "record")
    path = only_session(tmp_path)
    assert code == 2 and str(path) in line and "No space left on device" in line
    rows = (path / "telemetry.csv").read_text().count("\n") - 1
    assert rows > 30  # the 12 kB that fitted
    s = assert_reads_back_incomplete(path, rows)
    assert len(s) == rows


def test_a_writer_interrupted_by_ctrl_c_keeps_every_row(tmp_path):
    w = SessionWriter(tmp_path, "alice", "circuit-train", "human", HZ)
    columns = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]
    with pytest.raises(KeyboardInterrupt), w:
        for i in range(45):
            w.append({c: 0.0 for c in columns} | {"t_s": i / HZ}, np.zeros((160, 320, 3), np.uint8))
        raise KeyboardInterrupt
    s = Session.open(w.path)
    assert len(s) == 45 and not s.meta.complete


def test_disk_full_while_saving_a_model_is_one_oserror_naming_it(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.checkpoint import save_model
    from ndst_app.nn.preprocess import ActionScale

    monkeypatch.setattr(Path, "write_bytes", full_after(0, ".tmp"))
    with pytest.raises(OSError) as e:
        save_model(tmp_path / "m", BDM(), {"action_scale": ActionScale()})
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(tmp_path / "m" / "model.pt")
    assert list((tmp_path / "m").iterdir()) == []  # no temporary file, no half model


def test_model_files_are_written_with_the_users_mode(tmp_path):
    pytest.importorskip("torch")
    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.checkpoint import save_model
    from ndst_app.nn.preprocess import ActionScale

    old = os.umask(0o022)
    try:
        save_model(tmp_path / "m", BDM(), {"action_scale": ActionScale()})
    finally:
        os.umask(old)
    for name in ("model.pt", "card.json"):
        assert (tmp_path / "m" / name).stat().st_mode & 0o777 == 0o644


# -- kill -9 and SIGINT during record (spawned, slow) --------------------------------------------
def spawn(argv: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ndst_app.cli", *argv],
        cwd=REPO,
        # A child of a background job inherits an ignored SIGINT; Ctrl-C must reach it.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        **kw,
    )


def rows_on_disk(root: Path) -> tuple[Path | None, int]:
    found = list(root.glob("*/*/telemetry.csv"))
    if not found:
        return None, 0
    return found[0].parent, max(0, found[0].read_bytes().count(b"\n") - 1)


def record_until(tmp_path: Path, rows: int) -> tuple[subprocess.Popen, Path, int]:
    proc = spawn(
        [*RECORD, "--duration", "600", "--sessions-dir", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 300
    path, seen = None, 0
    while time.monotonic() < deadline and proc.poll() is None:
        path, seen = rows_on_disk(tmp_path)
        if seen >= rows:
            return proc, path, seen
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"the recorder did not write {rows} rows: {proc.communicate()[1][-500:]}")


@pytest.mark.slow
@pytest.mark.parametrize("rows", [45, 130])
def test_kill_9_during_record_loses_at_most_the_last_second(tmp_path, rows):
    proc, path, seen = record_until(tmp_path, rows)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    # Rows on disk when it died, less at most one second (20 rows) not yet synced.
    s = assert_reads_back_incomplete(path, seen - HZ)
    assert s.meta.frame_count <= len(s)


@pytest.mark.slow
def test_ctrl_c_during_record_keeps_every_row_and_says_interrupted(tmp_path):
    proc, path, seen = record_until(tmp_path, 60)
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err
    assert err.strip().splitlines()[-1] == "ndst-app record: interrupted"
    assert_reads_back_incomplete(path, seen)


# -- personalize: kill -9, SIGINT, disk full (trains: slow) -------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from conftest import untrained_baseline

    root = tmp_path_factory.mktemp("faults")
    models, sessions = root / "models", root / "sessions"
    untrained_baseline(models)
    for seed in (1, 2):
        argv = ["record", "--driver", "alice", "--track", "circuit-train"]
        argv += ["--autodrive", "style-b", "--duration", "6", "--seed", str(seed)]
        argv += ["--target-profile", f"random:{seed}", "--sessions-dir", str(sessions)]
        assert main(argv) == 0
    return models, sessions


def dirs(tiny) -> list[str]:
    models, sessions = tiny
    return ["--models-dir", str(models), "--sessions-dir", str(sessions)]


def published(models: Path) -> list[Path]:
    from ndst_app.policies import personal_models

    return personal_models(models, "alice")


def lines_of(stream) -> queue.Queue:
    q: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in stream:
            q.put(line)
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


def personalize_until(tiny, marker: str) -> tuple[subprocess.Popen, queue.Queue]:
    """Spawn a long personalize and return once its stderr shows `marker`, with the queue of
    its further stderr lines (None once it closes): a thread keeps reading the pipe, so the
    rest is read from the queue, not the pipe (two readers would split the lines)."""
    proc = spawn(
        ["personalize", "--driver", "alice", "--epochs", "400", "--patience", "400"]
        + ["--threads", "1", *dirs(tiny)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ | {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
    )
    q = lines_of(proc.stderr)
    seen = []
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=5)
        except queue.Empty:
            continue
        if line is None:
            break
        seen.append(line)
        if line.startswith(marker):
            return proc, q
    proc.kill()
    pytest.fail(f"personalize never printed {marker!r}: {''.join(seen)[-800:]}")


def drive_personal(tiny, tmp_path: Path, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    argv = ["drive", "--track", "circuit-test", "--policy", "personal:alice", "--duration", "1"]
    code = main([*argv, "--out", str(tmp_path / "drives"), *dirs(tiny)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.slow
def test_kill_9_during_personalize_leaves_no_model_and_drive_says_so(tiny, tmp_path, capsys):
    models, _ = tiny
    assert published(models) == []
    proc, _ = personalize_until(tiny, "epoch 2/")
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    # What the kill leaves: the work folder, naming the dead process (issue 17).
    left = list((models / "personal" / "alice").glob(f"*/{TRAINING_DIR}"))
    assert left and all((work / OWNER_FILE).is_file() for work in left)
    assert published(models) == []  # the killed run's id holds no card: not a model
    assert not any(work.exists() for work in left)  # and listing removed its work folder
    code, _, err = drive_personal(tiny, tmp_path, capsys)
    line = error_line(err, "drive")
    assert code == 2 and "has no personal model" in line


@pytest.mark.slow
@pytest.mark.parametrize("epoch", [1, 3])
def test_kill_9_during_personalize_keeps_the_previous_complete_model(tiny, tmp_path, capsys, epoch):
    models, _ = tiny
    if not published(models):
        argv = ["personalize", "--driver", "alice", "--epochs", "1", "--threads", "1"]
        assert main([*argv, *dirs(tiny)]) == 0
    before = published(models)
    newest = before[-1]
    card_before = (newest / "card.json").read_bytes()
    proc, _ = personalize_until(tiny, f"epoch {epoch + 1}/")
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert published(models) == before
    assert (newest / "card.json").read_bytes() == card_before
    code, out, err = drive_personal(tiny, tmp_path, capsys)
    assert code == 0, err
    meta = json.loads((Path(out.strip().splitlines()[-1]) / "meta.json").read_text())
    assert meta["extra"]["driver_model"]["pb_dir"] == str(newest)


@pytest.mark.slow
def test_ctrl_c_during_personalize_says_interrupted_and_publishes_nothing(tiny):
    models, _ = tiny
    before = published(models)
    folders = set((models / "personal" / "alice").glob("*"))
    proc, lines = personalize_until(tiny, "epoch 2/")
    os.kill(proc.pid, signal.SIGINT)
    proc.wait(timeout=120)
    err = "".join(iter(lambda: lines.get(timeout=60), None))
    assert proc.returncode == 130 and "Traceback" not in err
    assert err.strip().splitlines()[-1] == "ndst-app personalize: interrupted"
    assert published(models) == before
    # The interrupted run removed its work folder and the id it claimed.
    assert set((models / "personal" / "alice").glob("*")) == folders


@pytest.mark.slow
def test_disk_full_during_personalize_is_one_line_and_publishes_nothing(
    tiny, tmp_path, capsys, monkeypatch
):
    models, _ = tiny
    before = published(models)
    folders = set((models / "personal" / "alice").glob("*"))
    monkeypatch.setattr(Path, "write_bytes", full_after(0, ".tmp"))
    capsys.readouterr()
    argv = ["personalize", "--driver", "alice", "--epochs", "2", "--threads", "1"]
    code = main([*argv, *dirs(tiny)])
    line = error_line(capsys.readouterr().err, "personalize")
    assert code == 2 and "No space left on device" in line and "model.pt" in line
    assert published(models) == before
    assert set((models / "personal" / "alice").glob("*")) == folders
