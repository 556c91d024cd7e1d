"""Where two drives differ, by speed: the mean throttle per speed band, and the speed spread.

For each drive folder (a session written by `ndst-app drive` or `record`): the mean applied
throttle in 2 m/s bands centred on `--bands`, and the 10th / 50th / 90th percentile of the
speed above `--above` with the share of that time at or above `--threshold` (say, the 95 % of
the target the launch and curve-exit measures count to).

Usage: python scripts/speed_bands.py DRIVE_DIR [...] [--bands 5,10,15,20,24,26,27,28]
       [--above 15] [--threshold 17.1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def describe(path: Path, bands: list[float], above: float, threshold: float) -> list[str]:
    from ndst_app.data.session import Session

    s = Session.open(path)
    v = s.column("speed_mps")
    throttle = s.column("throttle")
    cells = [f"{s.meta.driver}/{s.meta.session_id}"]
    for centre in bands:
        sel = (v > centre - 1) & (v < centre + 1)
        cells.append(f"{throttle[sel].mean():.2f}" if sel.any() else "-")
    fast = v[v > above]
    if fast.size:
        p10, p50, p90 = np.percentile(fast, [10, 50, 90])
        share = float(np.mean(fast >= threshold))
        cells += [f"{p10:.2f} / {p50:.2f} / {p90:.2f}", f"{share:.3f}"]
    else:
        cells += ["-", "-"]
    return cells


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("drives", nargs="+", type=Path)
    ap.add_argument("--bands", default="5,10,15,20,24,26,27,28", help="band centres, m/s")
    ap.add_argument("--above", type=float, default=15.0, help="speeds counted in the spread")
    ap.add_argument("--threshold", type=float, default=17.1, help="share of time at or above")
    args = ap.parse_args(argv)
    bands = [float(x) for x in args.bands.split(",") if x]
    head = ["drive", *(f"throttle at {b:g}" for b in bands)]
    head += [f"speed over {args.above:g}: p10 / p50 / p90", f"share >= {args.threshold:g}"]
    print("| " + " | ".join(head) + " |")
    print("|---" * len(head) + "|")
    for path in args.drives:
        try:
            print("| " + " | ".join(describe(path, bands, args.above, args.threshold)) + " |")
        except (OSError, ValueError) as e:
            print(f"{path}: {e}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
