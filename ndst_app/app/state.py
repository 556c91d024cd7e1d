"""What GUI callbacks and background work ask of the simulation loop, as plain messages.

Callbacks never touch the world: they put one of these on the loop's queue and return. The
loop applies them between two control steps, so every change of mode, track or recording
happens at a step boundary, on the one thread that owns the world and the pybullet client.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from ndst_app.sim.guided import GuidedTake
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
    guided: bool = False  # a guided take's programme instead of the set speed or zones
    seed: int = 0  # the guided programme's seed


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
class AskDiscard(Command):
    pass  # *Discard take*: name the current driver's take and ask to confirm


@dataclass(frozen=True)
class DiscardTake(Command):
    take: str = ""  # "driver/session id" as the confirmation named it


@dataclass(frozen=True)
class ChooseCleanSession(Command):
    session_id: str = ""  # show this session's timeline in *Clean a session*


@dataclass(frozen=True)
class CleanRangeChanged(Command):
    pass  # From or To changed: redraw the range on the timeline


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
    from_s: float = 0.0  # in the take's own time (0 at its first row), not the sim clock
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
    """The Drive tab's target: a guided take's programme, or the set-speed knob (the track's
    zones or one speed), changeable while driving.

    A TargetProfile (see ndst_app.sim.targets) that the loop mutates between steps. The
    programme is laid from where the car is when it is (re)started: `restart()` (the start of
    a take, guided driving switched on) or a world reset takes effect at the next query,
    which knows the car's progress and station.
    """

    def __init__(
        self,
        track: Track,
        use_zones: bool,
        speed_mps: float,
        guided: bool = False,
        seed: int = 0,
    ) -> None:
        self.track = track
        self.use_zones = use_zones
        self.speed_mps = speed_mps
        self.seed = seed
        self.guided = guided
        self.programme: GuidedTake | None = None
        self._origin_m = 0.0  # the car's progress where the programme starts
        self._pending = guided  # lay the programme afresh at the next query

    def copy(self) -> SetSpeedTarget:
        """The same settings with a programme of its own (one per car: a programme keeps
        the state of its stops)."""
        return SetSpeedTarget(self.track, self.use_zones, self.speed_mps, self.guided, self.seed)

    def set_guided(self, on: bool, seed: int) -> None:
        if on and (not self.guided or seed != self.seed):
            self.restart()
        self.guided, self.seed = on, seed
        if not on:
            self.programme, self._pending = None, False

    def restart(self) -> None:
        """Lay the programme afresh from where the car is at the next query."""
        self._pending = True

    def set_track(self, track: Track) -> None:
        self.track = track
        self.programme = None
        self._pending = self.guided

    def _programme(self, progress_m: float, station_m: float) -> GuidedTake | None:
        if self.guided and (self._pending or self.programme is None):
            self.programme = GuidedTake(self.track, self.seed, start_station_m=station_m)
            self._origin_m, self._pending = progress_m, False
        return self.programme if self.guided else None

    @property
    def zones_in_force(self) -> bool:
        return not self.guided and self.use_zones and bool(self.track.speed_zones)

    def reset(self) -> None:
        # A world reset puts the car back at progress 0: the programme starts there again.
        self._pending = self.guided

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        programme = self._programme(progress_m, station_m)
        if programme is not None:
            return programme.target(progress_m - self._origin_m, station_m, t_s, speed_mps)
        if self.zones_in_force:
            return float(self.track.target_speed_at(station_m, self.speed_mps))
        return self.speed_mps

    def upcoming(self, progress_m: float) -> Guidance | None:
        """What the HUD says of the programme ahead, None without one."""
        if self.programme is None or not self.guided:
            return None
        nxt = self.programme.upcoming(progress_m - self._origin_m)
        if nxt is None:
            return Guidance(None, None, self.programme.stopping)
        return Guidance(nxt[0], nxt[1], self.programme.stopping)

    def ahead(self, progress_m: float, distance_m: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The programme's targets over the next `distance_m` (offsets, targets), or None."""
        if self.programme is None or not self.guided:
            return None
        return self.programme.ahead(progress_m - self._origin_m, distance_m)

    def notes(self) -> list[str]:
        """What the programme says the track cannot give (empty without a programme)."""
        if not self.guided:
            return []
        return list(GuidedTake(self.track, self.seed).notes)

    def describe(self) -> str:
        if self.guided:
            return f"guided:{self.seed}"
        return "track zones" if self.zones_in_force else f"constant:{self.speed_mps:g}"


@dataclass(frozen=True)
class Guidance:
    """A guided take's next change, for the HUD."""

    next_mps: float | None  # the target after the next change (None: no change planned)
    in_m: float | None  # how far ahead it comes (0 during a stop: it comes after the hold)
    stopping: bool  # a stop is in force: stand still until the launch
