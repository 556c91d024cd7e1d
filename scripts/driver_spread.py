"""How far a scripted driver lands from its own reference drive: the noise floor of the
fidelity checks of scripts/evaluate_personas.py.

evaluate_personas judges each PB against one drive of its driver per road (driver seed 0).
A keyboard persona's reaction delays and stop holds are random (its seed), so the driver
itself, driven again with other seeds, lands some way from that reference. This drives each
driver spec with each seed on each road and prints, per measure, every seed's value and the
largest relative difference from seed 0. With `--run`, each PB of an evaluate_personas run
is set beside it: its relative error against the same reference, and whether that error is
within the driver's own spread (a PB closer than the driver repeats itself is as close as
the measure can tell).

Usage: python scripts/driver_spread.py --drivers "persona:calm;persona:sporty"
       --roads straight,ndst_test,circuit_test --seeds 0,1,2 --out runs/spread
       [--reference runs/pe-now] [--run runs/pe-now] [--jobs 2]
`--reference`: seed 0's drives from an earlier evaluate_personas run (they are its
references) instead of driving them again. Writes OUT/results.json and OUT/results.md; the
drives already in OUT/results.json are used again.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from ndst_app.analysis.metrics import relative_error

SPREAD_KEYS = ("max_speed_mps", "dist_to_target_from_standstill_m", "curve_exit_dist_to_target_m")


def _evaluate_personas():
    # Imported by name, so that the worker processes can unpickle its run_drive.
    sys.path.insert(0, str(Path(__file__).parent))
    return importlib.import_module("evaluate_personas")


def spread(values: list[Any]) -> float | None:
    """The largest relative difference of seeds 1.. from seed 0 (values[0]); None when seed 0
    has no value. A seed that never reached what seed 0 reached counts as infinitely far."""
    ref = values[0]
    if ref is None or len(values) < 2:
        return None
    errs = [relative_error(v, ref) for v in values[1:]]
    return max(float("inf") if e is None else e for e in errs)


def main() -> None:
    ep = _evaluate_personas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--drivers", default="persona:calm;persona:sporty", help="; between specs")
    ap.add_argument("--roads", default="straight,ndst_test,circuit_test")
    ap.add_argument("--seeds", default="0,1,2", help="driver seeds; the first is the reference")
    ap.add_argument("--out", type=Path, default=Path("runs/spread"))
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--reference", type=Path, help="an evaluate_personas run: its seed-0 drives")
    ap.add_argument("--run", type=Path, help="an evaluate_personas run whose PBs to set beside")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    specs = [s for s in args.drivers.split(";") if s]
    roads = [r for r in args.roads.split(",") if r]
    if unknown := sorted(set(roads) - set(ep.ROADS)):
        ap.error(f"--roads: unknown {unknown}; known: {', '.join(ep.ROADS)}")
    seeds = [int(x) for x in args.seeds.split(",")]
    reference = {}
    if args.reference is not None:
        reference = json.loads((args.reference / "results.json").read_text())["drives"]
    args.out.mkdir(parents=True, exist_ok=True)
    # A rerun (say, with --run once that run has finished) drives nothing driven already.
    done = args.out / "results.json"
    drives: dict[str, Any] = json.loads(done.read_text())["drives"] if done.exists() else {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        jobs = {}
        for spec in specs:
            for road in roads:
                for seed in seeds:
                    key = f"{spec}|{road}|{seed}"
                    if key in drives:
                        continue
                    if seed == seeds[0] and f"{spec}|{road}" in reference:
                        drives[key] = reference[f"{spec}|{road}"]
                        continue
                    jobs[key] = pool.submit(
                        ep.run_drive,
                        f"scripted:{spec}",
                        road,
                        args.out,
                        args.models_dir,
                        None,
                        seed,
                    )
        drives |= {k: f.result() for k, f in jobs.items()}
    run = json.loads((args.run / "results.json").read_text()) if args.run else None
    lines = [
        f"# Drivers' own spread, seeds {', '.join(map(str, seeds))} "
        f"(seed {seeds[0]}: the reference)",
        "",
        "| road | driver | measure | driver, by seed | driver's largest difference from "
        "its reference | PB error, by seed" + (f" ({args.run})" if run else "") + " |",
        "|---|---|---|---|---|---|",
    ]
    table: dict[str, Any] = {}
    for road in roads:
        for spec in specs:
            for key in SPREAD_KEYS:
                values = [drives[f"{spec}|{road}|{s}"].get(key) for s in seeds]
                own = spread(values)
                pb_errs: list[Any] = []
                if run is not None and values[0] is not None:
                    for seed in run.get("seeds", []):
                        pb = run["drives"].get(f"PB {spec} s{seed}|{road}")
                        if pb is not None:
                            pb_errs.append(relative_error(pb.get(key), values[0]))
                table[f"{spec}|{road}|{key}"] = {"values": values, "spread": own, "pb": pb_errs}
                pb_text = " / ".join(
                    "null"
                    if e is None
                    else f"{e:.0%}" + ("" if own is None or e > own else " (within)")
                    for e in pb_errs
                )
                lines.append(
                    f"| {road} | {spec} | {key} | "
                    + " / ".join(ep.fmt(v) for v in values)
                    + f" | {'-' if own is None else f'{own:.1%}'} | {pb_text or '-'} |"
                )
    (args.out / "results.json").write_text(
        json.dumps(
            {"drivers": specs, "roads": roads, "seeds": seeds, "drives": drives, "spread": table},
            indent=1,
        )
    )
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
