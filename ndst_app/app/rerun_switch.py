"""The app's "Log to Rerun" switch: the live drive of car 0, step by step, in Rerun.

One `RerunLive` stream per app run, opened the first time the switch goes on (on the I/O
thread: spawning a viewer or starting a web server takes a moment) and closed with the app.
The switch only pauses and resumes the logging, so switching off and on again continues the
same recording (and a web viewer's port stays the app's) instead of opening a second one.
Logging errors are counted by RerunLive and never reach the driving loop.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ndst_app.app.settings import AppConfig
from ndst_app.interop import InteropError
from ndst_app.interop.rerun_view import RerunLive
from ndst_app.types import Control, Observation

RERUN_TARGETS = ("web", "spawn", "save")


def open_live(cfg: AppConfig, track: str) -> tuple[RerunLive, str]:
    """A live stream as the app is configured to log (web viewer, native viewer or an .rrd
    file), and markdown saying where it goes."""
    name = f"ndst-app live {time.strftime('%Y-%m-%d %H:%M:%S')}"
    # "applied": what went to the car, from the person or the autopilot (whose BDM and PB
    # outputs are logged beside it).
    common: dict[str, Any] = {"recording_name": name, "track": track, "who": "applied"}
    if cfg.rerun_target == "web":
        live = RerunLive(spawn=False, web_port=cfg.rerun_web_port, **common)
        return live, f"[open the Rerun web viewer]({live.url})"
    if cfg.rerun_target == "spawn":
        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            raise InteropError(
                "no display here for the native Rerun viewer: start the app with "
                "`--rerun web` (the default) or `--rerun save`"
            )
        return RerunLive(spawn=True, **common), "the native Rerun viewer"
    if cfg.rerun_target == "save":
        path = Path(cfg.rerun_dir).resolve() / f"live-{time.strftime('%Y%m%d-%H%M%S')}.rrd"
        live = RerunLive(spawn=False, save_path=path, **common)
        return live, f"`{path}` (open it with `rerun {path.name}`)"
    raise ValueError(f"rerun_target must be one of {', '.join(RERUN_TARGETS)}")


class RerunSwitch:
    """What the loop keeps of the switch: the stream once open, and whether it logs."""

    def __init__(self, image_every: int) -> None:
        self.image_every = max(1, int(image_every))  # control steps between camera frames
        self.live: RerunLive | None = None
        self.where = ""  # markdown: where the stream goes
        self.on = False  # the switch as the user set it
        self.opening = False  # a stream is being opened on the I/O thread
        self._steps = 0

    @property
    def logging(self) -> bool:
        return self.on and self.live is not None

    def wants_image(self) -> bool:
        return self.logging and self._steps % self.image_every == 0

    def log(
        self,
        obs: Observation,
        control: Control,
        extra: dict[str, float] | None,
        image: np.ndarray | None,
    ) -> None:
        """One control step: the observation the command was computed from, and the command."""
        assert self.live is not None
        bdm = pb = None
        if extra:
            bdm = tuple(extra[f"bdm_{c}"] for c in ("steering", "throttle", "brake"))
            pb = tuple(extra[f"pb_{c}"] for c in ("steering", "throttle", "brake"))
        self.live.log_step(obs.t_s, obs, control, bdm, pb, image)
        self._steps += 1

    def attach(self, live: RerunLive, where: str) -> None:
        self.live, self.where, self.opening = live, where, False

    def status(self) -> str:
        if self.opening:
            return "Opening Rerun..."
        if self.live is None:
            return ""
        errors = f" {self.live.errors} step(s) failed to log." if self.live.errors else ""
        state = "" if self.on else " (paused: the switch is off)"
        return f"Logging to Rerun: {self.where}{state}.{errors}"

    def close(self) -> None:
        live, self.live = self.live, None
        if live is not None:
            live.close()
