"""What a take gives the PB to learn, at the edges: its labels' extremes and its excursions.

For each session, the labels of the default recipe (analysis/training_rows.py: the intended
pedal, the target as asked) on the rows it trains on, and
- the highest throttle, brake and |steering| label, and how many rows sit at full pedal or
  full lock (within 0.001): where none do, `saturation = full` trains exactly as `off`;
- the rows left out as excursions off the road (`leave_out_excursions`), and the off-road
  events the drive metrics count;
- with `--envelope`, the driver's envelope measured from the session with its excursions left
  out (the default recipe) and from every row (the paper's rows).

Usage: python scripts/label_bounds.py SESSION_DIR [...] [--envelope]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

AT_BOUND = 1e-3  # a label this close to 1 sits at the bound


def describe(path: Path, with_envelope: bool) -> tuple[dict[str, object], list[str]]:
    """The session's row of the table, and (with `with_envelope`) its two envelope lines."""
    from ndst_app.analysis.metrics import drive_metrics, trace_from_session
    from ndst_app.analysis.training_rows import training_rows
    from ndst_app.data.session import Session
    from ndst_app.nn.dataset import usable_rows
    from ndst_app.personalize import measured_envelope, training_picks
    from ndst_app.personalize_config import PersonalizeConfig

    session = Session.open(path)
    parts = [training_rows(session, PersonalizeConfig().intent)]
    usable = [usable_rows(session)]
    picks = training_picks(usable, parts, True)[0]
    rows = parts[0]
    steer = np.abs(session.column("steering")[picks])
    throttle, brake = rows.throttle[picks], rows.brake[picks]
    metrics = drive_metrics(trace_from_session(session))

    def top(v: np.ndarray) -> float:
        return float(v.max()) if v.size else float("nan")

    row = {
        "session": f"{session.meta.driver}/{session.meta.session_id}",
        "rows": len(picks),
        "throttle max": top(throttle),
        "at full throttle": int(np.count_nonzero(throttle >= 1 - AT_BOUND)),
        "brake max": top(brake),
        "at full brake": int(np.count_nonzero(brake >= 1 - AT_BOUND)),
        "abs steering max": top(steer),
        "at full lock": int(np.count_nonzero(steer >= 1 - AT_BOUND)),
        "off-road events": metrics.get("off_road_events"),
        "excursion rows left out": int(len(usable[0]) - len(picks)),
    }
    lines = []
    if with_envelope:
        for rows_of, what in ((picks, "excursions left out"), (usable[0], "every row")):
            env = measured_envelope([session], parts, [rows_of])
            lines.append(f"- {path.name}, {what}: {env.describe()}")
    return row, lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--envelope", action="store_true", help="the envelopes, with and without")
    args = ap.parse_args(argv)
    table, lines = [], []
    for path in args.sessions:
        try:
            row, more = describe(path, args.envelope)
        except (OSError, ValueError) as e:
            print(f"{path}: {e}", file=sys.stderr)
            return 1
        table.append(row)
        lines += more
    keys = list(table[0])
    print("| " + " | ".join(keys) + " |")
    print("|---" * len(keys) + "|")
    for row in table:
        cells = (f"{v:.3g}" if isinstance(v, float) else str(v) for v in row.values())
        print("| " + " | ".join(cells) + " |")
    if lines:
        print()
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
