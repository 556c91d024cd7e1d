"""The models folder: `<models>/baseline/` (the shipped BDM) and
`<models>/personal/<driver>/<id>/` (one folder per trained PB), each a `model.pt` beside a
`card.json` (see `ndst_app.nn.checkpoint`).

A folder with a card is a complete model: a PB is trained in a hidden folder and published
into its id folder card last, so an interrupted run never leaves a model that looks finished.
Ids are session-style ids ("%Y%m%d-%H%M%S-xxxx", UTC), so they sort by creation time.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from ndst_app.data.ids import new_id_dir
from ndst_app.data.names import validate_driver_name, validate_session_id
from ndst_app.fileio import fsync_dir

__all__ = ["CARD_FILE", "WEIGHTS_FILE", "ModelStore"]

WEIGHTS_FILE = "model.pt"  # nn.checkpoint.WEIGHTS_NAME (this module must not import torch)
CARD_FILE = "card.json"  # nn.checkpoint.CARD_NAME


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
        """The driver's complete models, oldest first."""
        root = self.driver_dir(driver)
        if not root.is_dir():
            return []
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
        return new_id_dir(self.driver_dir(driver))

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
