"""scripts/style_card.py: the style-transfer tables of docs/results.md (signs, order, merging)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _results(pb_a_straight: float) -> dict:
    """An evaluate_styles results.json: sources, the BDM and two seeds of PB-A and PB-B."""
    rows = {
        "A (source)": (2000.0, 100.0),
        "B (source)": (500.0, 80.0),
        "BDM": (None, 70.0),
        "BDM+PB-A seed 1": (2600.0, 130.0),
        "BDM+PB-A": (pb_a_straight, 90.0),
        "BDM+PB-B": (550.0, 60.0),
        "BDM+PB-B seed 1": (450.0, 88.0),
    }
    table = {}
    for name, (straight, exit_m) in rows.items():
        table[f"straight/{name}"] = {
            "dist_to_target_from_standstill_m": straight,
            "off_road_events": 0,
        }
        table[f"ndst_test/{name}"] = {"curve_exit_dist_to_target_m": exit_m, "off_road_events": 0}
    return {"table": table}


def test_the_card_tables_are_signed_ordered_and_merged(tmp_path, monkeypatch):
    docs = tmp_path / "docs"
    docs.mkdir()
    shutil.copy(ROOT / "docs" / "results.md", docs / "results.md")
    old = tmp_path / "old.json"
    old.write_text(json.dumps(_results(1800.0)))
    new = tmp_path / "new.json"
    new.write_text(json.dumps(_results(2400.0)))
    card_script = _script("style_card")

    def run(*args: str) -> None:
        monkeypatch.setattr(sys, "argv", ["style_card.py", *args, "--docs-dir", str(docs)])
        card_script.main()

    run("Before: old=" + str(old), "--replace")
    default_label = card_script.ev.DEFAULT_LABEL
    run(f"{default_label}={new}")
    store = json.loads((docs / "style_transfer.json").read_text())
    assert list(store) == ["Before: old", default_label]
    md = (docs / "results.md").read_text()
    # Only the text between the markers is rewritten.
    before, rest = md.split(card_script.BEGIN)
    section, after = rest.split(card_script.END)
    original = (ROOT / "docs" / "results.md").read_text()
    assert original.startswith(before) and original.endswith(after)
    # The default comes first although the store holds the older run first.
    assert section.index("**Default") < section.index("**Before: old")
    default = section.split("**Default")[1].split("**Before")[0]
    lines = [line for line in default.splitlines() if line.startswith("| ") and "---" not in line]
    names = [line.split(" | ")[0][2:] for line in lines[1:]]
    assert names == [
        "A (source)",
        "BDM+PB-A",
        "BDM+PB-A seed 1",
        "B (source)",
        "BDM+PB-B",
        "BDM+PB-B seed 1",
        "BDM",
    ]
    # Signed against the row's own source: shorter is minus.
    assert "| BDM+PB-A | 2400 (+20%) | 90 (-10%) | 0 |" in default
    assert "| BDM+PB-B seed 1 | 450 (-10%) | 88 (+10%) | 0 |" in default
    assert "| BDM | null | 70 | 0 |" in default
    assert "1800 (-10%)" in section.split("**Before: old")[1]
    # The stored cells keep the unsigned error used elsewhere.
    cell = store["Before: old"]["straight/BDM+PB-A/dist_to_target_from_standstill_m"]
    assert cell["value"] == 1800.0 and cell["rel_error"] == 0.1
