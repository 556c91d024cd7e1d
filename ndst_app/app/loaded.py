"""What background work hands back to the loop: one typed result per kind of work."""

from __future__ import annotations

from dataclasses import dataclass

from ndst_app.app.library import LoadedPolicy
from ndst_app.app.render_worker import RenderWorker


@dataclass(frozen=True)
class AutopilotLoad:
    """A policy loaded for the autopilot."""

    policy: LoadedPolicy
    record: bool  # record the drive as a policy session


@dataclass(frozen=True)
class ABLoad:
    """Both A/B policies, and car A's render process."""

    a: LoadedPolicy  # the baseline
    b: LoadedPolicy  # the personal model
    distance_m: float  # 0 = one lap (or the whole open track)
    start_speed_mps: float  # both cars start at this speed
    worker: RenderWorker | None  # renders car A's next frame (None: in-process)
    shared_bdm: bool = False  # A's BDM is B's: one forward pass drives both cars
