"""The product's promise, measured: a 5-minute take -> Personalize with the app's defaults ->
the autopilot with PB on drives like its driver, on roads the PB has not seen.

For each driver spec (a keyboard persona, `persona:calm`, or a scripted style, `style-a`)
and each seed:
1. the take: 300 s on circuit-train, guided (`--take guided`: the guided programme, seed =
   the seed), free (`--take free`: a set speed of 20 m/s, and the driver makes one stop of
   their own at 120 s, holding it 4 s while the set speed stays 20), or `random`;
2. personalize with the app's defaults (`PersonalizeConfig.app(seed=seed)`);
3. from standstill, the driver itself, the BDM alone and BDM + PB drive straight-10km (30 m/s,
   4 km), ndst-test (20 m/s, 6 km: four curve exits), circuit-test (18 m/s, one lap) and
   sbend-test (18 m/s, one lap of S-bends);
4. the table: per drive the launch, off-road events, max speed, the highest speed above the
   target, distance from standstill to the target, curve-exit distance, and per PB the checks
   of the issue (launches, 0 off-road, max speed within 10 % of the driver's, both distances
   within 25 % of the driver's, the BDM farther). Written to OUT/results.json and
   OUT/results.md.

Usage: python scripts/evaluate_personas.py [--drivers "persona:calm;persona:sporty"]
       [--take guided|free|random] [--seeds 0,1,2] [--out runs/persona-eval] [--jobs 2]
       [--models-dir models] [--duration 300] [--sessions 1] [--recipe balance_strength=0.5]
       [--reference runs/an-earlier-run]

`--recipe` changes PersonalizeConfig fields from the app's defaults (to compare a recipe);
`--sessions N` records each take as N sessions of duration / N (a person's several sittings);
`--reference` takes the BDM's and the drivers' own drives from an earlier run's results.json
instead of driving them again (they do not depend on the PB). Takes and PBs already in OUT
and the models folder are used again when they were made the same way.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any

from ndst_app.analysis.metrics import relative_error
from ndst_app.workflows.drive import DriveConfig, drive

TAKE_TRACK = "circuit-train"  # the default track of a take (--take-track)
ROADS: dict[str, dict[str, Any]] = {
    "straight": {
        "track": "straight-10km",
        "target_speed_mps": 30.0,
        "distance_m": 4000.0,
        "start_station_m": 5.0,
    },
    "ndst_test": {"track": "ndst-test", "target_speed_mps": 20.0, "distance_m": 6000.0},
    "circuit_test": {"track": "circuit-test", "target_speed_mps": 18.0, "laps": 1},
    # S-bends that reverse from one direction into the other; no model trained on them.
    "sbend_test": {"track": "sbend-test", "target_speed_mps": 18.0, "laps": 1},
    # Hairpins of 35-40 m, tighter than any curve of a training track (60 m); open, 2.6 km.
    "hairpin_test": {"track": "hairpin-test", "target_speed_mps": 18.0, "distance_m": 2500.0},
}
KEYS = (
    "distance_m",
    "off_road_events",
    "max_speed_mps",
    "mean_speed_mps",
    "ay_p95_abs_mps2",
    "dist_to_target_from_standstill_m",
    "curve_exit_dist_to_target_m",
    "guard_interventions",
)
# The two measures; each is checked on every road where the driver's own drive has it.
MEASURES = ("dist_to_target_from_standstill_m", "curve_exit_dist_to_target_m")
FREE_STOP_AT_S = 120.0  # the free take's own stop
FREE_STOP_HOLD_S = 4.0


def driver_name(spec: str, take: str, seed: int, parts: int = 1) -> str:
    short = re.sub(r"[^A-Za-z0-9_.-]+", "-", spec.replace("persona:", "p-"))[:40].strip("-.")
    return f"eval-{short}-{take}{parts if parts > 1 else ''}-s{seed}"


class OwnStop:
    """Wraps a driver: at `at_s` it stops of its own accord and stands `hold_s` while the
    set speed (what the session records) stays as it is: a person stopping freely."""

    def __init__(self, driver, at_s: float, hold_s: float) -> None:
        self.driver, self.at_s, self.hold_s = driver, at_s, hold_s
        self.reset()

    def reset(self) -> None:
        self.driver.reset()
        self._stood_since: float | None = None
        self._done = False

    def describe(self) -> dict:
        return self.driver.describe() | {"own_stop_at_s": self.at_s, "own_stop_hold_s": self.hold_s}

    def act(self, obs):
        if not self._done and obs.t_s >= self.at_s:
            if obs.speed_mps < 0.1:
                self._stood_since = obs.t_s if self._stood_since is None else self._stood_since
                self._done = obs.t_s - self._stood_since >= self.hold_s
            return self.driver.act(replace(obs, target_speed_mps=0.0))
        return self.driver.act(obs)


def record_take(
    spec: str,
    take: str,
    seed: int,
    sessions: Path,
    duration_s: float,
    take_track: str = TAKE_TRACK,
    parts: int = 1,
) -> list[str]:
    """The driver's take on `take_track`, in `parts` sessions of duration_s / parts each (a
    person who drives their five minutes in several sittings; part i > 0 follows programme
    and driver seed seed + 1000 i); returns the session folders. Complete sessions of this
    driver already in `sessions` are used again (a rerun after a crash records nothing)."""
    from ndst_app.data.session import list_sessions

    name = driver_name(spec, take, seed, parts)
    done = [str(t.path) for t in list_sessions(sessions, name) if t.meta.complete]
    return done + [
        _record_part(spec, take, seed + 1000 * i, sessions, duration_s / parts, take_track, name)
        for i in range(len(done), parts)
    ]


def _record_part(
    spec: str, take: str, seed: int, sessions: Path, duration_s: float, take_track: str, name: str
) -> str:
    from ndst_app.policies import make_driver, parse_policy
    from ndst_app.recording import StopRule, record_headless
    from ndst_app.sim.targets import parse_target_profile
    from ndst_app.sim.track import load_track

    track = load_track(take_track)
    profile_spec = {"guided": f"guided:{seed}", "random": f"random:{seed}", "free": None}[take]
    profile = parse_target_profile(profile_spec, track, 20.0 if take == "free" else None)
    policy = parse_policy(f"scripted:{spec}")

    def make(config):
        driver, _ = make_driver(policy, Path("models"), track, config, seed)
        if take == "free":
            driver = OwnStop(driver, FREE_STOP_AT_S, FREE_STOP_HOLD_S)
        return driver, None

    extra = {
        "autodrive": spec,
        "target_profile": profile_spec or "constant:20",
        "seed": seed,
        "take": take,
    }
    summary = record_headless(
        track,
        take_track,
        profile,
        StopRule(duration_s=duration_s),
        make,
        sessions,
        name,
        "scripted",
        extra,
    )
    return str(summary.path)


def recipe(seed: int, changes: dict[str, Any]):
    """The app's Personalize config for `seed`, with `changes` (--recipe) applied."""
    from ndst_app.personalize_config import PersonalizeConfig

    return PersonalizeConfig.app(seed=seed, **changes)


