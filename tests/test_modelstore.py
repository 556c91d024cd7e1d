"""Work folders of runs that are gone (issue 17): removed on listing or claiming, and never the
folder of a run that may still be going."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ndst_app.modelstore import CARD_FILE, OWNER_FILE, TRAINING_DIR, WEIGHTS_FILE, ModelStore
from ndst_app.modelstore import _machine as this_machine

ROOT = Path(__file__).resolve().parents[1]
DRIVER = "alice"
linux_only = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="pids and namespaces as Linux has them"
)


def never_a_pid() -> int:
    """A pid no process can have: the kernel hands out pids below pid_max."""
    return int(Path("/proc/sys/kernel/pid_max").read_text()) + 1


def work_folder(store: ModelStore, model_id: str, owner: object | None) -> Path:
    """A claimed id folder with a half-written run in `.training/`, `owner` as its owner file
    (a dict as JSON, a string as it is, None for none)."""
    work = store.model_dir(DRIVER, model_id) / TRAINING_DIR
    work.mkdir(parents=True)
    (work / "last.pt").write_bytes(b"half a checkpoint")
    if isinstance(owner, dict):
        (work / OWNER_FILE).write_text(json.dumps(owner))
    elif isinstance(owner, str):
        (work / OWNER_FILE).write_text(owner)
    return work


def complete_model(store: ModelStore, model_id: str) -> Path:
    path = store.model_dir(DRIVER, model_id)
    path.mkdir(parents=True)
    (path / WEIGHTS_FILE).write_bytes(b"weights")
    (path / CARD_FILE).write_text("{}")
    return path


@linux_only
def test_listing_removes_the_work_folder_of_a_run_that_is_gone(tmp_path):
    store = ModelStore(tmp_path)
    done = complete_model(store, "20260101-000000-aaaa")
    stale = work_folder(
        store, "20260102-000000-bbbb", {"pid": never_a_pid(), "machine": this_machine()}
    )
    assert store.personal(DRIVER) == [done]
    assert not stale.exists()
    assert stale.parent.is_dir()  # the (empty) claim stays: it could be a job about to start
    assert store.remove_stale_training(DRIVER) == []


@linux_only
def test_claiming_removes_it_too_and_the_new_claim_is_empty(tmp_path):
    store = ModelStore(tmp_path)
    stale = work_folder(
        store, "20260102-000000-bbbb", {"pid": never_a_pid(), "machine": this_machine()}
    )
    claimed = store.claim(DRIVER)
    assert not stale.exists() and claimed != stale.parent and not any(claimed.iterdir())


def test_a_running_owner_keeps_its_folder_and_a_second_run_is_refused(tmp_path):
    store = ModelStore(tmp_path)
    claimed = store.claim(DRIVER)
    work = ModelStore.start_training(claimed)
    owner = json.loads((work / OWNER_FILE).read_text())
    assert owner == {"pid": os.getpid(), "machine": this_machine()}
    (work / "last.pt").write_bytes(b"in progress")
    assert store.personal(DRIVER) == []
    store.claim(DRIVER)
    assert (work / "last.pt").read_bytes() == b"in progress"
    with pytest.raises(FileExistsError, match="may still be going"):
        ModelStore.start_training(claimed)
    assert (work / "last.pt").is_file()


@pytest.mark.parametrize(
    "owner",
    [
        None,  # killed between creating the folder and naming its owner, or an older version
        "not json",
        {"pid": "x", "machine": "m"},
        {"machine": "m"},
        "another machine",
        "another pid namespace",
    ],
)
def test_a_folder_whose_owner_cannot_be_told_gone_is_kept(tmp_path, owner):
    if owner == "another machine":
        owner = {"pid": 2**22 + 1, "machine": "elsewhere/pidns:1"}
    elif owner == "another pid namespace":
        host = this_machine().split("/pidns:")[0]
        owner = {"pid": 2**22 + 1, "machine": f"{host}/pidns:not-this-one"}
    store = ModelStore(tmp_path)
    work = work_folder(store, "20260102-000000-bbbb", owner)
    assert store.personal(DRIVER) == [] and store.remove_stale_training(DRIVER) == []
    assert (work / "last.pt").is_file()
    with pytest.raises(FileExistsError):
        ModelStore.start_training(work.parent)


@linux_only
def test_a_new_run_takes_over_the_folder_of_a_run_that_is_gone(tmp_path):
    store = ModelStore(tmp_path)
    work = work_folder(
        store, "20260102-000000-bbbb", {"pid": never_a_pid(), "machine": this_machine()}
    )
    assert ModelStore.start_training(work.parent) == work
    assert sorted(p.name for p in work.iterdir()) == [OWNER_FILE]
    assert json.loads((work / OWNER_FILE).read_text())["pid"] == os.getpid()


@linux_only
@pytest.mark.slow  # a child process, killed
def test_kill_9_during_training_leaves_a_folder_the_next_listing_removes(tmp_path):
    store = ModelStore(tmp_path)
    claimed = store.claim(DRIVER)
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from ndst_app.modelstore import ModelStore\n"
            "work = ModelStore.start_training(sys.argv[1])\n"
            "(work / 'last.pt').write_bytes(b'epoch 3')\n"
            "print('training', flush=True)\n"
            "time.sleep(600)\n",
            str(claimed),
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert child.stdout.readline().strip() == "training"
        work = claimed / TRAINING_DIR
        assert store.personal(DRIVER) == [] and (work / "last.pt").is_file()  # alive: kept
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
        child.stdout.close()
    assert store.personal(DRIVER) == []
    assert not work.exists() and claimed.is_dir()


def test_a_full_disk_while_naming_the_owner_leaves_no_work_folder(tmp_path, monkeypatch):
    import errno

    from ndst_app import modelstore

    def full(path, obj, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(modelstore, "write_json", full)
    claimed = ModelStore(tmp_path).claim(DRIVER)
    with pytest.raises(OSError, match="No space left"):
        ModelStore.start_training(claimed)
    assert not (claimed / TRAINING_DIR).exists()
