"""Closed-loop evaluation of the shipped baseline; writes the results into its model card.

Drives, each recorded with `ndst-app drive` under runs/eval-baseline/:
- the BDM and the standard scripted driver, one lap each of circuit-test and ndst-test
  (tracks the BDM never saw), from standstill;
- the BDM on a lap of circuit-test with correlated steering noise (sigma 0.05) injected,
  with noise seed 3 (the card's headline drive) and seeds 1, 2, 4, 5 (how often it holds).
Drives run two at a time (each policy uses one torch thread). Then `card.json` gets
`metrics.closed_loop` and `models/baseline/MODEL_CARD.md` is rewritten.

Usage: python scripts/evaluate_baseline.py [--models-dir models] [--out runs/eval-baseline]
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from ndst_app.analysis.metrics import relative_difference
from ndst_app.workflows.drive import DriveConfig
from ndst_app.workflows.drive import drive as run_drive


def lap(track: str, policy: str, **extra) -> dict:
    return {"track": track, "policy": policy, "laps": 1, **extra}


def noisy(seed: int) -> dict:
    return lap("circuit-test", "baseline", noise_sigma=0.05, seed=seed)


DRIVES = {
    "bdm_circuit_test": lap("circuit-test", "baseline"),
    "standard_circuit_test": lap("circuit-test", "scripted:standard"),
    "bdm_circuit_test_noise": noisy(3),  # the card's headline noise drive
    **{f"bdm_circuit_test_noise_seed{seed}": noisy(seed) for seed in (1, 2, 4, 5)},
    "bdm_ndst_test": lap("ndst-test", "baseline"),
    "standard_ndst_test": lap("ndst-test", "scripted:standard"),
}
KEYS = (
    "distance_m",
    "laps_completed",
    "off_road_events",
    "mean_abs_lateral_offset_m",
    "max_abs_lateral_offset_m",
    "mean_speed_mps",
    "ay_p95_abs_mps2",
    "ax_p95_mps2",
    "ax_p05_mps2",
    "dist_to_target_from_standstill_m",
    "curve_exit_dist_to_target_m",
)


def drive(name: str, spec: dict, out: Path, models: Path) -> dict:
    """One recorded drive (workflows.drive, as `ndst-app drive`); its metrics and session."""
    cfg = DriveConfig(target_speed_mps=20.0, out_dir=out / name, models_dir=models, **spec)
    result = run_drive(cfg)
    metrics = result.metrics
    print(f"{name}: " + ", ".join(f"{k}={metrics.get(k)}" for k in KEYS[:7]), flush=True)
    return {k: metrics.get(k) for k in KEYS} | {"session": str(result.path)}


def _cell(v) -> str:
    return "null" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)


def card_markdown(card: dict) -> str:
    data = card.get("training_data", {})
    recipe = data.get("recipe") or {}
    hist = card.get("metrics", {}).get("history", [])
    loop = card.get("metrics", {}).get("closed_loop", {})
    inp = card["input_config"]
    lines = [
        "# Shipped baseline (BDM)",
        "",
        "PilotNet-like Baseline Driving Model as the NDST authors structured it: five conv layers "
        "(24/36/64 5x5 stride 2, 64/64 3x3 same), image path Dense 100, speed/40 -> Dense 50, "
        "Dense 50 -> 10 -> 3 (steering, throttle, brake).",
        "",
        f"- weights: `model.pt` (state_dict, `torch.load(weights_only=True)`), "
        f"sha256 `{card.get('weights_sha256', '')[:16]}...`",
        f"- input: rows {inp['crop_top_px']}-{inp['crop_bottom_px']} of the 320x160 camera, "
        f"resized to {inp['width_px']}x{inp['height_px']}; targets scaled {card['action_scale']}",
        f"- code version: `{card.get('code_version')}`",
        f"- data: {data.get('samples')} samples, {data.get('sessions')} episodes on "
        f"{', '.join(data.get('tracks', []))} (never the test tracks); recipe seed "
        f"{recipe.get('seed')}, cruise {recipe.get('cruise_mps')} m/s, launches "
        f"{recipe.get('launch_fraction')}, DART {recipe.get('dart_fraction')} of episodes at "
        f"sigma {recipe.get('dart_sigma_range')}; regenerate with "
        "`ndst-app train-baseline --generate 90000 --out DIR`",
        "",
        "## Training",
        "",
        "| epoch | train loss | val loss |",
        "| --- | --- | --- |",
    ]
    for i, h in enumerate(hist, 1):
        lines.append(f"| {i} | {h['train_loss']:.5f} | {h['val_loss']:.5f} |")
    lines += ["", "## Closed loop (from `scripts/evaluate_baseline.py`)", ""]
    if loop:
        lines += ["| drive | " + " | ".join(KEYS) + " |", "| --- |" + " --- |" * len(KEYS)]
        for name, m in loop.items():
            cells = [_cell(m.get(k)) for k in KEYS]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Personalized Blocks trained on this BDM (the style experiment) are measured in "
        "[docs/results.md](../../docs/results.md).",
    ]
    notes = card.get("metrics", {}).get("notes", [])
    if notes:
        lines += ["", "## Known shortcomings", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


DEFAULT_LABEL = (
    "Default: the authors' scaling, output layer refit, drives on stored frames (seeds 0, 1, 2)"
)
STYLE_HEADLINES = (
    ("straight", "dist_to_target_from_standstill_m"),
    ("ndst_test", "curve_exit_dist_to_target_m"),
)


def style_markdown(runs: dict) -> list[str]:
    """The style-transfer tables of docs/results.md (scripts/style_card.py writes them)."""
    lines = [
        "Measured by `scripts/evaluate_styles.py`, written here by `scripts/style_card.py`.",
        "",
    ]
    lines += [
        "PBs trained on 42,000 samples each of scripted style-a and style-b (7 x 300 s on the "
        "training tracks, `scripts/record_styles.py`), driven on straight-10km from standstill "
        "at a 30 m/s target (distance to 95 % of it) and on the first 6 km of ndst-test at "
        "20 m/s (median distance from a curve exit back to the target). The difference "
        'from the source driver in brackets (+ = longer); null = never reached. "Drives on '
        'stored frames": the driver JPEG round-trips each camera frame as the sessions store '
        'it, so the networks drive on what they trained on; tables marked "Before drives saw '
        'stored frames" fed them the raw render.',
        "",
    ]
    # The default first, then the options, then the superseded runs; alphabetical within each,
    # so the order does not depend on which run was merged last.
    labels = sorted(
        runs, key=lambda label: (label.startswith("Before"), label != DEFAULT_LABEL, label)
    )
    for label in labels:
        summary = runs[label]
        lines += [
            f"**{label}**",
            "",
            "| drive | straight: to 30 m/s (m) | ndst-test: curve exit (m) | off-road |",
            "| --- | --- | --- | --- |",
        ]
        names = list(dict.fromkeys(k.split("/")[1] for k in summary))
        # Per style (the last letter of `A (source)`'s or `BDM+PB-A seed 1`'s first word): the
        # source, then its PBs, the first seed first.
        order = sorted(
            (n for n in names if n != "BDM"),
            key=lambda n: (n.split(" ")[0][-1], n.startswith("BDM"), " seed " in n, n),
        )
        for name in order + ["BDM"]:
            cells, off = [], 0
            for run, key in STYLE_HEADLINES:
                c = summary[f"{run}/{name}/{key}"]
                v = "null" if c["value"] is None else f"{c['value']:.0f}"
                if name.startswith("BDM+PB-"):
                    source = summary[f"{run}/{name.split(' ')[0][-1]} (source)/{key}"]["value"]
                    diff = relative_difference(c["value"], source)
                    v += "" if diff is None else f" ({diff:+.0%})"
                cells.append(v)
                off += c["off_road_events"] or 0
            lines.append(f"| {name} | {cells[0]} | {cells[1]} | {off} |")
        lines.append("")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--out", type=Path, default=Path("runs/eval-baseline"))
    ap.add_argument("--only", nargs="*", help="a subset of the drives")
    ap.add_argument("--jobs", type=int, default=2, help="drives at once (2)")
    args = ap.parse_args()
    names = [n for n in DRIVES if not args.only or n in args.only]
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
        futures = {n: pool.submit(drive, n, DRIVES[n], args.out, args.models_dir) for n in names}
        results = {n: f.result() for n, f in futures.items()}
    card_path = args.models_dir / "baseline" / "card.json"
    card = json.loads(card_path.read_text())
    card.setdefault("metrics", {}).setdefault("closed_loop", {}).update(results)
    card_path.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    (args.models_dir / "baseline" / "MODEL_CARD.md").write_text(card_markdown(card))


if __name__ == "__main__":
    main()
