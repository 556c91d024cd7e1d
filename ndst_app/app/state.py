"""What GUI callbacks and background work ask of the simulation loop, as plain messages.

Callbacks never touch the world: they put one of these on the loop's queue and return. The
loop applies them between two control steps, so every change of mode, track or recording
happens at a step boundary, on the one thread that owns the world and the pybullet client.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from ndst_app.sim.targets import DEFAULT_TARGET_MPS
from ndst_app.sim.track import Track


class Mode(Enum):
    MANUAL = "manual"  # a person drives (keyboard, gamepad, wheel); may record a take
    AUTOPILOT = "autopilot"  # a neural driver drives car 0; a drive key takes over
    AB = "ab"  # baseline (A, ghost) and personalized (B) drive side by side


@dataclass(frozen=True)
class Command:
    client_id: int | None = None  # the tab that asked, None for the app itself


@dataclass(frozen=True)
class SetDriver(Command):
    name: str = ""


@dataclass(frozen=True)
class SetTrack(Command):
    name: str = ""


@dataclass(frozen=True)
class SetTarget(Command):
    use_zones: bool = False  # the track's speed zones where it has them
    speed_mps: float = DEFAULT_TARGET_MPS  # the set speed otherwise


@dataclass(frozen=True)
class SetInputSource(Command):
    source: str = "browser"  # "browser" or "joystick"


@dataclass(frozen=True)
class Record(Command):
    pass


@dataclass(frozen=True)
class StopRecording(Command):
    pass


@dataclass(frozen=True)
class DiscardTake(Command):
    pass


@dataclass(frozen=True)
class ResetCar(Command):
    pass


@dataclass(frozen=True)
class BackOnRoad(Command):
    pass


@dataclass(frozen=True)
class StartAutopilot(Command):
    model: str = "baseline"  # "baseline" or "personal:<driver>/<model id>"
    pb_on: bool = True  # start with the personalized block on (personal models only)
    record: bool = False  # record the drive as a policy session


@dataclass(frozen=True)
class StartAB(Command):
    model: str = ""  # B: "personal:<driver>/<model id>"
    distance_m: float = 0.0  # 0 = one lap (or the whole open track)
    start_speed_mps: float = 0.0  # both cars start at this speed (0: a launch)


@dataclass(frozen=True)
class StopDrive(Command):
    pass  # ends the autopilot or the A/B drive; a person drives again


@dataclass(frozen=True)
class HandBack(Command):
    pass  # the autopilot drives again after a takeover


@dataclass(frozen=True)
class SetPB(Command):
    on: bool = True


@dataclass(frozen=True)
class StartPersonalize(Command):
    epochs: int = 15
    lookahead: bool = True  # the default recipe (personalize --lookahead)
    retrain_all_rows: bool = True  # the default recipe (personalize --retrain-all-rows)


@dataclass(frozen=True)
class CancelPersonalize(Command):
    pass


@dataclass(frozen=True)
class SetRerun(Command):
    on: bool = False  # log the live drive to Rerun


@dataclass(frozen=True)
class CleanSession(Command):
    """A cleaning mark on one of the driver's sessions (ndst_app.interop.cleaning)."""

    session_id: str = ""
    action: str = "range"  # "range": exclude from_s..to_s; "session": all of it; "clear"
    from_s: float = 0.0
    to_s: float = 0.0


@dataclass(frozen=True)
class ControlChanged(Command):
    pass  # the controlling tab changed (took control, released, left)


@dataclass(frozen=True)
class ChaseChanged(Command):
    on: bool = True  # off: the tab's camera goes to an overview and orbits freely


@dataclass(frozen=True)
class Refresh(Command):
    pass  # reload the driver's sessions, coverage and models


@dataclass(frozen=True)
class Loaded(Command):
    """The result of background work (io thread) for the loop to apply."""

    what: str = ""  # "driver", "policy", "baseline"
    payload: Any = None
    error: str | None = None


class SetSpeedTarget:
    """The set-speed knob: the track's zones or one speed, changeable while driving.

    A TargetProfile (see ndst_app.sim.targets) that the loop mutates between steps.
    """

    def __init__(self, track: Track, use_zones: bool, speed_mps: float) -> None:
        self.track = track
        self.use_zones = use_zones
        self.speed_mps = speed_mps

    @property
    def zones_in_force(self) -> bool:
        return self.use_zones and bool(self.track.speed_zones)

    def reset(self) -> None:
        pass

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        if self.zones_in_force:
            return float(self.track.target_speed_at(station_m, self.speed_mps))
        return self.speed_mps

    def describe(self) -> str:
        return "track zones" if self.zones_in_force else f"constant:{self.speed_mps:g}"


@dataclass
class TickStats:
    """Per-step timings kept by the loop (ms)."""

    periods_ms: list[float] = field(default_factory=list)
    work_ms: list[float] = field(default_factory=list)
    overruns: int = 0

    def add(self, period_ms: float, work_ms: float, keep: int) -> None:
        self.periods_ms.append(period_ms)
        self.work_ms.append(work_ms)
        del self.periods_ms[:-keep]
        del self.work_ms[:-keep]


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    k = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)
