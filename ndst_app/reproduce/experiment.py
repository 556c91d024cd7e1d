"""The NDST experiment, stage by stage, everything inside one output folder.

Step 0: the BDM, a copy of the shipped one (or retrained with --retrain-baseline) in
  DIR/models/baseline, so the PBs' cards name a BDM that travels with the report.
Step 1: drivers A and B (scripted style-a and style-b) record on the training tracks with
  random target zones; with `driver`, that person's own sessions take B's place.
Step 2: PB1 and PB2 are trained on the frozen BDM (DIR/models/personal/...).
Test: on ndst-test at 20 m/s from 20 m/s, and on straight-10km at 30 m/s from standstill:
  the source drivers, the BDM alone, BDM + PB1 and BDM + PB2.

Nothing outside DIR is written: the real models folder and the person's sessions are only
read. A rerun into the same DIR reuses complete recordings, PBs and drives (by task key).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from ndst_app.data.session import Session, SessionError
from ndst_app.fileio import write_json
from ndst_app.nn.checkpoint import file_sha256
from ndst_app.personalize_config import PersonalizeConfig
from ndst_app.progress import EpochBars, ProgressBar
from ndst_app.reproduce.budget import Budget, style_recording
from ndst_app.reproduce.drives import DriveTask, run_tasks, time_limit_s
from ndst_app.reproduce.rows import NDST_TEST, STRAIGHT, add_derived

STYLE_A, STYLE_B = "style-a", "style-b"
TEST_TRACKS = ("ndst-test", "straight-10km")
# Display name -> (session folder name, plot colour, line style).
A_SOURCE, B_SOURCE, BDM, PB1, PB2 = "A (source)", "B (source)", "BDM", "BDM + PB1", "BDM + PB2"
LOOKS = {
    A_SOURCE: ("A-source", "#6baed6", "--"),
    PB1: ("BDM-PB1", "#08519c", "-"),
    B_SOURCE: ("B-source", "#fc9272", "--"),
    PB2: ("BDM-PB2", "#a50f15", "-"),
    BDM: ("BDM", "#333333", "-"),
}
DRIVE_ORDER = (A_SOURCE, PB1, B_SOURCE, PB2, BDM)


def style_record_tasks(
    styles: list[str], budget: Budget, sessions_dir: Path, models_dir: Path
) -> list[DriveTask]:
    """Step 1's recordings: budget.sessions_per_style scripted sessions per style, every
    style on the same roads, starts and random:SEED target sequences."""
    tasks = []
    for style in styles:
        for i in range(budget.sessions_per_style):
            track, seed, start_m = style_recording(i, budget.training_tracks)
            tasks.append(
                DriveTask(
                    key=f"record|{style}|{track}|{seed}|{start_m:g}|{budget.session_s:g}",
                    label=style,
                    track=track,
                    policy=f"scripted:{style}",
                    sessions_dir=str(sessions_dir),
                    models_dir=str(models_dir),
                    target=f"random:{seed}",
                    duration_s=budget.session_s,
                    start_station_m=start_m,
                    seed=seed,
                )
            )
    return tasks


@dataclass(frozen=True)
class TestSpec:
    """One test drive's road, target and start."""

    track: str
    target_mps: float
    start_speed_mps: float
    start_station_m: float
    distance_m: float


def tests_of(budget: Budget) -> dict[str, TestSpec]:
    # The lead's scripts: ndst-test from 20 m/s (the curve exits are the test, not the
    # launch); straight-10km from standstill at station 5 (clear of the road's very end).
    return {
        NDST_TEST: TestSpec("ndst-test", 20.0, 20.0, 0.0, budget.ndst_test_distance_m),
        STRAIGHT: TestSpec("straight-10km", 30.0, 0.0, 5.0, budget.straight_distance_m),
    }


@dataclass(frozen=True)
class ExperimentConfig:
    """What `ndst-app reproduce` was asked to do."""

    out_dir: Path  # everything is written here
    budget: Budget
    models_dir: Path = Path("models")  # read only: the shipped baseline
    sessions_dir: Path = Path("sessions")  # read only: the person's sessions (with driver)
    driver: str | None = None  # a person whose sessions take B's place
    retrain_baseline: bool = False
    jobs: int = 2  # parallel drives (spawned processes)
    seed: int = 0  # PB training seed
    threads: int = 2  # torch threads for PB training
    # PersonalizeConfig fields to change, as (name, value) pairs, over the paper's method at
    # the budget's epochs (`pb_config`); `reproduce` takes every personalize option this way.
    pb_options: tuple[tuple[str, Any], ...] = ()

    def pb_config(self) -> PersonalizeConfig:
        """The PBs' recipe: the authors' PB at the budget, with `pb_options` over it."""
        b = self.budget
        paper = PersonalizeConfig.paper(
            epochs=b.pb_epochs,
            patience_epochs=b.pb_patience,
            chunk_s=b.pb_chunk_s,
            threads=self.threads,
            seed=self.seed,
        )
        return replace(paper, **dict(self.pb_options))


