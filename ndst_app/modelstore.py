"""The models folder: `<models>/baseline/` (the shipped BDM) and
`<models>/personal/<driver>/<id>/` (one folder per trained PB), each a `model.pt` beside a
`card.json` (see `ndst_app.nn.checkpoint`).

A folder with a card is a complete model: a PB is trained in a hidden folder and published
into its id folder card last, so an interrupted run never leaves a model that looks finished.
Ids are session-style ids ("%Y%m%d-%H%M%S-xxxx", UTC), so they sort by creation time.

The hidden folder is `<id>/.training/`, and it names the process that trains in it
(`.training/owner`). A run killed with SIGKILL (or a power cut) cannot remove it, so listing
or claiming a driver's models removes the work folders whose owner is gone.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ndst_app.data.ids import new_id_dir
from ndst_app.data.names import validate_driver_name, validate_session_id
from ndst_app.fileio import fsync_dir, write_json

try:
    import fcntl
except ImportError:  # Windows: no flock, and no stale work folders are removed there
    fcntl = None  # type: ignore[assignment]

__all__ = ["CARD_FILE", "OWNER_FILE", "TRAINING_DIR", "WEIGHTS_FILE", "ModelStore"]

WEIGHTS_FILE = "model.pt"  # nn.checkpoint.WEIGHTS_NAME (this module must not import torch)
CARD_FILE = "card.json"  # nn.checkpoint.CARD_NAME
TRAINING_DIR = ".training"  # where a PB trains before it is published into its id folder
OWNER_FILE = "owner"  # in TRAINING_DIR: the pid and machine of the process training there


@dataclass(frozen=True)
class ModelStore:
    """The layout of one models folder."""

    root: Path  # the models folder (./models)

    @property
    def baseline(self) -> Path:
        """The BDM's folder."""
        return Path(self.root) / "baseline"

    def driver_dir(self, driver: str) -> Path:
        """Where the driver's PBs live (it may not exist yet)."""
        return Path(self.root) / "personal" / validate_driver_name(driver)

    def model_dir(self, driver: str, model_id: str) -> Path:
        return self.driver_dir(driver) / validate_session_id(model_id)

    def personal(self, driver: str) -> list[Path]:
        """The driver's complete models, oldest first (stale work folders removed first)."""
        root = self.driver_dir(driver)
        if not root.is_dir():
            return []
        self.remove_stale_training(driver)
        return sorted(p for p in root.iterdir() if (p / CARD_FILE).is_file())

    def newest(self, driver: str) -> Path | None:
        """The driver's newest complete model, or None."""
        models = self.personal(driver)
        return models[-1] if models else None

    def find(self, driver: str, model_id: str = "") -> Path:
        """Model `model_id` of the driver, or the newest; ValueError naming what is missing."""
        models = self.personal(driver)
        if model_id:
            match = [p for p in models if p.name == model_id]
            if not match:
                raise ValueError(f"no personal model '{model_id}' for driver '{driver}'")
            return match[0]
        if not models:
            raise ValueError(
                f"driver '{driver}' has no personal model in {self.root}/personal "
                f"(run `ndst-app personalize --driver {driver}`)"
            )
        return models[-1]

    def claim(self, driver: str) -> Path:
        """A new, empty model folder for the driver (creating it claims the id)."""
        root = self.driver_dir(driver)
        if root.is_dir():
            self.remove_stale_training(driver)
        return new_id_dir(root)

    @staticmethod
    def start_training(model_dir: Path) -> Path:
        """The work folder `model_dir/.training/`, created for this process and naming it as
        the owner. A work folder left there by a run that is gone is replaced; one whose
        owner may still run is a FileExistsError (two runs never train into one folder)."""
        work = Path(model_dir) / TRAINING_DIR
        with _locked(Path(model_dir)):
            if work.exists():
                if _owner_alive(work) is not False:
                    raise FileExistsError(
                        f"{work} belongs to a training run that may still be going; "
                        "pick another model id, or remove the folder once that run has ended"
                    )
                shutil.rmtree(work)
            work.mkdir()
            try:
                write_json(work / OWNER_FILE, {"pid": os.getpid(), "machine": _machine()})
            except BaseException:
                shutil.rmtree(work, ignore_errors=True)  # just made, and no one else's
                raise
        return work

    def remove_stale_training(self, driver: str) -> list[Path]:
        """Remove the driver's work folders whose training process is gone; returns them.

        The rule is the owner's pid on this machine: a folder is removed only when its owner
        file names this machine and the pid does not exist. Unlike an age limit (a run can go
        hours between writes while a validation loss does not improve) this can never take
        the files of a live run: a folder without a readable owner, from another machine or
        another pid namespace (a container sharing the folder), or whose pid exists (even if
        reused by another process since) is kept. The check and the removal hold the id
        folder's lock, which `start_training` holds while it takes a folder over, so a run
        starting in the same folder cannot be caught between the two. The id folder itself
        stays: an empty claim may be a job about to start (readers skip it)."""
        removed: list[Path] = []
        root = self.driver_dir(driver)
        with contextlib.suppress(OSError):  # a read-only or vanishing folder: list anyway
            for model_dir in sorted(root.iterdir()):
                work = model_dir / TRAINING_DIR
                if not work.is_dir():
                    continue
                with contextlib.suppress(OSError), _locked(model_dir) as locked:
                    if locked and _owner_alive(work) is False:
                        shutil.rmtree(work)
                        removed.append(work)
        return removed

    def unclaimed(self, driver: str, model_id: str) -> Path:
        """The folder of `model_id` (which the caller may have claimed earlier);
        FileExistsError if a complete model is there already: a model is never overwritten."""
        path = self.model_dir(driver, model_id)
        if (path / CARD_FILE).exists():
            raise FileExistsError(f"personal model {path} already exists; pick another id")
        return path

    @staticmethod
    def publish(work: Path, out_dir: Path) -> None:
        """Move a finished model's files from `work` into `out_dir`, the card last (from then
        on it is a model), and remove `work`."""
        for name in (WEIGHTS_FILE, CARD_FILE):
            os.replace(work / name, out_dir / name)
        fsync_dir(out_dir)
        shutil.rmtree(work, ignore_errors=True)


def _machine() -> str:
    """This host and, on Linux, its pid namespace: a pid means a process only within both.
    An unreadable namespace ends in "?", and then no owner counts as gone."""
    namespace = ""
    if sys.platform.startswith("linux"):
        try:
            namespace = str(os.stat("/proc/self/ns/pid").st_ino)
        except OSError:
            namespace = "?"
    return f"{socket.gethostname()}/pidns:{namespace}"


def _owner_alive(work: Path) -> bool | None:
    """Whether the process named in `work/owner` runs: False only when it certainly does
    not (this machine, no such pid); None when that cannot be told."""
    try:
        owner = json.loads((work / OWNER_FILE).read_text(encoding="utf-8"))
        pid, machine = int(owner["pid"]), str(owner["machine"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    # os.kill(pid, 0) only asks on POSIX; on Windows it would end the process.
    if os.name != "posix" or pid <= 0 or machine != _machine() or machine.endswith("?"):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    except OSError:
        return None
    return True


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[bool]:
    """An exclusive lock on `folder` (flock on the directory) while the block runs; yields
    False where folders cannot be locked, and the caller then removes nothing."""
    if fcntl is None:
        yield False
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield True
    finally:
        os.close(fd)  # closing the descriptor releases the lock
