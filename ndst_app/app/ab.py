"""A/B drives: the baseline (A, blue) and a personal model (B, red) side by side.

Both cars start together from the same spot and drive the same road; their traces feed the
overlaid plots as they go, and at the end each drive's metrics are set beside the driver's own
recorded drive on this track, metric by metric (`style_fidelity`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ndst_app.app import texts
from ndst_app.app.library import LoadedPolicy
from ndst_app.app.plots import DistanceTrace, GGCloud
from ndst_app.sim.track import Track
from ndst_app.types import Control, Observation

AB_B, AB_A = 0, 1  # car indices in an A/B world: B (personal, solid) first, A the ghost
LABELS = ("B personal", "A baseline")  # by car index
DISTANCE_STEP_M = 5.0  # grid of the speed-against-distance plot
_COLUMNS = (
    "t_s",
    "speed_mps",
    "ax_mps2",
    "ay_mps2",
    "station_m",
    "lateral_offset_m",
    "target_speed_mps",
    "progress_m",
)


@dataclass
class DriveLog:
    """One drive's per-step arrays, for its metrics at the end."""

    cols: dict[str, list[float]] = field(
        default_factory=lambda: {
            k: [] for k in (*_COLUMNS, "steering", "throttle", "brake", "guard")
        }
    )
    off_road: list[bool] = field(default_factory=list)

    def add(self, obs: Observation, u: Control, guard: float) -> None:
        for k in _COLUMNS:
            self.cols[k].append(getattr(obs, k))
        self.cols["steering"].append(u.steering)
        self.cols["throttle"].append(u.throttle)
        self.cols["brake"].append(u.brake)
        self.cols["guard"].append(guard)
        self.off_road.append(obs.off_road)

    def metrics(self, track: Track, laps: int) -> dict[str, Any]:
        from ndst_app.analysis.metrics import Trace, drive_metrics

        arrays = {k: np.asarray(v, float) for k, v in self.cols.items()}
        trace = Trace(**arrays, off_road=np.asarray(self.off_road, bool))
        return drive_metrics(trace, track, laps_completed=laps)


@dataclass
class ABRun:
    """An A/B drive in progress."""

    a: LoadedPolicy
    b: LoadedPolicy
    distance_m: float  # each car's drive ends here
    human: Any  # the driver's reference Session on this track, or None
    gg_quantum_mps2: float
    traces: list[DistanceTrace] = field(default_factory=list)  # by car index
    clouds: list[GGCloud] = field(default_factory=list)  # A, B, human (the plot's order)
    human_trace: DistanceTrace | None = None
    logs: list[DriveLog] = field(default_factory=lambda: [DriveLog(), DriveLog()])
    finished: list[bool] = field(default_factory=lambda: [False, False])
    reached_end: list[bool] = field(default_factory=lambda: [False, False])  # an open track's
    off_since_s: list[float | None] = field(default_factory=lambda: [None, None])
    done: bool = False
    result: dict[str, Any] | None = None  # metrics of A, B, the human, and the fidelities

    def __post_init__(self) -> None:
        self.traces = [DistanceTrace(DISTANCE_STEP_M, self.distance_m) for _ in range(2)]
        self.clouds = [GGCloud(self.gg_quantum_mps2) for _ in range(3)]
        if self.human is not None:
            from ndst_app.analysis.metrics import trace_from_session

            tr = trace_from_session(self.human)
            progress = tr.progress_m if tr.progress_m is not None else np.zeros(len(tr))
            self.human_trace = DistanceTrace(DISTANCE_STEP_M, self.distance_m)
            self.human_trace.fill_from(progress, tr.speed_mps)
            self.clouds[2].add_many(tr.ay_mps2, tr.ax_mps2)

    def policy(self, car: int) -> LoadedPolicy:
        return self.b if car == AB_B else self.a

    def after_step(
        self, car: int, o: Observation, off_road_limit_s: float, timeout_s: float, at_end: bool
    ) -> None:
        """Plot the car's new state; end its drive at the distance, off the road, or late."""
        if self.finished[car]:
            return
        self.traces[car].record(o.progress_m, o.speed_mps, o.target_speed_mps)
        self.clouds[0 if car == AB_A else 1].add(o.ay_mps2, o.ax_mps2)
        if not o.off_road:
            self.off_since_s[car] = None
        elif self.off_since_s[car] is None:
            self.off_since_s[car] = o.t_s
        since = self.off_since_s[car]
        left_road = since is not None and o.t_s - since >= off_road_limit_s
        if at_end:
            self.reached_end[car] = True
        if o.progress_m >= self.distance_m or left_road or at_end or o.t_s >= timeout_s:
            self.finished[car] = True

    def finish(self, track: Track, laps: tuple[int, int]) -> str:
        """The style table (Markdown) of the finished drive."""
        from ndst_app.analysis.metrics import session_metrics, style_fidelity
        from ndst_app.analysis.verdict import ab_verdict

        self.done = True
        ma = self.logs[AB_A].metrics(track, laps[AB_A])
        mb = self.logs[AB_B].metrics(track, laps[AB_B])
        mh = session_metrics(self.human) if self.human is not None else None
        fa = style_fidelity(ma, mh) if mh else None
        fb = style_fidelity(mb, mh) if mh else None
        verdict = None
        if fa is not None and fb is not None:
            verdict = ab_verdict(self.outcome(AB_A, ma), self.outcome(AB_B, mb), fa, fb)
        self.result = {
            "a": ma,
            "b": mb,
            "human": mh,
            "fid_a": fa,
            "fid_b": fb,
            "verdict": verdict,
        }
        return texts.style_table_markdown(ma, mb, mh, verdict, fa, fb)

    def outcome(self, car: int, metrics: dict[str, Any]):
        """How the car's drive ended, for the verdict."""
        from ndst_app.analysis.verdict import DriveOutcome

        progress = self.logs[car].cols["progress_m"]
        reached = progress[-1] if progress else 0.0
        return DriveOutcome(
            label="A (baseline)" if car == AB_A else "B (personalized)",
            off_road_events=int(metrics.get("off_road_events") or 0),
            completed=self.reached_end[car] or reached >= self.distance_m - 1.0,
            distance_m=float(reached),
        )
