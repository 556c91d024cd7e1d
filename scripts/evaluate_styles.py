"""The style-transfer experiment: PBs for style A and B on the frozen BDM, driven closed-loop.

1. personalize `style-a` and `style-b` from SESSIONS (recorded by scripts/record_styles.py);
2. drive the source drivers, the BDM alone and BDM + each PB on ndst-test (20 m/s target, the
   first 6 km: four curve exits) and on straight-10km (30 m/s target from standstill);
3. print the table with each PB's relative error against its source driver, and write it to
   OUT/results.json.

With `--seeds 0,1,2` a PB per style is trained and driven for each seed (rows `BDM+PB-A`,
`BDM+PB-A seed 1`, ...): how much the result depends on the training run. `--styles A`
trains PB-A only (the sources and the BDM are driven all the same).

Usage: python scripts/evaluate_styles.py [--sessions runs/style-sessions] [--out runs/style-eval]
       [--skip-train | --reuse RESULTS.json] [--seeds 0] [--longitudinal-scale 1]
       [--no-head-refit] [--lookahead] [--retrain-all-rows] [--styles AB] [--jobs 2]

`--reuse` drives again the PBs an earlier run trained (its results.json names them, with their
seeds and training options), e.g. after a change to driving: same PBs, new drives.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from multiprocessing import get_context
from pathlib import Path

from ndst_app.analysis.metrics import relative_difference, relative_error
from ndst_app.cliflags import add_config_flags, given
from ndst_app.fileio import write_json
from ndst_app.personalize_config import PersonalizeConfig
from ndst_app.workflows.drive import DriveConfig, drive
from ndst_app.workflows.personalize import PersonalizeJob, personalize

FIXED_POLICIES = {
    "A (source)": "scripted:style-a",
    "B (source)": "scripted:style-b",
    "BDM": "baseline",
}
SOURCES = {"BDM+PB-A": "A (source)", "BDM+PB-B": "B (source)"}


def pb_row(style: str, seed: int, first_seed: int) -> str:
    """Table row of a PB: `BDM+PB-A` for the first seed, `BDM+PB-A seed 1` for others."""
    return f"BDM+PB-{style}" + ("" if seed == first_seed else f" seed {seed}")


def source_of(row: str) -> str | None:
    return SOURCES.get(row.split(" ")[0]) if row.startswith("BDM+PB-") else None


RUNS = {
    "ndst_test": {
        "track": "ndst-test",
        "distance_m": 6000.0,
        "target_speed_mps": 20.0,
        "start_speed_mps": 20.0,
    },
    "straight": {
        "track": "straight-10km",
        "distance_m": 4000.0,
        "target_speed_mps": 30.0,
        "start_station_m": 5.0,
    },
}
KEYS = {
    "straight": ("dist_to_target_from_standstill_m", "ax_p95_mps2", "gg_area", "off_road_events"),
    "ndst_test": (
        "curve_exit_dist_to_target_m",
        "ax_p95_mps2",
        "ax_p05_mps2",
        "ay_p95_abs_mps2",
        "gg_area",
        "mean_abs_lateral_offset_m",
        "off_road_events",
        "guard_interventions",
    ),
}


def run_drive(policy: str, run: str, out: Path, models: Path) -> dict:
    """One closed-loop drive (in a worker process: drives run in parallel)."""
    cfg = DriveConfig(policy=policy, out_dir=out / run, models_dir=models, **RUNS[run])
    result = drive(cfg)
    return result.metrics | {"session": str(result.path)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sessions", type=Path, default=Path("runs/style-sessions"))
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--out", type=Path, default=Path("runs/style-eval"))
    ap.add_argument("--skip-train", action="store_true", help="use the newest existing PBs")
    ap.add_argument("--reuse", type=Path, help="drive the PBs of this earlier results.json")
    ap.add_argument("--jobs", type=int, default=2)
    # Every personalize option; the base is the paper's PB (or --default-recipe's).
    add_config_flags(ap, PersonalizeConfig, skip=("seed",), shown_defaults={"threads": 2})
    ap.add_argument(
        "--default-recipe",
        action="store_true",
        help="train with personalize's defaults (the recipe the app uses) instead of the "
        "paper's PB plus the options given",
    )
    ap.add_argument("--seeds", default="0", help="PB training seeds, comma-separated (0)")
    ap.add_argument("--styles", default="AB", help="which PBs to train: A, B or AB (AB)")
    args = ap.parse_args()
    seeds = [int(x) for x in args.seeds.split(",")]
    styles = args.styles.upper()
    if not styles or set(styles) - set("AB"):
        raise SystemExit(f"--styles takes A, B or AB, not {args.styles!r}")
    if args.skip_train and len(seeds) > 1:
        raise SystemExit("--skip-train drives the newest PB per style: give one seed")
    policies = dict(FIXED_POLICIES)
    training = {}
    options = given(args, PersonalizeConfig)
    base = PersonalizeConfig() if args.default_recipe else PersonalizeConfig.paper()
    if args.reuse is not None:
        earlier = json.loads(args.reuse.read_text())
        seeds, training = earlier["seeds"], earlier["training"]
        options = earlier.get("pb_options") or {
            "longitudinal_scale": earlier["longitudinal_scale"],
            "head_refit": earlier["head_refit"],
            "lookahead": earlier["lookahead"],
            "retrain_all_rows": earlier.get("retrain_all_rows", False),
        }
        for row, t in training.items():
            model = Path(t["model_dir"])
            policies[row] = f"personal:{model.parent.name}/{model.name}"
        seeds = []  # nothing left to train
    for seed, style in ((seed, style) for seed in seeds for style in sorted(set(styles))):
        driver = f"style-{style.lower()}"
        row = pb_row(style, seed, seeds[0])
        if args.skip_train:
            policies[row] = f"personal:{driver}"
            continue
        # The style experiment's tables are the paper's PB plus the named options.
        cfg = replace(base, **({"threads": 2} | options | {"seed": seed}))
        r = asdict(personalize(PersonalizeJob(driver, args.sessions, args.models_dir, config=cfg)))
        policies[row] = f"personal:{driver}/{Path(r['model_dir']).name}"
        keys = ("model_dir", "best_val_loss", "best_epoch", "epochs_done", "wall_s", "history")
        training[row] = {k: r[k] for k in (*keys, "head_refit")} | {
            "model_dir": str(r["model_dir"])
        }
        print(f"{row}: {r['model_dir']} val {r['best_val_loss']:.5f} {r['wall_s']:.0f} s")
    jobs = [(name, policy, run) for run in RUNS for name, policy in policies.items()]
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
        futures = {
            (name, run): pool.submit(run_drive, policy, run, args.out, args.models_dir)
            for name, policy, run in jobs
        }
        results = {key: f.result() for key, f in futures.items()}
    table = {}
    for run, keys in KEYS.items():
        print(f"\n{run}")
        print(f"{'drive':<12}" + "".join(f"{k[:26]:>28}" for k in keys))
        for name in policies:
            m = results[(name, run)]
            source = source_of(name)
            cells = []
            for k in keys:
                v = m.get(k)
                err = relative_difference(v, results[(source, run)].get(k)) if source else None
                text = "null" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)
                cells.append(text + (f" ({err:+.0%})" if err is not None else ""))
            print(f"{name:<12}" + "".join(f"{c:>28}" for c in cells))
            table[f"{run}/{name}"] = {k: m.get(k) for k in keys} | {"session": m["session"]}
    bdm = {run: results[("BDM", run)] for run in RUNS}
    for name in (n for n in policies if source_of(n)):
        for run, key in (
            ("straight", "dist_to_target_from_standstill_m"),
            ("ndst_test", "curve_exit_dist_to_target_m"),
        ):
            src = results[(source_of(name), run)].get(key)
            pb = results[(name, run)].get(key)
            print(
                f"{name} {key}: source {src} PB {pb} rel {relative_error(pb, src)} "
                f"BDM {bdm[run].get(key)} rel {relative_error(bdm[run].get(key), src)}"
            )
    args.out.mkdir(parents=True, exist_ok=True)
    applied = replace(base, **options)
    write_json(
        args.out / "results.json",
        {
            "training": training,
            "seeds": earlier["seeds"] if args.reuse is not None else seeds,
            "reused_from": str(args.reuse) if args.reuse is not None else None,
            "pb_options": options,
            "default_recipe": args.default_recipe,
            "longitudinal_scale": applied.longitudinal_scale,
            "head_refit": applied.head_refit,
            "lookahead": applied.lookahead,
            "retrain_all_rows": applied.retrain_all_rows,
            "table": table,
        },
        indent=1,
    )


if __name__ == "__main__":
    main()
