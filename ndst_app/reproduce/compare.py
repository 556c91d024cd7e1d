"""`compare`: the style-fidelity table and the plots for any set of recorded drives.

The same table code as `reproduce` (`table.build_table`) with one drive per column; with a
reference drive every other drive gets its relative error per style metric. The app's A/B
report can call `rows.compare_metrics` with metrics it computed in memory (no matplotlib).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ndst_app.analysis.metrics import Metrics, session_metrics
from ndst_app.data.publish import check_new_out, publishing
from ndst_app.data.session import Session
from ndst_app.progress import ProgressBar
from ndst_app.reproduce import figures as F
from ndst_app.reproduce.report import FIGURES_DIR, write_report
from ndst_app.reproduce.rows import add_derived, compare_metrics
from ndst_app.version import code_version

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
REFERENCE_LOOK = ("#000000", "--")


def drive_metrics_of(session: Session) -> Metrics:
    """A session's metrics; a drive's metrics.json supplies the world's exact counts."""
    m = session_metrics(session)
    saved = session.path / "metrics.json"
    if saved.is_file():
        exact = json.loads(saved.read_text())
        for key in ("off_road_events", "laps_completed"):
            if key in exact:
                m[key] = exact[key]
    return m


def _names(sessions: Sequence[Session]) -> list[str]:
    names, seen = [], {}
    for s in sessions:
        base = f"{s.meta.driver}/{s.meta.session_id}"
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base} #{seen[base]}")
    return names


def compare_drives(
    sessions: Sequence[Path | str],
    out_dir: Path,
    reference: Path | str | None = None,
    log: Callable[[str], None] | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Write the comparison report of the sessions (the reference first) into out_dir.

    `out_dir` must be new or empty; the report appears there only once complete.
    """
    out = Path(out_dir)
    check_new_out(out)
    with publishing(out) as tmp:
        results = _write_comparison(sessions, tmp, reference, command)
    results["paths"] = {k: str(out / Path(v).relative_to(tmp)) for k, v in results["paths"].items()}
    if log:
        log(f"report: {results['paths']['report']}")
    return results


def _write_comparison(
    sessions: Sequence[Path | str], out_dir: Path, reference: Path | str | None, command: str
) -> dict[str, Any]:
    start = time.monotonic()
    opened = [Session.open(p) for p in sessions]
    ref = Session.open(reference) if reference is not None else None
    every = ([ref] if ref is not None else []) + opened
    names = _names(every)
    ref_name = names[0] if ref is not None else None
    metrics = {n: drive_metrics_of(s) for n, s in zip(names, every, strict=True)}
    table = compare_metrics(metrics, ref_name)
    for col, s in zip(table["columns"], every, strict=True):
        col["sessions"] = {"": str(s.path)}

    looks = []
    for i, _ in enumerate(every):
        if ref is not None and i == 0:
            looks.append(REFERENCE_LOOK)
        else:
            looks.append((COLORS[(i - (ref is not None)) % len(COLORS)], "-"))
    data = [F.drive_data([s], n, c, ls) for s, n, (c, ls) in zip(every, names, looks, strict=True)]
    tracks = {Path(s.meta.track).stem for s in every}
    common = data[0].track if len(tracks) == 1 and data and data[0].track is not None else None
    fig_dir = Path(out_dir) / FIGURES_DIR
    jobs: list[Callable[[], F.FigureInfo]] = [
        lambda: F.gg_grid(
            fig_dir,
            "gg_drives.png",
            "G-G diagrams per drive and road type",
            "ax (up) against ay (across) of every step, split by the road under the car; the "
            "outline is the convex hull whose area the table uses.",
            data,
            roads=("all", *F.ROAD_TYPES),
            width_px=1400,
            row_px=330,
        ),
        lambda: F.speed_and_controls(
            fig_dir,
            "speed_controls.png",
            "Speed and controls against distance",
            "Dotted lines mark where a drive that started from standstill first reached 95 % "
            "of its target.",
            data,
        ),
        lambda: F.track_view(
            fig_dir,
            "track_view.png",
            "Accelerations along the track",
            "Each drive seen from above, coloured by the longitudinal acceleration.",
            data,
            common,
            width_px=max(1000, 450 * len(data)),
            height_px=600,
        ),
    ]
    notes = []
    if common is not None and F.curve_exit_stations(common):
        jobs += [
            lambda: F.curve_exits(
                fig_dir,
                "curve_exits.png",
                f"{common.name}: speed and controls around the curve exits",
                "Distance 0 is the end of a curve; dotted lines mark where each drive was back "
                "at 95 % of its target.",
                data,
                common,
            ),
            lambda: F.speed_along_track(
                fig_dir,
                "speed_along_track.png",
                f"{common.name}: speed along the track",
                "Curves shaded: left blue, right red.",
                data,
                common,
            ),
        ]
    elif common is None:
        notes.append("The drives are on different tracks: no curve-exit or along-track plot.")
    bar = ProgressBar(len(jobs), label="figures", unit=" figures")
    infos = []
    for i, job in enumerate(jobs):
        infos.append(job())
        bar.update(i + 1, infos[-1].file)
    bar.close()
    elapsed = time.monotonic() - start
    setup = [
        f"{n}: {s.meta.track}, {s.meta.source}, {len(s)} rows, {s.meta.duration_s:.0f} s"
        + (" (reference)" if n == ref_name else "")
        for n, s in zip(names, every, strict=True)
    ]
    results: dict[str, Any] = {
        "kind": "compare",
        "title": "ndst-app compare: style fidelity of drives",
        "banner": "",
        "intro": [
            "The drives' style metrics side by side"
            + (f", each against the reference {ref_name}." if ref_name else ".")
        ],
        "command": command,
        "code_version": code_version(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "reference": ref_name,
        "drives": {
            n: {"session": str(s.path), "metrics": add_derived(metrics[n])}
            for n, s in zip(names, every, strict=True)
        },
        "table": table,
        "claims": [],
        "figures": [asdict(f) for f in infos],
        "timings_s": {"total": elapsed},
        "setup": setup,
        "notes": notes,
        "files": [("results", "results.json"), ("the table", "table.md"), ("figures", FIGURES_DIR)],
        "footer": f"ndst-app {code_version()}; {command}",
    }
    results["paths"] = write_report(Path(out_dir), results)
    return results
