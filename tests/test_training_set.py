"""Which sessions train: `personalize` and the app's session list decide it with one rule
(ndst_app/data/training_set.py), so the list says "used" of exactly what Personalize takes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ndst_app.app.library import load_driver_data
from ndst_app.data.session import TELEMETRY_COLUMNS, SessionError, SessionWriter, update_meta
from ndst_app.data.training_set import training_sessions
from ndst_app.personalize import training_sessions as personalize_training_sessions

HZ = 20.0
DRIVER = "alice"
ROW_COLUMNS = [c for c in TELEMETRY_COLUMNS if c not in ("frame", "image", "source")]
ROOT = Path(__file__).resolve().parents[1]


def take(root: Path, source: str = "human", images: bool = True, complete: bool = True) -> Path:
    w = SessionWriter(root, DRIVER, "circuit-train", source, HZ)
    image = np.full((16, 32, 3), 90, np.uint8)
    for i in range(30):
        row = {c: 0.0 for c in ROW_COLUMNS}
        row.update(t_s=i / HZ, speed_mps=10.0, vx_mps=10.0, x_m=0.5 * i, station_m=0.5 * i)
        w.append(row, image if images else None)
    return w.close(complete=complete)


def set_cell(session: Path, row: int, column: str, value: str) -> None:
    csv_path = session / "telemetry.csv"
    lines = csv_path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row + 1].split(",")
    cells[header.index(column)] = value
    lines[row + 1] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def every_kind(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """One session of each kind the rule tells apart: {session id: the list's label}."""
    sessions = tmp_path / "sessions"
    kinds: dict[str, str] = {}
    kinds[take(sessions).name] = "used"
    kinds[take(sessions, "scripted").name] = "used"
    kinds[take(sessions, "policy").name] = "not own driving"
    kinds[take(sessions, images=False).name] = "no images"
    kinds[take(sessions, complete=False).name] = "incomplete"
    excluded = take(sessions)
    update_meta(excluded, excluded_all=True)
    kinds[excluded.name] = "excluded"
    part = take(sessions)
    update_meta(part, excluded=[(0.0, 1.0)])
    kinds[part.name] = "1 s excluded"
    damaged = take(sessions)
    set_cell(damaged, 10, "speed_mps", "nan")
    kinds[damaged.name] = "damaged"
    return sessions, kinds


def test_the_app_lists_as_used_exactly_the_sessions_personalize_takes(every_kind, tmp_path):
    sessions, kinds = every_kind
    chosen, skipped = training_sessions(sessions, DRIVER)
    data = load_driver_data(sessions, tmp_path / "models", DRIVER)
    labels = {r["id"]: r["training"] for r in data.rows}
    assert labels == kinds
    used = {s.meta.session_id for s in chosen}
    assert used == {s.meta.session_id for s in data.own_sessions}
    assert used == {k for k, label in kinds.items() if label in ("used", "1 s excluded")}
    # Every session left out is named once, with its reason.
    assert sorted(line.split(":")[0] for line in skipped) == sorted(set(kinds) - used)
    why = {line.split(": ", 1)[0]: line.split(": ", 1)[1] for line in skipped}
    by_label = {kinds[k]: text for k, text in why.items()}
    assert by_label["not own driving"] == "an autopilot drive, not the driver's own"
    assert by_label["no images"] == "telemetry only (no camera frames)"
    assert by_label["excluded"] == "excluded from training"
    assert by_label["incomplete"] == "incomplete"
    assert by_label["damaged"].startswith("damaged (") and "speed_mps" in by_label["damaged"]


def test_personalize_uses_the_same_function_and_asked_for_ids_are_checked(every_kind):
    sessions, kinds = every_kind
    assert personalize_training_sessions is training_sessions
    policy = next(k for k, label in kinds.items() if label == "not own driving")
    used = next(k for k, label in kinds.items() if label == "used")
    chosen, skipped = training_sessions(sessions, DRIVER, [used, policy])
    assert [s.meta.session_id for s in chosen] == [used] and skipped[0].startswith(policy)
    with pytest.raises(SessionError, match="has no session 20990101-000000-ffff"):
        training_sessions(sessions, DRIVER, [used, "20990101-000000-ffff"])


@pytest.mark.slow  # a fresh interpreter: this one has imported torch already
def test_the_app_reads_the_rule_without_importing_torch():
    code = "import sys, ndst_app.app.library; print('torch' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert out.stdout.strip() == "False"
