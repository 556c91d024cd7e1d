"""Record the paper's two styles for the PB experiment at full size: 7 x 300 s per style
(about 42k samples each; the paper: 41,321 and 37,673), exactly step 1 of
`ndst-app reproduce` (same tracks, starts, seeds and random target zones), two at a time.
Sessions already recorded by an earlier run are reused.

Usage: python scripts/record_styles.py [--sessions runs/style-sessions] [--jobs 2] [STYLE ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ndst_app.reproduce.budget import FULL
from ndst_app.reproduce.drives import run_tasks
from ndst_app.reproduce.experiment import STYLE_A, STYLE_B, style_record_tasks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("styles", nargs="*", default=[STYLE_A, STYLE_B])
    ap.add_argument("--sessions", type=Path, default=Path("runs/style-sessions"))
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    tasks = style_record_tasks(args.styles, FULL, args.sessions, args.models_dir)
    results = run_tasks(tasks, "record styles", args.jobs)
    for t in tasks:
        print(results[t.key]["session"])


if __name__ == "__main__":
    main()
