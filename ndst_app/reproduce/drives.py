"""Headless drives of the experiment as picklable tasks, run in-process or by a process pool.

A task is one recording (step 1) or one test drive: a policy spec, a track, a target and a
stop rule. Each finished session carries its task key in `meta.extra.reproduce_key`, so a
rerun into the same folder reuses what is already complete instead of driving it again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from queue import Empty
from typing import Any

from ndst_app.data.session import SessionError, list_sessions
from ndst_app.progress import ProgressBar
from ndst_app.recording import StopRule

KEY_FIELD = "reproduce_key"
STANDSTILL_MPS = 0.5


@dataclass(frozen=True)
class DriveTask:
    """One drive to record. Plain fields only: it crosses a process boundary."""

    key: str  # unique within a run; written to meta.extra[KEY_FIELD]
    label: str  # the session's driver folder (a valid driver name)
    track: str  # bundled track name
    policy: str  # `--policy` spec: scripted:STYLE, baseline, personal:NAME/ID
    sessions_dir: str  # where the session is written
    models_dir: str  # the run's models (baseline and personal)
    target: str  # "random:SEED" or "constant:V"
    distance_m: float | None = None  # stop after this distance ...
    duration_s: float | None = None  # ... or this simulated time, whichever comes first
    start_station_m: float = 0.0
    start_speed_mps: float = 0.0
    seed: int = 0  # the scripted driver's variability
    render: bool = True  # scripted test drives need no camera: far faster without
    stall_s: float | None = None  # end a drive that has stood still this long


class StallStop:
    """A StopRule that also ends a drive standing still for `stall_s` with a target above 0.

    Stateful (it remembers when the car last moved), so it is made fresh for every drive.
    """

    def __init__(self, rule: StopRule, stall_s: float | None) -> None:
        self.rule = rule
        self.stall_s = stall_s
        self._moving_t_s = 0.0
        self.stalled = False
        # run_drive's no-progress end; a stand-in rule without one (tests) has none.
        self.no_progress_s = getattr(rule, "no_progress_s", None)

    def done(self, world: Any, obs: Any) -> bool:
        if obs.speed_mps >= STANDSTILL_MPS or obs.target_speed_mps < STANDSTILL_MPS:
            self._moving_t_s = obs.t_s
        elif self.stall_s is not None and obs.t_s - self._moving_t_s >= self.stall_s:
            self.stalled = True
        return self.stalled or self.rule.done(world, obs)

    def reason(self, world: Any, obs: Any) -> str:
        return "stalled" if self.stalled else self.rule.reason(world, obs)

    def fraction(self, world: Any, obs: Any) -> float:
        return self.rule.fraction(world, obs)


def time_limit_s(distance_m: float, slack_s: float) -> float:
    """A generous cap for a distance-limited drive: 5 m/s on average plus a margin."""
    return distance_m / 5.0 + slack_s


class FromZero:
    """A target profile that never sees a negative progress.

    RandomZones opens its first zone once progress >= 0, but the world's start projection
    can put the car at -0.0005 m (circuit-train at station 0): the target then stays 0 and
    the car stands still for the whole session. Clamping the progress is harmless for every
    profile, and can go once `sim.targets` handles it.
    """

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def reset(self) -> None:
        self.inner.reset()

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        return self.inner.target(max(0.0, progress_m), station_m, t_s, speed_mps)


def _profile(spec: str, track: Any) -> Any:
    from ndst_app.sim.targets import ConstantTarget, parse_target_profile

    kind, _, value = spec.partition(":")
    if kind == "constant":
        return ConstantTarget(float(value))
    return FromZero(parse_target_profile(spec, track, None))


def run_task(
    task: DriveTask, progress: Callable[[float, str], None] | None = None
) -> dict[str, Any]:
    """Drive one task to a session (with metrics.json beside it); returns its summary."""
    from ndst_app.config import WorldConfig
    from ndst_app.policies import make_driver, parse_policy
    from ndst_app.recording import record_headless
    from ndst_app.sim.track import load_track
    from ndst_app.workflows.drive import score

    start = time.monotonic()
    spec = parse_policy(task.policy)
    track = load_track(task.track)
    described: dict[str, Any] = {}

    def make(config: WorldConfig):
        driver, describe = make_driver(spec, Path(task.models_dir), track, config, task.seed)
        described.update(describe)
        return driver, (None if spec.kind == "scripted" else lambda: driver.last)

    rule = StopRule(duration_s=task.duration_s, distance_m=task.distance_m)
    stop = StallStop(rule, task.stall_s)
    # The same keys as `ndst-app record` / `drive` write, so these sessions read like theirs.
    extra: dict[str, Any] = {
        KEY_FIELD: task.key,
        "seed": task.seed,
        "target_profile": task.target,
        "start_station_m": task.start_station_m,
        "start_speed_mps": task.start_speed_mps,
        "driver_model": described,
    }
    if spec.kind == "scripted":
        extra["autodrive"] = spec.style
    else:
        extra |= {"policy": task.policy, "pb": "on" if spec.kind == "personal" else "none"}
    summary = record_headless(
        track,
        task.track,
        _profile(task.target, track),
        stop,  # type: ignore[arg-type]  # duck-typed: done() and fraction()
        make,
        Path(task.sessions_dir),
        task.label,
        "scripted" if spec.kind == "scripted" else "policy",
        extra,
        start_station_m=task.start_station_m,
        start_speed_mps=task.start_speed_mps,
        progress=(lambda f, obs: progress(f, f"{obs.speed_mps:4.1f} m/s")) if progress else None,
        config=WorldConfig(render=task.render),
    )
    score(summary, stalled=stop.stalled)
    return {
        "key": task.key,
        "session": str(summary.path),
        "frames": summary.frames,
        "distance_m": summary.distance_m,
        "stalled": stop.stalled,
        "wall_s": time.monotonic() - start,
        "reused": False,
    }


def find_done(task: DriveTask) -> dict[str, Any] | None:
    """The complete session a previous run made for this task, if any."""
    import json

    try:
        sessions = list_sessions(task.sessions_dir, task.label)
    except (SessionError, OSError):
        return None
    for s in sessions:
        if s.meta.complete and s.meta.extra.get(KEY_FIELD) == task.key:
            metrics_file = s.path / "metrics.json"
            stalled = False
            if metrics_file.is_file():
                stalled = bool(json.loads(metrics_file.read_text()).get("stalled", False))
            return {
                "key": task.key,
                "session": str(s.path),
                "frames": len(s),
                "distance_m": None,
                "stalled": stalled,
                "wall_s": 0.0,
                "reused": True,
            }
    return None


_QUEUE: Any = None  # a pool worker's progress queue, set by _init_worker


def _init_worker(queue: Any) -> None:
    # A queue reaches a pool worker only at its creation, hence this global.
    global _QUEUE
    _QUEUE = queue


def _worker(task: DriveTask) -> dict[str, Any]:
    last = [0.0]

    def report(fraction: float, note: str) -> None:
        now = time.monotonic()
        if now - last[0] >= 1.0:  # one message a second is plenty for a bar
            last[0] = now
            _QUEUE.put((task.key, fraction, note))

    return run_task(task, report)


def run_tasks(
    tasks: Sequence[DriveTask],
    label: str,
    jobs: int = 1,
    log: Callable[[str], None] = print,
) -> dict[str, dict[str, Any]]:
    """Run every task (reusing complete sessions), one progress bar for the stage.

    With jobs > 1, drives run in spawned processes (each its own pybullet client and one
    torch thread); the bar shows the summed fraction of all drives.
    """
    results: dict[str, dict[str, Any]] = {}
    todo = []
    for t in tasks:
        done = find_done(t)
        if done is not None:
            results[t.key] = done
        else:
            todo.append(t)
    if len(results):
        log(f"{label}: reusing {len(results)} complete drive(s) from a previous run")
    if not todo:
        return results
    bar = ProgressBar(len(todo), label=label, unit=" drives")
    fractions = {t.key: 0.0 for t in todo}
    if jobs <= 1 or len(todo) == 1:
        for i, t in enumerate(todo):

            def report(f: float, note: str, i: int = i, key: str = t.key) -> None:
                fractions[key] = f
                bar.update(sum(fractions.values()), f"drive {i + 1}/{len(todo)} {note}")

            results[t.key] = run_task(t, report)
            fractions[t.key] = 1.0
        bar.close(f"{len(todo)} drives")
        return results
    ctx = get_context("spawn")
    queue = ctx.Queue()
    with ctx.Pool(min(jobs, len(todo)), _init_worker, (queue,)) as pool:
        pending = {t.key: pool.apply_async(_worker, (t,)) for t in todo}
        while pending:
            try:
                key, f, note = queue.get(timeout=0.5)
                fractions[key] = f
                bar.update(sum(fractions.values()), note)
            except Empty:
                pass
            for key in [k for k, r in pending.items() if r.ready()]:
                results[key] = pending.pop(key).get()  # re-raises a worker's error here
                fractions[key] = 1.0
                bar.update(sum(fractions.values()))
    bar.close(f"{len(todo)} drives")
    return results


def task_dict(task: DriveTask) -> dict[str, Any]:
    d = asdict(task)
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
