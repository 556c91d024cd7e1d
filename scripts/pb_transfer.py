"""How well a PB imitates its driver, open loop, on a road it has not seen.

The closed-loop drives of `evaluate_personas.py` take minutes each; this asks the quicker
question underneath them: fed the driver's own frames and states from a drive on another
road (the driver's session there), how far are the PB's pedal and steering from the
driver's labels (the same intended labels personalize trains on), and how far is the BDM
alone? A PB that only learnt its take's road is close there and far here.

Usage: python scripts/pb_transfer.py --model models/personal/<driver>/<id>
       --session runs/x/ndst_test/scripted-style-b/<id> [--session ...]
   or: python scripts/pb_transfer.py --train DRIVER --sessions-dir DIR [--recipe k=v,...]
       --models-dir DIR --session ...   (personalize with the app's defaults and the recipe's
       changes first, then measure that PB)
Prints, per session, the mean absolute error of the signed pedal (throttle - brake) and of
the steering for the PB and for the BDM, the PB's mean pedal against the driver's, and the
mean pedals per situation (speed error x the sharpest curve in the look-ahead input) and, more
than 5 m/s under the target, per speed band (`by_speed`: where a launch shows its pedal).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def evaluate(model_dir: Path, session_dir: Path) -> dict[str, float]:
    import torch

    from ndst_app.analysis.training_rows import training_rows
    from ndst_app.data.session import Session
    from ndst_app.nn.checkpoint import load_bdm, load_pb
    from ndst_app.nn.dataset import load_drive_arrays, usable_rows
    from ndst_app.nn.preprocess import ActionScale, InputConfig
    from ndst_app.nn.train import compute_features
    from ndst_app.personalize import lookahead_inputs
    from ndst_app.personalize_config import PersonalizeConfig
    from ndst_app.sim.lookahead import LookaheadConfig

    pb, card = load_pb(model_dir)
    bdm, bdm_card = load_bdm(model_dir.parents[2] / "baseline")
    recipe = PersonalizeConfig(**{**card.get("personalize_config", {}), "threads": 1})
    session = Session.open(session_dir)
    arrays = load_drive_arrays([session_dir], InputConfig.from_dict(bdm_card["input_config"]))
    rows = training_rows(session, recipe.intent)
    pick = usable_rows(session)
    pedal = rows.throttle[pick] - rows.brake[pick]
    steering = session.column("steering")[pick]
    target = rows.target_mps[pick].astype(np.float32)
    bdm_act, feats = compute_features(bdm, arrays.images, arrays.speeds_mps)
    ahead = None
    if card.get("lookahead"):
        cfg = LookaheadConfig.from_dict(card["lookahead"])
        ahead = lookahead_inputs(
            [session], arrays.session_rows, arrays.stations_m, cfg, arrays.speeds_mps
        )
    speeds = arrays.speeds_mps.astype(np.float32)
    with torch.inference_mode():
        out = pb(
            torch.from_numpy(bdm_act),
            torch.from_numpy(feats.astype(np.float32)),
            torch.from_numpy(speeds),
            torch.from_numpy(target - speeds),
            None if ahead is None else torch.from_numpy(ahead),
        ).numpy()
    pb_raw = ActionScale.from_dict(card["action_scale"]).unscale(out)
    bdm_raw = ActionScale.from_dict(bdm_card["action_scale"]).unscale(bdm_act)
    pb_pedal = np.clip(pb_raw[:, 1], 0, 1) - np.clip(pb_raw[:, 2], 0, 1)
    bdm_pedal = np.clip(bdm_raw[:, 1], 0, 1) - np.clip(bdm_raw[:, 2], 0, 1)
    ahead_max = ahead.max(axis=1) if ahead is not None else np.zeros(len(pedal))
    return {
        "by_situation": by_situation(target - speeds, ahead_max, pedal, pb_pedal, bdm_pedal),
        "by_speed": by_speed(speeds, target - speeds, pedal, pb_pedal),
        "rows": int(len(pedal)),
        "pb_pedal_mae": float(np.mean(np.abs(pb_pedal - pedal))),
        "bdm_pedal_mae": float(np.mean(np.abs(bdm_pedal - pedal))),
        "pb_steering_mae": float(np.mean(np.abs(pb_raw[:, 0] - steering))),
        "bdm_steering_mae": float(np.mean(np.abs(bdm_raw[:, 0] - steering))),
        "driver_pedal_mean": float(np.mean(pedal)),
        "pb_pedal_mean": float(np.mean(pb_pedal)),
    }


# Speed error (target - speed, m/s) and the look-ahead input's largest value (the sharpest
# curve within its horizon, x its scale: 0 straight, 0.36 a 550 m arc, 0.67 a 300 m curve).
ERROR_EDGES = (-1.0, -0.2, 0.2, 1.0, 3.0)
AHEAD_EDGES = (0.2, 0.6)


def by_situation(
    speed_error: np.ndarray,
    ahead_max: np.ndarray,
    pedal: np.ndarray,
    pb_pedal: np.ndarray,
    bdm_pedal: np.ndarray,
    min_rows: int = 20,
) -> list[dict[str, float]]:
    """The mean pedal of the driver, the PB and the BDM per (speed error, road ahead) cell:
    where a PB's open-loop error comes from."""
    e = np.digitize(speed_error, ERROR_EDGES)
    a = np.digitize(ahead_max, AHEAD_EDGES)
    lo_e, hi_e = (-np.inf, *ERROR_EDGES), (*ERROR_EDGES, np.inf)
    lo_a, hi_a = (0.0, *AHEAD_EDGES), (*AHEAD_EDGES, np.inf)
    cells = []
    for i in range(len(ERROR_EDGES) + 1):
        for j in range(len(AHEAD_EDGES) + 1):
            keys = {"speed_error_mps": [lo_e[i], hi_e[i]], "ahead": [lo_a[j], hi_a[j]]}
            pedals = {"driver_pedal": pedal, "pb_pedal": pb_pedal, "bdm_pedal": bdm_pedal}
            cells += _cell((e == i) & (a == j), min_rows, keys, pedals)
    return cells


