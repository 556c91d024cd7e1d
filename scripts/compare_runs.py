"""Compare runs of scripts/evaluate_personas.py: the issue's checks counted, and the measures.

Usage: python scripts/compare_runs.py runs/a runs/b [...] [--names plain,new]
       [--roads straight,ndst_test]
Prints two markdown tables from each run's results.json: how many checks passed per kind
(launches, on the road, max speed within 10 %, launch and curve-exit distance within 25 %,
never more than 1 m/s above a target the driver respected), and per driver, road and measure
the driver's own value beside each run's PB values (seed by seed).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

MEASURES = {
    "dist_to_target_from_standstill_m": "launch, m",
    "curve_exit_dist_to_target_m": "curve exit, m",
    "max_speed_mps": "max speed, m/s",
    "mean_speed_mps": "mean speed, m/s",
    "max_over_target_mps": "most above the target, m/s",
}


def checks_of(
    run: dict, roads: list[str] | None = None, drivers: list[str] | None = None
) -> list[dict]:
    """Every PB drive's checks (on `roads` and of `drivers` only, if given), judged again by
    evaluate_personas.checks (the same rule for runs written before it changed)."""
    spec = importlib.util.spec_from_file_location(
        "evaluate_personas", Path(__file__).with_name("evaluate_personas.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    drives = run["drives"]
    out = []
    for driver in run["drivers"]:
        if drivers is not None and driver not in drivers:
            continue
        for seed in run["seeds"]:
            for road in run["roads"]:
                if roads is not None and road not in roads:
                    continue
                pb = drives.get(f"PB {driver} s{seed}|{road}")
                if pb is not None:
                    out.append(module.checks(pb, drives[f"{driver}|{road}"], drives[f"BDM|{road}"]))
    return out


def counts(
    run: dict, roads: list[str] | None = None, drivers: list[str] | None = None
) -> dict[str, tuple[int, int]]:
    """Per kind of check: (passed, tried)."""
    out: dict[str, list[int]] = {}

    def add(kind: str, ok: bool) -> None:
        out.setdefault(kind, [0, 0])
        out[kind][0] += bool(ok)
        out[kind][1] += 1

    for c in checks_of(run, roads, drivers):
        add("launches", c["launches"])
        add("0 off-road", c["on_road"])
        add("max speed within 10 %", c["max_speed_ok"])
        for key, m in c["measures"].items():
            add(f"{MEASURES.get(key, key).split(',')[0]} within 25 %", m["within_25"])
            add(f"{MEASURES.get(key, key).split(',')[0]}: BDM farther", m["bdm_farther"])
        add("<= 1 m/s above a respected target", c["over_target_ok"])
    return {k: (v[0], v[1]) for k, v in out.items()}


def fmt(v) -> str:
    if v is None:
        return "null"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--names", help="comma-separated column names (default: the folder names)")
    ap.add_argument("--roads", help="count the checks on these roads only, comma-separated")
    ap.add_argument("--drivers", help="only these driver specs, ; between them")
    args = ap.parse_args(argv)
    roads = args.roads.split(",") if args.roads else None
    drivers = args.drivers.split(";") if args.drivers else None
    runs = [json.loads((r / "results.json").read_text()) for r in args.runs]
    names = args.names.split(",") if args.names else [r.name for r in args.runs]
    table = [counts(r, roads, drivers) for r in runs]
    kinds = list(dict.fromkeys(k for t in table for k in t))
    print("| check | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for kind in kinds:
        cells = [f"{t[kind][0]} of {t[kind][1]}" if kind in t else "-" for t in table]
        print(f"| {kind} | " + " | ".join(cells) + " |")
    total = [sum(p for k, (p, _) in t.items() if "BDM" not in k) for t in table]
    print("| passed (BDM rows aside) | " + " | ".join(str(x) for x in total) + " |")
    print()
    print("| driver | road | measure | driver itself | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 4) + "|")
    first = runs[0]
    for spec in first["drivers"]:
        if drivers is not None and spec not in drivers:
            continue
        for road in first["roads"]:
            if f"{spec}|{road}" not in first["drives"]:
                continue
            src = first["drives"][f"{spec}|{road}"]
            for key, label in MEASURES.items():
                cells = []
                for r in runs:
                    vals = [
                        r["drives"].get(f"PB {spec} s{seed}|{road}", {}).get(key)
                        for seed in r["seeds"]
                    ]
                    cells.append(" / ".join(fmt(v) for v in vals))
                head = f"| {spec} | {road} | {label} | {fmt(src.get(key))} | "
                print(head + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
