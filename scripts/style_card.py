"""Put the style-transfer results of scripts/evaluate_styles.py into docs/results.md.

Each results.json is one run (a PB per style on the shipped BDM, both driven on ndst-test and
straight-10km); `docs/style_transfer.json` keeps the two headline metrics per drive with the
relative error against the source driver, under `<label>`, and the tables between the markers
of docs/results.md are rewritten from it. Labels already stored and not given here are kept
(their runs/ folders need not exist any more); `--replace` drops them.

Usage: python scripts/style_card.py LABEL=runs/style-eval/results.json [...] [--replace]
       [--docs-dir docs]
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


BEGIN = "<!-- style tables: written by scripts/style_card.py, do not edit by hand -->"
END = "<!-- end of the style tables -->"


def write_tables(results_md: Path, runs: dict) -> None:
    """Replace what lies between the markers of results.md with the tables of `runs`."""
    text = results_md.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{results_md}: the style-table markers are missing")
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    body = "\n".join(ev.style_markdown(runs)).strip("\n")
    results_md.write_text(f"{head}{BEGIN}\n\n{body}\n\n{END}{tail}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("runs", nargs="+", metavar="LABEL=RESULTS")
    ap.add_argument("--docs-dir", type=Path, default=Path("docs"))
    ap.add_argument("--replace", action="store_true", help="drop the labels not given here")
    args = ap.parse_args()
    runs = {}
    for item in args.runs:
        label, _, path = item.rpartition("=")
        runs[label] = summarize(json.loads(Path(path).read_text())["table"])
    store = args.docs_dir / "style_transfer.json"
    kept = {} if args.replace or not store.exists() else json.loads(store.read_text())
    merged = {**kept, **runs}
    store.write_text(json.dumps(merged, indent=2, sort_keys=True) + "\n")
    write_tables(args.docs_dir / "results.md", merged)


if __name__ == "__main__":
    main()