def _cell(
    m: np.ndarray, min_rows: int, keys: dict[str, list[float]], pedals: dict[str, np.ndarray]
) -> list[dict]:
    """One table cell (the rows in `m`: its mean pedals), or none when it has too few rows."""
    n = int(np.count_nonzero(m))
    if n < min_rows:
        return []
    cell: dict = {k: [float(x) for x in v] for k, v in keys.items()}
    return [{**cell, "rows": n, **{k: float(v[m].mean()) for k, v in pedals.items()}}]


SPEED_EDGES = (2.0, 6.0, 12.0, 18.0, 24.0, 28.0)
FAR_UNDER_MPS = 5.0  # more than this under the target: accelerating if the road allows


def by_speed(
    speeds: np.ndarray,
    speed_error: np.ndarray,
    pedal: np.ndarray,
    pb_pedal: np.ndarray,
    min_rows: int = 10,
) -> list[dict[str, float]]:
    """The driver's and the PB's mean pedal per speed band, more than `FAR_UNDER_MPS` under
    the target: a launch, where a driver who holds the throttle shows it at every speed."""
    band = np.digitize(speeds, SPEED_EDGES)
    lo, hi = (0.0, *SPEED_EDGES), (*SPEED_EDGES, np.inf)
    out = []
    for i in range(len(SPEED_EDGES) + 1):
        m = (band == i) & (speed_error > FAR_UNDER_MPS)
        pedals = {"driver_pedal": pedal, "pb_pedal": pb_pedal}
        out += _cell(m, min_rows, {"speed_mps": [lo[i], hi[i]]}, pedals)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", type=Path, help="a PB folder (models/personal/...)")
    ap.add_argument("--session", type=Path, action="append", required=True)
    ap.add_argument("--train", metavar="DRIVER", help="personalize this driver first")
    ap.add_argument("--sessions-dir", type=Path, default=Path("sessions"))
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--recipe", default="", help="PersonalizeConfig changes, k=v,k=v")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    model = args.model
    if args.train:
        from evaluate_personas import parse_recipe, recipe

        from ndst_app.personalize import personalize

        cfg = recipe(args.seed, parse_recipe(args.recipe))
        r = personalize(args.train, args.sessions_dir, args.models_dir, cfg, log=lambda m: None)
        model = Path(r["model_dir"])
        print(
            json.dumps({"model": str(model), "recipe": args.recipe, "best_epoch": r["best_epoch"]})
        )
    if model is None:
        ap.error("give --model or --train")
    for s in args.session:
        print(json.dumps({"session": str(s), **evaluate(model, s)}))


if __name__ == "__main__":
    main()
