"""The Drive tab's actions on the loop: the driver, the track, takes, discarding, cleaning.

Each runs on the loop's thread between two steps (loop.py applies the commands). Discarding
deletes a person's driving, so it asks first: *Discard take* offers the current driver's take
by name, and only the confirmation that names that same take deletes it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ndst_app.app import state as st
from ndst_app.app.handles import NO_SESSION
from ndst_app.app.library import load_driver_data
from ndst_app.app.recorder import take_name
from ndst_app.app.state import Mode
from ndst_app.app.texts import AB_IDLE_TEXT, CLEAN_IDLE_TEXT, KEYS_HELP
from ndst_app.app.timeline import PLOT_OPTIONS, TakeTimeline, clean, load_timeline, plot_data
from ndst_app.data.names import InvalidNameError, validate_driver_name
from ndst_app.recording import describe_world
from ndst_app.sim.render import Renderer
from ndst_app.sim.track import TrackError, load_track
from ndst_app.sim.world import World

if TYPE_CHECKING:
    from ndst_app.app.loop import SimLoop


class DriveTab:
    """The Drive tab's state that outlives one command: the discard offer, the timeline."""

    def __init__(self, loop: SimLoop) -> None:
        self.loop = loop
        self.h = loop.h
        self.offer: str | None = None  # the take the confirmation names, "driver/session id"
        self.timeline: TakeTimeline | None = None  # of the session chosen for cleaning

    # -- driver -------------------------------------------------------------------------
    def set_driver(self, name: str) -> None:
        loop = self.loop
        name = name.strip()
        changed = name != loop.driver
        if loop.recorder.recording and changed:
            self.stop_recording()
        try:
            loop.driver = validate_driver_name(name) if name else ""
            self.h.drive_status.content = KEYS_HELP
        except InvalidNameError as e:
            loop.driver = ""
            self.h.drive_status.content = f"**Invalid driver name**: {e}"
        loop.driver_data = None
        loop.recorder.coverage.saved = None
        if changed:
            self._forget_results()
        loop.views.sessions(None, loop.driver)
        loop.views.models(None, loop.baseline_ok, loop.baseline_note)
        loop.views.coverage(loop.recorder.coverage, loop.track, loop.driver)
        self.refresh_driver()

    def _forget_results(self) -> None:
        """Another driver is shown: nothing of the previous one stays in any tab."""
        loop = self.loop
        self.withdraw_offer()
        loop.training.clear()
        if loop.mode is Mode.AB:
            loop.end_drive()  # its reference drive was the previous driver's
        self.h.ab_result.content = AB_IDLE_TEXT
        self.h.clean_status.content = CLEAN_IDLE_TEXT
        self.show_timeline(None)
        loop.show_no_baseline()
        loop.views.buttons(loop.button_state())

    def refresh_driver(self) -> None:
        loop = self.loop
        if loop.driver:
            d, cfg = loop.driver, loop.cfg
            loop.io.submit(
                loop.background,
                "driver",
                lambda: load_driver_data(
                    cfg.sessions_dir, cfg.models_dir, d, cfg.personalize.excursion_margins
                ),
            )

    # -- track and input ----------------------------------------------------------------
    def set_track(self, name: str, client_id: int | None) -> None:
        loop = self.loop
        if name == loop.track.name:
            return
        try:
            track = load_track(name)
        except TrackError as e:
            loop.panels.notify(client_id, "Cannot load the track", str(e))
            return
        loop.stop_everything()
        loop.renderer.close()
        loop.world.close()
        loop.track = track
        loop.renderer = Renderer(track, loop.world_cfg.camera)
        loop.target.set_track(track)
        loop.world = World(track, loop.world_cfg, 1, [loop.target])
        loop.obs = [loop.world.observe(0)]
        loop.start_ahead()
        loop.scene.show_track(track)
        loop.scene.set_cars(None)
        loop.reset_plots()
        if loop.rerun.live is not None:
            loop.rerun.live.log_track(track.name)
        self.h.zones.visible = bool(track.speed_zones)
        loop.views.guided_note(loop.target, loop.track)

    def set_input_source(self, source: str, client_id: int | None) -> None:
        loop = self.loop
        if source == "joystick":
            if loop.joystick is None:
                from ndst_app.app.joystick import LocalJoystick

                loop.joystick = LocalJoystick()
                loop.joystick.start()
            loop.human.joystick = loop.joystick
            loop.panels.notify(
                client_id,
                "Local wheel / joystick",
                "Polling the first joystick on this machine; the car brakes while none is found.",
                "blue",
            )
        loop.human.source = source

    # -- takes --------------------------------------------------------------------------
    def record(self, client_id: int | None) -> None:
        loop = self.loop
        if loop.recorder.recording:
            return
        if loop.mode is not Mode.MANUAL:
            loop.panels.notify(client_id, "Not now", "Stop the autopilot or A/B drive first.")
            return
        try:
            driver = validate_driver_name(self.h.driver.value.strip())
        except InvalidNameError as e:
            # Nothing is written for a bad name: no writer, no folder.
            self.h.drive_status.content = f"**Cannot record**: {e}"
            loop.panels.notify(client_id, "Invalid driver name", str(e))
            return
        if driver != loop.driver:
            self.set_driver(driver)
        self.open_take(driver, "human", {"input": loop.human.source})

    def open_take(self, driver: str, source: str, extra: dict[str, Any]) -> None:
        loop = self.loop
        self.withdraw_offer()
        if source == "human" and loop.target.guided:
            # A guided take follows the programme from its first leg, wherever the car is.
            loop.target.restart()
            loop.obs = [loop.world.observe(0)]
        path = loop.recorder.start(
            driver,
            loop.track.name,
            source,
            loop.obs[0].t_s,
            {"app": "ndst-app serve", "target_profile": loop.target.describe(), **extra},
            describe_world(loop.world),
        )
        self.h.drive_status.content = f"Recording **{driver}** on {loop.track.name}: `{path.name}`"
        loop.views.buttons(loop.button_state())

    def stop_recording(self) -> None:
        loop = self.loop
        w = loop.recorder.stop()
        if w is None:
            return
        self.h.drive_status.content = (
            f"Saved `{w.path.name}`: {w.frame_count} frames. *Discard take* deletes it."
        )
        loop.views.buttons(loop.button_state())
        self.refresh_driver()

    def ask_discard(self, client_id: int | None) -> None:
        """Offer the current driver's take for deletion, by name, behind a second button."""
        loop = self.loop
        w = loop.recorder.take_of(loop.driver)
        if w is None:
            self.withdraw_offer()
            who = f"**{loop.driver}**" if loop.driver else "this driver"
            self.h.drive_status.content = f"No take of {who} to discard."
            loop.panels.notify(client_id, "Nothing to discard", f"No take of {loop.driver or '-'}")
            return
        self.offer = take_name(w)
        loop.panels.discard_offer = self.offer
        self.h.discard_confirm.label = f"Confirm discard {self.offer}"
        self.h.discard_confirm.visible = True
        state = "being recorded" if loop.recorder.writer is w else f"{w.frame_count} frames"
        self.h.drive_status.content = (
            f"Discard **{self.offer}** ({state})? Press *Confirm discard {self.offer}* to delete "
            "it; anything else keeps it."
        )

    def withdraw_offer(self) -> None:
        self.offer = None
        self.loop.panels.discard_offer = None
        self.h.discard_confirm.visible = False

    def discard(self, name: str) -> None:
        loop = self.loop
        offered = self.offer
        self.withdraw_offer()
        path = loop.recorder.discard(loop.driver, name) if name and name == offered else None
        if path is None:
            self.h.drive_status.content = (
                f"Not discarded: `{name}` is not {loop.driver or 'the driver'}'s last take now."
            )
            return
        self.h.drive_status.content = f"Discarded `{name}`."
        loop.views.buttons(loop.button_state())
        self.refresh_driver()

    # -- cleaning -----------------------------------------------------------------------
    def choose_clean_session(self, session_id: str) -> None:
        """Load the chosen session's timeline (on the I/O thread) to pick a range on."""
        row = self._row(session_id)
        if row is None:
            self.show_timeline(None)
            return
        path = row["path"]
        self.loop.io.submit(self.loop.background, "timeline", lambda: load_timeline(path))

    def show_timeline(self, tl: TakeTimeline | None) -> None:
        h = self.h
        self.timeline = tl
        if tl is not None and tl.session_id != h.clean_session.value:
            return  # another session was chosen meanwhile
        h.clean_plot.data = plot_data(tl, float(h.clean_from.value), float(h.clean_to.value))
        if tl is None:
            h.clean_plot.title = PLOT_OPTIONS["title"]
            return
        h.clean_plot.title = f"{tl.session_id}: speed over the take's time (s)"
        h.clean_to.max = h.clean_from.max = round(tl.duration_s + 1.0, 1)

    def range_changed(self) -> None:
        h = self.h
        h.clean_plot.data = plot_data(
            self.timeline, float(h.clean_from.value), float(h.clean_to.value)
        )

    def _row(self, session_id: str) -> dict[str, Any] | None:
        data = self.loop.driver_data
        rows = {r["id"]: r for r in data.rows} if data else {}
        return rows.get(session_id) if session_id != NO_SESSION else None

    def clean(self, cmd: st.CleanSession) -> None:
        loop = self.loop
        row = self._row(cmd.session_id)
        if row is None:
            self.h.clean_status.content = "Pick one of the driver's sessions first."
            return
        writer = loop.recorder.writer
        if writer is not None and writer.path == row["path"]:
            self.h.clean_status.content = "**Not changed**: stop recording that take first."
            return
        path = row["path"]
        loop.io.submit(
            loop.background, "clean", lambda: clean(path, cmd.action, cmd.from_s, cmd.to_s)
        )

    def cleaned(self, text: str | None, error: str | None) -> None:
        self.h.clean_status.content = f"**Not changed**: {error}" if error else text
        self.refresh_driver()
        self.choose_clean_session(self.h.clean_session.value)