def parse_recipe(text: str) -> dict[str, Any]:
    """`k=v,k=v` -> PersonalizeConfig field changes, typed like the fields' defaults."""
    from ndst_app.personalize_config import PersonalizeConfig

    defaults = asdict(PersonalizeConfig())
    known = {f.name for f in fields(PersonalizeConfig)}
    out: dict[str, Any] = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        if key not in known:
            raise SystemExit(f"--recipe: unknown field {key!r}; known: {', '.join(sorted(known))}")
        kind = type(defaults[key])
        out[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return out


def train(
    spec: str,
    take: str,
    seed: int,
    sessions: Path,
    models: Path,
    changes: dict[str, Any],
    parts: int = 1,
) -> dict[str, Any]:
    from ndst_app.workflows.personalize import PersonalizeJob, personalize

    config = recipe(seed, changes)
    name = driver_name(spec, take, seed, parts)
    reused = trained_on_take(name, sessions, models, asdict(config))
    if reused is not None:
        return reused
    t0 = time.perf_counter()
    r = personalize(
        PersonalizeJob(name, sessions, models, config=config),
        log=lambda m: None,
    )
    return {
        "model_dir": str(r.model_dir),
        "wall_s": time.perf_counter() - t0,
        "best_epoch": r.best_epoch,
        "best_val_loss": r.best_val_loss,
        "coverage_gaps": r.coverage.get("gaps"),
    }


def trained_on_take(
    driver: str, sessions: Path, models: Path, config: dict[str, Any]
) -> dict[str, Any] | None:
    """The newest complete PB of `driver` trained on exactly its takes in `sessions` with
    `config` (a rerun after a crash trains nothing again), or None. A field its card lacks
    (a model older than the field) had the field's default."""
    from ndst_app.data.session import list_sessions
    from ndst_app.personalize_config import PersonalizeConfig

    defaults = asdict(PersonalizeConfig())

    takes = sorted(t.meta.session_id for t in list_sessions(sessions, driver) if t.meta.complete)
    folder = models / "personal" / driver
    for model in sorted(folder.glob("*/card.json"), reverse=True) if folder.is_dir() else []:
        card = json.loads(model.read_text())
        made = {**defaults, **(card.get("personalize_config") or {})}
        same = all(made.get(k) == v for k, v in config.items() if k != "threads")
        if same and sorted(card.get("training_data", {}).get("sessions", [])) == takes:
            return {
                "model_dir": str(model.parent),
                "wall_s": None,  # trained by an earlier run
                "best_epoch": (card.get("metrics") or {}).get("best_epoch"),
                "best_val_loss": (card.get("metrics") or {}).get("best_val_loss"),
                "coverage_gaps": card.get("coverage", {}).get("gaps"),
                "reused": True,
            }
    return None


def run_drive(
    policy: str, road: str, out: Path, models: Path, max_m: float | None = None, seed: int = 0
) -> dict[str, Any]:
    """One drive of `policy` on `road` (`seed`: the driver's noise; the references are 0)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cfg = DriveConfig(
        policy=policy, out_dir=out / road, models_dir=models, seed=seed, **ROADS[road]
    )
    if max_m is not None:  # a quick look at the plumbing, not a result
        cfg = replace(cfg, laps=None, distance_m=min(max_m, cfg.distance_m or max_m))
    r = drive(cfg)
    m = {k: r.metrics.get(k) for k in KEYS}
    m["guard_rules"] = {k: v for k, v in (r.metrics.get("guard_rules") or {}).items() if v}
    m["max_over_target_mps"] = over_target(r.path)
    m["session"] = str(r.path)
    return m


def over_target(path: Path) -> float:
    """The highest speed above the target in a drive, m/s (0 if it never went above)."""
    from ndst_app.data.session import Session

    s = Session.open(path)
    v, t = s.column("speed_mps"), s.column("target_speed_mps")
    return float(max(0.0, (v - t).max())) if len(v) else 0.0


def checks(pb: dict, src: dict, bdm: dict) -> dict[str, Any]:
    """The issue's checks of one PB drive against its driver's and the BDM's on that road."""
    max_err = relative_error(pb.get("max_speed_mps"), src.get("max_speed_mps"))
    measures = {}
    for key in MEASURES:
        if src.get(key) is None:  # the driver never showed it here: nothing to match
            continue
        err = relative_error(pb.get(key), src.get(key))
        bdm_err = relative_error(bdm.get(key), src.get(key))
        measures[key] = {
            "rel_error": err,
            "within_25": err is not None and err <= 0.25,
            "bdm_rel_error": bdm_err,
            "bdm_farther": err is not None and (bdm_err is None or bdm_err > err),
        }
    return {
        "launches": (pb.get("distance_m") or 0) > 50,
        "on_road": pb.get("off_road_events") == 0,
        "max_speed_rel": max_err,
        "max_speed_ok": max_err is not None and max_err <= 0.10,
        "measures": measures,
        "over_target_ok": pb["max_over_target_mps"] <= max(src["max_over_target_mps"], 0.0) + 1.0,
    }


def wall(t: dict[str, Any]) -> str:
    return "trained earlier" if t["wall_s"] is None else f"{t['wall_s']:.0f} s"


def fmt(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--drivers", default="persona:calm;persona:sporty", help="; between specs")
    ap.add_argument("--take", choices=("guided", "free", "random"), default="guided")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", type=Path, default=Path("runs/persona-eval"))
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--duration", type=float, default=300.0, help="take length, s (300)")
    ap.add_argument("--sessions", type=int, default=1, help="record the take in N sessions (1)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--take-track", default=TAKE_TRACK, help=f"track of the takes ({TAKE_TRACK})")
    ap.add_argument("--roads", default=",".join(ROADS), help="roads to drive, comma-separated")
    ap.add_argument("--max-distance", type=float, help="cut every drive to M metres (a check)")
    ap.add_argument("--recipe", default="", help="PersonalizeConfig changes, k=v,k=v")
    ap.add_argument("--reference", type=Path, help="an earlier run: its BDM and driver drives")
    args = ap.parse_args()
    changes = parse_recipe(args.recipe)
    reference = {}
    if args.reference is not None:
        reference = json.loads((args.reference / "results.json").read_text())["drives"]
    specs = [s for s in args.drivers.split(";") if s]
    roads = [r for r in args.roads.split(",") if r]
    if unknown := sorted(set(roads) - set(ROADS)):
        ap.error(f"--roads: unknown {unknown}; known: {', '.join(ROADS)}")
    seeds = [int(x) for x in args.seeds.split(",")]
    sessions = args.out / "sessions"
    args.out.mkdir(parents=True, exist_ok=True)
    pairs = [(spec, seed) for spec in specs for seed in seeds]
    with ProcessPoolExecutor(args.jobs) as pool:
        takes = {
            (spec, seed): pool.submit(
                record_take,
                spec,
                args.take,
                seed,
                sessions,
                args.duration,
                args.take_track,
                args.sessions,
            )
            for spec, seed in pairs
        }
        takes = {k: f.result() for k, f in takes.items()}
        print(f"takes recorded: {len(takes)}", flush=True)
        trained = {
            (spec, seed): pool.submit(
                train, spec, args.take, seed, sessions, args.models_dir, changes, args.sessions
            )
            for spec, seed in pairs
        }
        trained = {k: f.result() for k, f in trained.items()}
        print(
            "trained: " + ", ".join(f"{p}: {wall(t)}" for p, t in trained.items()),
            flush=True,
        )
        jobs: dict[tuple[str, str], Any] = {}
        reused: dict[str, Any] = {}
        for road in roads:
            for name, policy in [("BDM", "baseline"), *((s, f"scripted:{s}") for s in specs)]:
                if f"{name}|{road}" in reference:
                    reused[f"{name}|{road}"] = reference[f"{name}|{road}"]
                    continue
                jobs[(name, road)] = pool.submit(
                    run_drive, policy, road, args.out, args.models_dir, args.max_distance
                )
            for (spec, seed), t in trained.items():
                model = Path(t["model_dir"])
                policy = f"personal:{model.parent.name}/{model.name}"
                jobs[(f"PB {spec} s{seed}", road)] = pool.submit(
                    run_drive, policy, road, args.out, args.models_dir, args.max_distance
                )
        results = reused | {f"{k[0]}|{k[1]}": f.result() for k, f in jobs.items()}
    lines = [
        f"# Drivers from a {args.duration / 60:g}-minute {args.take} take on {args.take_track} "
        + (f"in {args.sessions} sessions " if args.sessions > 1 else "")
        + (f"(app defaults, with {args.recipe})" if changes else "(app defaults)"),
        "",
    ]
    verdicts: dict[str, Any] = {}
    for road in roads:
        lines += [
            f"## {road} ({ROADS[road]['track']}, target "
            f"{ROADS[road]['target_speed_mps']:g} m/s, from standstill)",
            "",
            "| drive | " + " | ".join(KEYS[1:]) + " | max over target | guard rules |",
            "|---" * (len(KEYS) + 2) + "|",
        ]
        rows = ["BDM", *specs, *[f"PB {spec} s{seed}" for spec, seed in pairs]]
        for row in rows:
            m = results[f"{row}|{road}"]
            rules = ", ".join(f"{k} {v}" for k, v in m["guard_rules"].items())
            lines.append(
                f"| {row} | "
                + " | ".join(fmt(m.get(k)) for k in KEYS[1:])
                + f" | {fmt(m['max_over_target_mps'])} | {rules} |"
            )
        lines.append("")
        for spec, seed in pairs:
            c = checks(
                results[f"PB {spec} s{seed}|{road}"],
                results[f"{spec}|{road}"],
                results[f"BDM|{road}"],
            )
            verdicts[f"{spec} s{seed}|{road}"] = c
            lines.append(
                f"- PB {spec} s{seed}: launches {fmt(c['launches'])}, on the road "
                f"{fmt(c['on_road'])}, max speed {fmt(c['max_speed_rel'])} rel "
                f"({fmt(c['max_speed_ok'])}), "
                + "".join(
                    f"{k} {fmt(m['rel_error'])} rel ({fmt(m['within_25'])}; BDM "
                    f"{fmt(m['bdm_rel_error'])}, farther {fmt(m['bdm_farther'])}), "
                    for k, m in c["measures"].items()
                )
                + f"over target ok {fmt(c['over_target_ok'])}"
            )
        lines.append("")
    lines += ["## Training", ""]
    for (spec, seed), t in trained.items():
        lines.append(
            f"- {spec} s{seed}: {wall(t)}, best epoch {t['best_epoch']}, "
            f"coverage gaps: {t['coverage_gaps'] or 'none'}"
        )
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    (args.out / "results.json").write_text(
        json.dumps(
            {
                "take": args.take,
                "take_track": args.take_track,
                "sessions_per_take": args.sessions,
                "recipe": changes,
                "reference": str(args.reference) if args.reference else None,
                "drivers": specs,
                "seeds": seeds,
                "roads": ROADS,
                "takes": {f"{k[0]} s{k[1]}": v for k, v in takes.items()},
                "training": {f"{k[0]} s{k[1]}": v for k, v in trained.items()},
                "drives": results,
                "checks": verdicts,
            },
            indent=1,
            default=str,
        )
        + "\n"
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
