"""`ndst-app bench`: speed figures for the simulator, the renderer and the networks.

Figures, not pass/fail: speed targets are checked by reading these, never by timed tests.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from ndst_app.config import WorldConfig
from ndst_app.types import Control


def _time_us(fn: Callable[[], object], n: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def bench_physics(n: int = 20000) -> dict[str, float]:
    from ndst_app.config import VehicleConfig
    from ndst_app.sim import vehicle

    cfg = VehicleConfig()
    state = vehicle.initial_state(0.0, 0.0, 0.0, 20.0)
    u = Control(0.1, 0.3, 0.0)

    def one() -> None:
        nonlocal state
        state = vehicle.step(cfg, state, u, 0.005)

    return {"physics_step_us": _time_us(one, n)}


def bench_lookahead(track_name: str, n: int = 2000) -> dict[str, float]:
    """The look-ahead PB option's extra work per control step (its input from the map)."""
    from ndst_app.sim.lookahead import LookaheadConfig, curvature_lookahead
    from ndst_app.sim.track import load_track

    track, cfg = load_track(track_name), LookaheadConfig()
    station = iter(range(10**9))
    return {
        "lookahead_input_us": _time_us(lambda: curvature_lookahead(track, next(station), cfg), n)
    }


def bench_frame_codec(track_name: str, n: int = 500) -> dict[str, float]:
    """The neural driver's JPEG round trip per step (`as_stored`, so it sees training frames)."""
    from ndst_app.data.session import as_stored
    from ndst_app.sim.track import load_track
    from ndst_app.sim.world import World

    with World(load_track(track_name)) as world:
        frame = world.observe().image
    return {"as_stored_frame_us": _time_us(lambda: as_stored(frame), n)}


def bench_recording(track_name: str, seconds: float) -> dict[str, float]:
    """The `record` loop: physics, 320x160 render, scripted driver, JPEG + CSV writes."""
    from ndst_app.data.session import SessionWriter
    from ndst_app.drivers.scripted import PRESETS, ScriptedDriver
    from ndst_app.recording import StopRule, run_drive
    from ndst_app.sim.track import load_track
    from ndst_app.sim.world import World

    track = load_track(track_name)
    config = WorldConfig()
    with World(track, config) as world, tempfile.TemporaryDirectory() as tmp:
        driver = ScriptedDriver(track, PRESETS["standard"], config.vehicle, config.dt_s)
        writer = SessionWriter(tmp, "bench", track.name, "scripted", config.control_hz)
        t0 = time.perf_counter()
        summary = run_drive(world, driver, StopRule(duration_s=seconds), writer)
        wall = time.perf_counter() - t0
    steps_per_s = summary.frames / wall
    return {
        "record_steps_per_s": steps_per_s,
        "record_realtime_factor": steps_per_s / config.control_hz,
        "record_ms_per_step": 1000.0 / steps_per_s,
    }


# The recipe the app is about to make its default; the bench times what a user will wait for.
BENCH_RECIPE: dict[str, Any] = {"lookahead": True, "retrain_all_rows": True}
TAKE_S = 300.0  # a 5-minute take, 6000 samples at 20 Hz


def record_take(sessions_dir: Path, driver: str = "bench", seconds: float = TAKE_S) -> Path:
    """Record a scripted take (style B, random target speeds) like a user's; -> its folder."""
    from ndst_app.workflows.drive import DriveConfig, drive

    cfg = DriveConfig(
        track="circuit-train",
        policy="scripted:style-b",
        out_dir=Path(sessions_dir),
        label=driver,
        duration_s=seconds,
        target_profile="random:1",
    )
    return drive(cfg).path


def personalize_figures(threads: int, result: dict[str, Any], wall_s: float) -> dict[str, float]:
    """One personalize run as flat bench figures: wall seconds per stage, samples, epochs."""
    p = f"personalize_{threads}thread"
    first = result.get("retrain_all_rows") or {}
    figures = {f"{p}_wall_s": wall_s}
    figures |= {f"{p}_{k}": float(v) for k, v in result["stages"].items()}
    figures |= {
        f"{p}_samples": float(result["n_train"] + (0 if first else result["n_val"])),
        f"{p}_epochs": float(first.get("epochs_done", 0) + result["epochs_done"]),
        f"{p}_train_samples_per_s": float(result["samples_per_s"]),
    }
    return figures


def bench_personalize(
    models_dir: str | Path, take: str | Path | None = None, threads: Sequence[int] = (1, 2)
) -> dict[str, float]:
    """`personalize()` end to end on a 5-minute take with BENCH_RECIPE, per torch thread count.

    take: a session folder (SESSIONS/DRIVER/ID); without one a take is recorded in a temporary
    folder first (about 2 minutes, not timed). Models are written to a temporary copy of
    MODELS/baseline, so nothing is added to MODELS. Keys: personalize_<n>thread_<stage>_s.
    """
    from ndst_app.personalize_config import PersonalizeConfig
    from ndst_app.policies import baseline_dir
    from ndst_app.workflows.personalize import PersonalizeJob, personalize

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        path = Path(take) if take is not None else record_take(work / "sessions")
        if not (path / "meta.json").is_file():
            raise ValueError(f"bench: {path} is not a session folder (SESSIONS/DRIVER/ID)")
        models = work / "models"
        shutil.copytree(baseline_dir(Path(models_dir)), baseline_dir(models))
        results: dict[str, float] = {}
        for n in threads:
            cfg = replace(PersonalizeConfig(), **BENCH_RECIPE, threads=n)
            job = PersonalizeJob(path.parent.name, path.parent.parent, models, (path.name,), cfg)
            t0 = time.perf_counter()
            result = asdict(personalize(job, log=lambda m: None))
            results |= personalize_figures(n, result, time.perf_counter() - t0)
    return results


def run_bench(track_name: str = "circuit-train", quick: bool = False) -> dict[str, float]:
    """All figures, one process, one thread for torch (like the app's driving loop)."""
    results: dict[str, float | str] = {"track": track_name}
    results |= bench_physics(5000 if quick else 20000)
    results |= bench_lookahead(track_name, 500 if quick else 2000)
    results |= bench_frame_codec(track_name, 100 if quick else 500)
    from ndst_app.sim.render import bench_render

    results |= {f"render_{k}": v for k, v in bench_render(track_name).items()}
    results |= bench_recording(track_name, 10.0 if quick else 30.0)
    try:
        from ndst_app.nn.bench import bench_nn
    except ImportError:  # torch missing: the simulator figures still stand
        return results
    if quick:
        results |= bench_nn(train_samples=512, pb_samples=1024, feature_frames=256)
    else:
        results |= bench_nn()
    return results
