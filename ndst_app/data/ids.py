"""Session ids: sortable by recording time, and claimed by creating their folder."""

from __future__ import annotations

import secrets
from datetime import UTC, datetime
from pathlib import Path


def new_session_id() -> str:
    """A fresh session id, "%Y%m%d-%H%M%S-" (UTC) plus 4 random hex digits.

    UTC so that ids sort in recording order across daylight-saving changes; the random
    suffix keeps two sessions started in the same second apart.
    """
    return datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(2)


def new_id_dir(parent: Path) -> Path:
    """Create and return `parent/<new_session_id()>`, drawing again on a same-second clash.

    Creating the folder is what claims the id, so two writers can never share one.
    """
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    while True:
        path = parent / new_session_id()
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
