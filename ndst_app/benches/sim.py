"""Speed of the simulator on this machine: physics, the look-ahead input, the frame codec
and the `record` loop (figures, asserts nothing)."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable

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
