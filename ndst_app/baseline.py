"""The baseline (BDM): its training data, scripted drives on the training tracks only, and
its training run.

One consistent standard speed policy (cruise at 20 m/s, slow for curves by the standard
curve rule), because the BDM sees no target speed: its throttle and brake labels must be a
function of the image and the speed. Around that policy the episodes vary what a fleet of
ordinary drivers varies, the acceleration, braking and jerk rates, and they add what a
perfect expert never shows: launches from standstill, starts above the cruise speed, starts
off the lane centre, and DART steering disturbances (the label stays the clean command) on
most episodes, which is what taught a prototype to recover instead of leaving the road.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from ndst_app.config import WorldConfig
from ndst_app.data.session import Session, SessionError, SessionWriter
from ndst_app.drivers.noise import CorrelatedNoise
from ndst_app.drivers.scripted import PRESETS, ScriptedDriver
from ndst_app.fileio import write_json
from ndst_app.nn.train import Progress, TrainConfig
from ndst_app.recording import StopRule, describe_world, run_drive
from ndst_app.sim.targets import ConstantTarget
from ndst_app.sim.track import load_track
from ndst_app.sim.world import World
from ndst_app.version import code_version

TRAINING_TRACKS = ("ndst-train", "circuit-train")  # never the test tracks
RECIPE_FILE = "recipe.json"


@dataclass(frozen=True)
class BaselineRecipe:
    """How the baseline data set is drawn. Every episode follows from `seed` and its index."""

    samples: int = 90000  # total control steps (the paper's BDM set had 85,910)
    episode_s: float = 60.0  # length of one episode
    cruise_mps: float = 20.0  # the standard cruise speed (the paper's goal velocity)
    launch_fraction: float = 0.35  # episodes that start from standstill
    dart_fraction: float = 0.7  # episodes with DART steering disturbances
    # Of full steering, 1 s correlation. Up to 0.07 so the drive-time test noise (0.05) sits
    # inside what the data shows; a 0.02-0.05 mix left the road once at a hairpin under 0.05.
    dart_sigma_range: tuple[float, float] = (0.03, 0.07)
    # Share of episodes on circuit-train: its 60-300 m curves teach braking and recovery, the
    # long ndst-train (550 m arcs, long straights) mostly cruising.
    circuit_fraction: float = 0.6
    accel_range: tuple[float, float] = (0.8, 1.6)  # m/s^2, varied per episode
    decel_range: tuple[float, float] = (1.5, 3.5)  # m/s^2
    jerk_range: tuple[float, float] = (1.2, 3.0)  # m/s^3
    start_offset_m: float = 1.0  # lateral start offset drawn from +-this
    seed: int = 0  # the whole data set's seed

    @property
    def episodes(self) -> int:
        return math.ceil(self.samples / (self.episode_s * WorldConfig().control_hz))


@dataclass(frozen=True)
class Episode:
    """One drawn episode of the recipe."""

    index: int  # position in the data set
    track: str  # training track name
    start_station_m: float  # where it starts
    start_offset_m: float  # lateral offset from the lane centre at the start
    start_speed_mps: float  # 0 for a launch
    accel: float  # style parameters of this episode
    decel: float
    jerk: float
    dart_sigma: float  # 0 = no disturbance
    seed: int  # driver and disturbance seed


def read_recipe(path: Path) -> BaselineRecipe:
    d = json.loads(Path(path).read_text())
    return BaselineRecipe(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def draw_episodes(recipe: BaselineRecipe) -> list[Episode]:
    rng = np.random.default_rng(recipe.seed)
    episodes = []
    for i in range(recipe.episodes):
        track = TRAINING_TRACKS[1 if rng.random() < recipe.circuit_fraction else 0]
        length = load_track(track).length_m
        launch = rng.random() < recipe.launch_fraction
        dart = rng.random() < recipe.dart_fraction
        episodes.append(
            Episode(
                index=i,
                track=track,
                start_station_m=float(rng.uniform(0, length)),
                start_offset_m=float(rng.uniform(-recipe.start_offset_m, recipe.start_offset_m)),
                start_speed_mps=0.0 if launch else float(rng.uniform(5.0, 28.0)),
                accel=float(rng.uniform(*recipe.accel_range)),
                decel=float(rng.uniform(*recipe.decel_range)),
                jerk=float(rng.uniform(*recipe.jerk_range)),
                dart_sigma=float(rng.uniform(*recipe.dart_sigma_range)) if dart else 0.0,
                seed=int(rng.integers(0, 2**31 - 1)),
            )
        )
    return episodes


def record_episode(args: tuple[Episode, BaselineRecipe, str]) -> tuple[str, int, int]:
    """Record one episode as a session; returns (path, frames, off-road events)."""
    ep, recipe, out_dir = args
    track = load_track(ep.track)
    config = WorldConfig()
    style = replace(PRESETS["standard"], accel=ep.accel, decel=ep.decel, jerk=ep.jerk)
    with World(track, config, profiles=[ConstantTarget(recipe.cruise_mps)]) as world:
        world.reset(
            0,
            station_m=ep.start_station_m,
            offset_m=track.lane_offset_m + ep.start_offset_m,
            speed_mps=ep.start_speed_mps,
        )
        driver = ScriptedDriver(track, style, config.vehicle, config.dt_s, seed=ep.seed)
        noise = (
            CorrelatedNoise(ep.dart_sigma, 1.0, config.dt_s, ep.seed + 1) if ep.dart_sigma else None
        )
        writer = SessionWriter(
            out_dir,
            "baseline",
            ep.track,
            "scripted",
            config.control_hz,
            extra={"episode": asdict(ep), "recipe_seed": recipe.seed, "autodrive": "standard"},
            session_id=f"ep{ep.index:04d}",
            **describe_world(world),
        )
        with writer:
            stop = StopRule(duration_s=recipe.episode_s, stop_off_road=True)
            s = run_drive(world, driver, stop, writer, noise)
    return str(s.path), s.frames, s.off_road_events


def generate_baseline_data(
    recipe: BaselineRecipe,
    out_dir: Path,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[tuple[str, int, int]]:
    """Record every episode of the recipe under `out_dir` (skipping ones already complete)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # The recipe travels with the data, so the model card can name it whatever trains later.
    (out_dir / RECIPE_FILE).write_text(json.dumps(asdict(recipe), indent=1) + "\n")
    todo = []
    done: list[tuple[str, int, int]] = []
    for ep in draw_episodes(recipe):
        folder = out_dir / "baseline" / f"ep{ep.index:04d}"
        if folder.exists():
            try:
                session = Session.open(folder)
                if session.meta.complete:
                    done.append((str(folder), len(session), 0))
                    continue
            except SessionError:
                pass
            # An interrupted episode is redrawn from its seed: the same data, whole.
            shutil.rmtree(folder)
        todo.append((ep, recipe, str(out_dir)))
    total = len(todo) + len(done)
    if progress:
        progress(len(done), total)
    if workers <= 1:
        results = map(record_episode, todo)
        for r in results:
            done.append(r)
            if progress:
                progress(len(done), total)
        return done
    # spawn: each worker builds its own pybullet client; nothing is shared.
    with get_context("spawn").Pool(workers) as pool:
        for r in pool.imap_unordered(record_episode, todo):
            done.append(r)
            if progress:
                progress(len(done), total)
    return done