def _rel(path: Path | str, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)


class Experiment:
    """The stages, each timed; `run()` does them all and returns the results dict."""

    def __init__(self, cfg: ExperimentConfig, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out_dir)
        self.models = self.out / "models"
        self.sessions = self.out / "sessions"
        self.drives_dir = self.out / "drives"
        self.state_dir = self.out / "state"
        self.timings: dict[str, float] = {}
        self.notes: list[str] = []
        self.reused = {"recordings": 0, "PBs": 0, "test drives": 0}  # from an earlier run
        self._log_file = self.out / "reproduce.log"
        self._console = log or (lambda m: print(m, file=sys.stderr, flush=True))

    # -- logging and timing ------------------------------------------------------------------
    def log(self, message: str, console: bool = True) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        with self._log_file.open("a", encoding="utf-8") as f:
            f.write(message.rstrip() + "\n")
        if console:
            self._console(message)

    @contextmanager
    def stage(self, name: str, title: str) -> Iterator[None]:
        self.log(f"== {title}")
        start = time.monotonic()
        try:
            yield
        finally:
            self.timings[name] = time.monotonic() - start
            self.log(f"   {title}: {self.timings[name]:.0f} s")

    def reuse_note(self) -> str | None:
        parts = [f"{n} {what}" for what, n in self.reused.items() if n]
        if not parts:
            return None
        return (
            f"This run reused {', '.join(parts)} from an earlier run into the same folder; "
            "the durations count only what this run did."
        )

    def _state(self, name: str) -> dict[str, Any] | None:
        path = self.state_dir / f"{name}.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def _save_state(self, name: str, value: dict[str, Any]) -> None:
        self.state_dir.mkdir(parents=True, exist_ok=True)
        write_json(self.state_dir / f"{name}.json", value, indent=1)

    # -- checks before any work --------------------------------------------------------------
    def person_sessions(self) -> tuple[list[Session], dict[str, Session]]:
        """The person's training sessions (never on a test track) and their newest own
        drive on each test track (the reference for the table), from cfg.sessions_dir."""
        from ndst_app.personalize import training_sessions

        assert self.cfg.driver is not None
        usable, _ = training_sessions(self.cfg.sessions_dir, self.cfg.driver)
        train = [s for s in usable if Path(s.meta.track).stem not in TEST_TRACKS]
        if not train:
            raise SessionError(
                f"driver '{self.cfg.driver}' has no usable session on a training track in "
                f"{self.cfg.sessions_dir} (record on ndst-train or circuit-train first)"
            )
        refs: dict[str, Session] = {}
        for s in usable:
            stem = Path(s.meta.track).stem
            if stem in TEST_TRACKS:
                refs[stem] = s  # sorted by id, which sorts by time: the newest wins
        return train, refs

    # -- step 0 ------------------------------------------------------------------------------
    def prepare_baseline(self) -> dict[str, Any]:
        target = self.models / "baseline"
        if self.cfg.retrain_baseline:
            return self._retrain_baseline(target)
        source = Path(self.cfg.models_dir) / "baseline"
        if not (source / "model.pt").is_file():
            raise SessionError(f"no shipped baseline in {source} (model.pt missing)")
        sha = file_sha256(source / "model.pt")
        if not (target / "model.pt").is_file() or file_sha256(target / "model.pt") != sha:
            target.mkdir(parents=True, exist_ok=True)
            # model.pt and card.json only: last.pt is resumable training state, 10 MB.
            for name in ("model.pt", "card.json"):
                shutil.copy2(source / name, target / name)
        return {
            "origin": "shipped",
            "source_dir": str(source),
            "dir": "models/baseline",
            "sha256": sha,
        }

    def _retrain_baseline(self, target: Path) -> dict[str, Any]:
        from ndst_app.baseline import BaselineRecipe, generate_baseline_data, train_baseline
        from ndst_app.nn.train import TrainConfig

        b = self.cfg.budget
        recipe = BaselineRecipe(samples=b.baseline_samples, seed=self.cfg.seed)
        data = self.out / "baseline-data"
        bar = ProgressBar(recipe.episodes, label="step 0: baseline data", unit=" episodes")
        episodes = generate_baseline_data(
            recipe, data, max(1, self.cfg.jobs), lambda d, n: bar.update(d)
        )
        bar.close()
        frames = sum(e[1] for e in episodes)  # whole episodes: a little over the recipe's
        cfg = TrainConfig(
            epochs=b.baseline_epochs,
            patience_epochs=4,
            val_fraction=0.1,
            seed=self.cfg.seed,
            num_threads=self.cfg.threads,
        )
        fingerprint = {"recipe": asdict(recipe), "train": asdict(cfg)}
        state = self._state("baseline")
        if not (state and state["fingerprint"] == fingerprint and (target / "model.pt").is_file()):
            bars = EpochBars("step 0: BDM")
            result = train_baseline(data, target, cfg, recipe, True, bars, log=self._quiet)
            bars.close()
            state = {
                "fingerprint": fingerprint,
                "history": result["history"],
                "best_val_loss": result["best_val_loss"],
                "wall_s": result["wall_s"],
            }
            self._save_state("baseline", state)
        return {
            "origin": "retrained",
            "dir": "models/baseline",
            "sha256": file_sha256(target / "model.pt"),
            "samples": frames,
            "epochs": b.baseline_epochs,
            "history": state["history"],
        }

    def _quiet(self, message: str) -> None:
        self.log(message, console=False)

    # -- step 1 ------------------------------------------------------------------------------
    def record_tasks(self) -> list[DriveTask]:
        styles = [STYLE_A] + ([] if self.cfg.driver else [STYLE_B])
        return style_record_tasks(styles, self.cfg.budget, self.sessions, self.models)

    def record(self) -> dict[str, list[str]]:
        """Step 1 -> session folders by style (B: the person's, with --driver)."""
        results = run_tasks(self.record_tasks(), "step 1: record", self.cfg.jobs, self.log)
        self.reused["recordings"] += sum(r["reused"] for r in results.values())
        by_style: dict[str, list[str]] = {}
        for t in self.record_tasks():
            by_style.setdefault(t.label, []).append(results[t.key]["session"])
        if self.cfg.driver:
            train, _ = self.person_sessions()
            by_style[self.cfg.driver] = [str(s.path) for s in train]
        return by_style

    # -- step 2 ------------------------------------------------------------------------------
    def train(self, recordings: dict[str, list[str]], bdm_sha: str) -> dict[str, dict[str, Any]]:
        from ndst_app.workflows.personalize import PersonalizeJob, personalize

        # reproduce is the paper's experiment: the authors' PB unless an option is asked for.
        cfg = self.cfg.pb_config()
        slots = {"PB1": STYLE_A, "PB2": self.cfg.driver or STYLE_B}
        out: dict[str, dict[str, Any]] = {}
        for slot, driver in slots.items():
            paths = recordings[driver]
            sessions_dir = Path(paths[0]).parent.parent
            ids = sorted(Path(p).name for p in paths)
            fingerprint = {
                "driver": driver,
                "sessions": ids,
                "sessions_dir": str(sessions_dir),
                "config": asdict(cfg),
                "bdm_sha256": bdm_sha,
            }
            state = self._state(slot)
            if (
                state
                and state["fingerprint"] == fingerprint
                and (self.out / state["model_dir"] / "model.pt").is_file()
            ):
                self.log(f"step 2: reusing {slot} ({state['model_dir']})")
                self.reused["PBs"] += 1
                out[slot] = state
                continue
            bars = EpochBars(f"step 2: {slot} ({driver})")
            job = PersonalizeJob(driver, sessions_dir, self.models, tuple(ids), cfg)
            result = asdict(personalize(job, bars, log=self._quiet))
            bars.close()
            if result["model_dir"] is None:
                raise SessionError(f"{slot}: training stopped before a model was saved")
            model_dir = Path(result["model_dir"])
            state = {
                "fingerprint": fingerprint,
                "driver": driver,
                "model_dir": _rel(model_dir, self.out),
                "model_id": model_dir.name,
                "samples": result["n_train"] + result["n_val"],
                "n_train": result["n_train"],
                "n_val": result["n_val"],
                "best_val_loss": result["best_val_loss"],
                "best_epoch": result["best_epoch"],
                "epochs_done": result["epochs_done"],
                "early_stopped": result["early_stopped"],
                "samples_per_s": result["samples_per_s"],
                "wall_s": result["wall_s"],
                "history": result["history"],
                "head_refit": result["head_refit"],
                "coverage_gaps": result["coverage"].get("gaps", []),
            }
            self._save_state(slot, state)
            self.log(
                f"   {slot}: best val {state['best_val_loss']:.5f} at epoch "
                f"{state['best_epoch']}, {state['samples']} samples"
            )
            out[slot] = state
        return out

    # -- test --------------------------------------------------------------------------------
    def test_tasks(self, training: dict[str, dict[str, Any]], bdm_sha: str) -> list[DriveTask]:
        b = self.cfg.budget
        policies = {
            A_SOURCE: f"scripted:{STYLE_A}",
            BDM: "baseline",
            PB1: f"personal:{training['PB1']['driver']}/{training['PB1']['model_id']}",
            PB2: f"personal:{training['PB2']['driver']}/{training['PB2']['model_id']}",
        }
        if not self.cfg.driver:
            policies[B_SOURCE] = f"scripted:{STYLE_B}"
        tasks = []
        for test, spec in tests_of(b).items():
            for name in DRIVE_ORDER:
                if name not in policies:
                    continue
                policy = policies[name]
                scripted = policy.startswith("scripted:")
                tasks.append(
                    DriveTask(
                        key=f"{test}|{policy}|{spec.distance_m:g}|bdm={bdm_sha[:16]}",
                        label=LOOKS[name][0],
                        track=spec.track,
                        policy=policy,
                        sessions_dir=str(self.drives_dir / test),
                        models_dir=str(self.models),
                        target=f"constant:{spec.target_mps:g}",
                        distance_m=spec.distance_m,
                        duration_s=time_limit_s(spec.distance_m, b.time_slack_s),
                        start_station_m=spec.start_station_m,
                        start_speed_mps=spec.start_speed_mps,
                        render=not scripted,  # a scripted driver never looks at the image
                        stall_s=b.stall_s,
                    )
                )
        return tasks

    def test(self, training: dict[str, dict[str, Any]], bdm_sha: str) -> dict[str, dict]:
        """Test drives -> {drive name: {test: {"session", "metrics"}}}."""
        tasks = self.test_tasks(training, bdm_sha)
        results = run_tasks(tasks, "test drives", self.cfg.jobs, self.log)
        self.reused["test drives"] += sum(r["reused"] for r in results.values())
        by_label = {LOOKS[n][0]: n for n in LOOKS}
        drives: dict[str, dict[str, Any]] = {}
        for t in tasks:
            test = t.key.split("|")[0]
            r = results[t.key]
            path = Path(r["session"])
            metrics = json.loads((path / "metrics.json").read_text())
            drives.setdefault(by_label[t.label], {})[test] = {
                "session": _rel(path, self.out),
                "metrics": add_derived(metrics),
                "stalled": bool(r.get("stalled")),
                "wall_s": r["wall_s"],
                "reused": r["reused"],
            }
        if self.cfg.driver:
            drives[B_SOURCE] = self._person_references()
        return drives

    def _person_references(self) -> dict[str, Any]:
        from ndst_app.analysis.metrics import session_metrics

        _, refs = self.person_sessions()
        out: dict[str, Any] = {}
        for test, spec in tests_of(self.cfg.budget).items():
            s = refs.get(spec.track)
            if s is None:
                self.notes.append(
                    f"{self.cfg.driver} has no recorded drive on {spec.track}: the table has no "
                    f"reference for PB2 on that test (record one to compare)."
                )
                out[test] = None
                continue
            out[test] = {
                "session": str(s.path),
                "metrics": add_derived(session_metrics(s)),
                "stalled": False,
            }
        return out


def recordings_summary(recordings: dict[str, list[str]], root: Path) -> dict[str, Any]:
    out = {}
    for driver, paths in recordings.items():
        sessions = [Session.open(p) for p in paths]
        out[driver] = {
            "sessions": [_rel(p, root) for p in paths],
            "samples": int(sum(len(s) for s in sessions)),
            "tracks": sorted({s.meta.track for s in sessions}),
            "duration_s": float(sum(s.meta.duration_s for s in sessions)),
        }
    return out
