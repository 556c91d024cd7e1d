"""The take being recorded: a SessionWriter fed one row per control step, live.

The writer fsyncs every second, so a closed tab or a crash loses at most that much. Rows are
only written while someone drives: a pause (silent input, a takeover of an autopilot drive)
writes nothing, so the session never holds frozen rows of a car nobody steers. The last
closed take is kept so that "Discard take" can still delete it, for its own driver only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ndst_app.app.live_coverage import LiveCoverage
from ndst_app.data.session import SessionWriter
from ndst_app.recording import telemetry_row
from ndst_app.types import Control, Observation


def take_name(w: SessionWriter) -> str:
    """How a take is named to the person: driver/session id."""
    return f"{w.driver}/{w.session_id}"


class Recorder:
    """At most one open take; `source` "human" (a person's take) or "policy" (autopilot)."""

    def __init__(self, sessions_dir: Path, control_hz: float, coverage: LiveCoverage) -> None:
        self.sessions_dir = Path(sessions_dir)
        self.control_hz = control_hz
        self.writer: SessionWriter | None = None
        self.source = ""
        self.last_take: SessionWriter | None = None
        self.started_t_s: float | None = None
        self.paused = False
        self.coverage = coverage  # the human take's rows, for the live coverage table

    @property
    def recording(self) -> bool:
        return self.writer is not None

    @property
    def frames(self) -> int:
        return self.writer.frame_count if self.writer is not None else 0

    def start(
        self,
        driver: str,
        track: str,
        source: str,
        t_s: float,
        extra: dict[str, Any],
        world_meta: dict[str, Any],
    ) -> Path:
        """Open a new take (validates the driver name: a bad one raises, nothing written)."""
        self.writer = SessionWriter(
            self.sessions_dir,
            driver,
            track,
            source,
            self.control_hz,
            extra=extra,
            policy_columns=source == "policy",
            **world_meta,
        )
        self.source = source
        self.started_t_s = t_s
        self.paused = False
        self.last_take = None
        if source == "human":
            self.coverage.clear_take()
            self.coverage.break_segment()
        return self.writer.path

    def write(self, obs: Observation, label: Control, extra: dict[str, float] | None) -> None:
        """One row: the observation before acting (with its camera image) and the command."""
        assert self.writer is not None and obs.image is not None
        self.writer.append(telemetry_row(obs, label, extra), obs.image)
        if self.source == "human":
            self.coverage.add_row(
                obs.speed_mps, obs.ax_mps2, obs.station_m, obs.lateral_offset_m, obs.t_s
            )
        self.paused = False

    def pause(self) -> None:
        if not self.paused:
            self.paused = True
            # Launches and curve entries are not pieced together across the gap.
            self.coverage.break_segment()

    def stop(self) -> SessionWriter | None:
        """Close the take as complete; it stays discardable until the next take."""
        w = self.writer
        if w is None:
            return None
        try:
            w.close(complete=True)
        finally:
            # Only once the take is closed: whoever sees `writer is None` may read it complete.
            self.writer, self.source = None, ""
        self.last_take = w
        self.coverage.clear_take()
        return w

    def take_of(self, driver: str) -> SessionWriter | None:
        """The take *Discard* would delete for this driver: the open take, or else the last
        closed one, and only when it is this driver's (never another driver's take)."""
        w = self.writer or self.last_take
        return w if w is not None and driver and w.driver == driver else None

    def discard(self, driver: str, name: str) -> Path | None:
        """Delete the driver's take named `driver/session_id` (what the confirmation showed);
        None when that is no longer the take `take_of(driver)` gives."""
        w = self.take_of(driver)
        if w is None or take_name(w) != name:
            return None
        w.discard()
        self.writer = self.last_take = None
        self.source = ""
        self.coverage.clear_take()
        return w.path
