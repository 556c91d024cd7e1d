"""Put the style-transfer results of scripts/evaluate_styles.py into the baseline's model card.

Each results.json is one run (a PB per style on this BDM, both driven on ndst-test and
straight-10km); the card keeps the two headline metrics per drive with the relative error
against the source driver, under `metrics.style_transfer.<label>`. Labels already in the card
and not given here are kept (their runs/ folders need not exist any more); `--replace` drops them.

Usage: python scripts/style_card.py LABEL=runs/style-eval/results.json [...] [--replace]
       [--models-dir models]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

from ndst_app.analysis.metrics import relative_error


def _source(name: str) -> str | None:
    """The source driver a row is compared with: `BDM+PB-A seed 1` -> `A (source)`."""
    if name.startswith("BDM+PB-"):
        return f"{name.split(' ')[0][-1]} (source)"
    return None


def _evaluate_baseline():
    path = Path(__file__).with_name("evaluate_baseline.py")
    spec = importlib.util.spec_from_file_location("evaluate_baseline", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ev = _evaluate_baseline()


def summarize(table: dict) -> dict:
    """Every drive of the run (sources, the BDM, each PB and seed) for the headline metrics."""
    names = list(dict.fromkeys(key.split("/", 1)[1] for key in table))
    out = {}
    for run, key in ev.STYLE_HEADLINES:
        for name in names:
            row = table[f"{run}/{name}"]
            cell = {"value": row.get(key), "off_road_events": row.get("off_road_events")}
            source = _source(name)
            if source:
                cell["rel_error"] = relative_error(row.get(key), table[f"{run}/{source}"].get(key))
            out[f"{run}/{name}/{key}"] = cell
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("runs", nargs="+", metavar="LABEL=RESULTS")
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--replace", action="store_true", help="drop the labels not given here")
    args = ap.parse_args()
    runs = {}
    for item in args.runs:
        label, _, path = item.rpartition("=")
        runs[label] = summarize(json.loads(Path(path).read_text())["table"])
    card_path = args.models_dir / "baseline" / "card.json"
    card = json.loads(card_path.read_text())
    metrics = card.setdefault("metrics", {})
    kept = {} if args.replace else metrics.get("style_transfer", {})
    metrics["style_transfer"] = {**kept, **runs}
    card_path.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    (args.models_dir / "baseline" / "MODEL_CARD.md").write_text(ev.card_markdown(card))


if __name__ == "__main__":
    main()
