"""The GUI's handles: the shared elements and each tab's own, the choices' labels, and the
track list's descriptions (built by app/panels.py)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ndst_app.app.plots import PlotsView
from ndst_app.sim.track import load_track

INPUT_BROWSER = "Browser: keyboard / gamepad"
INPUT_JOYSTICK = "Local wheel / joystick"
NO_MODEL = "(no personal model)"
NO_SESSION = "(no session)"
TARGET_GUIDED = "Guided take (for Personalize)"
TARGET_FREE = "Free: set speed / track zones"
HUD_WIDTH_PX = 330  # the floating HUD: two A/B cars side by side still fit


def track_descriptions(names: list[str]) -> dict[str, str]:
    """Each bundled track's description, for the track list."""
    return {n: load_track(n).description or "(no description)" for n in names}


@dataclass
class Handles:
    """The shared GUI elements."""

    hud: Any
    camera: Any
    driver: Any
    track: Any
    zones: Any
    set_speed: Any
    input_source: Any
    record: Any
    stop_recording: Any
    discard: Any
    reset_car: Any
    back_on_road: Any
    drive_status: Any
    sessions: Any
    rerun: Any
    rerun_status: Any
    clean_session: Any
    clean_from: Any
    clean_to: Any
    exclude_range: Any
    exclude_session: Any
    include_all: Any
    clean_status: Any
    coverage: Any
    epochs: Any
    lookahead: Any
    retrain_all_rows: Any
    personalize: Any
    cancel: Any
    progress: Any
    job_status: Any
    loss_plot: Any
    models: Any
    model: Any
    pb_on: Any
    record_auto: Any
    start_auto: Any
    stop_auto: Any
    hand_back: Any
    auto_status: Any
    ab_model: Any
    ab_distance: Any
    ab_start_speed: Any
    start_ab: Any
    stop_ab: Any
    ab_result: Any
    stats: Any
    plots: PlotsView
    target_mode: Any
    guided_seed: Any
    guided_note: Any
    discard_confirm: Any  # hidden until *Discard take* names the take it would delete
    clean_plot: Any  # the chosen session's speed over its own time, with the range
    track_note: Any  # what the chosen track is (its file's description)


@dataclass
class ClientView:
    """One tab's own elements."""

    client: Any  # viser ClientHandle
    input_text: Any
    status: Any
    take: Any
    chase: Any