def train_baseline(
    data_dir: Path,
    out_dir: Path,
    cfg: TrainConfig,
    recipe: BaselineRecipe | None = None,
    resume: bool = False,
    progress: Callable[[Progress], None] | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Train the BDM on every complete session under `data_dir` and write its model card."""
    from ndst_app.data.session import list_sessions
    from ndst_app.nn.dataset import load_drive_arrays, require_validation_chunks
    from ndst_app.nn.preprocess import ActionScale, InputConfig
    from ndst_app.nn.train import train_bdm

    sessions = [s for s in list_sessions(data_dir) if s.meta.complete]
    if not sessions:
        raise SessionError(f"{data_dir}: no complete sessions to train on (use --generate N)")
    input_cfg = InputConfig()
    log(f"loading {len(sessions)} sessions from {data_dir}")
    arrays = load_drive_arrays([s.path for s in sessions], input_cfg, threads=cfg.num_threads)
    require_validation_chunks(arrays, 10.0)  # load_drive_arrays' default chunk
    tracks = sorted({s.meta.track for s in sessions})
    recipe_file = Path(data_dir) / RECIPE_FILE
    if recipe is None and recipe_file.is_file():
        recipe = read_recipe(recipe_file)
    log(f"{len(arrays)} samples from tracks {', '.join(tracks)}")
    card_extra = {
        "training_data": {
            "samples": len(arrays),
            "sessions": len(sessions),
            "tracks": tracks,
            "recipe": asdict(recipe) if recipe is not None else None,
            "data_dir": str(data_dir),
        },
        "train_config": asdict(cfg),
        "code_version": code_version(),
    }
    result = train_bdm(
        arrays.images,
        arrays.speeds_mps,
        arrays.actions,
        cfg,
        Path(out_dir),
        input_cfg,
        ActionScale(),
        progress=progress,
        resume=resume,
        card_extra=card_extra,
        groups=arrays.groups,
    )
    if result.get("model_path"):
        add_to_card(Path(out_dir), {"history": result["history"], "wall_s": result["wall_s"]})
    return result


def add_to_card(model_dir: Path, metrics: dict) -> None:
    """Merge entries into a model card's `metrics` (the weights and their hash are untouched)."""
    path = Path(model_dir) / "card.json"
    card = json.loads(path.read_text())
    card.setdefault("metrics", {}).update(metrics)
    write_json(path, card, sort_keys=True)
