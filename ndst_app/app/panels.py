"""The GUI: every handle in one dataclass, callbacks that only queue commands.

Shared elements (server-scoped) show the same state in every tab. Each tab also gets its own
few elements: whether it drives or watches, the chase-camera toggle, and the hidden text input
its injected script sends key states through. Actions that change the drive come only from
the tab in control; a watcher is told to take control first (and a setting it changed is put
back), so two people never steer one car.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from ndst_app.app import state as st
from ndst_app.app.gui_values import GuiValues
from ndst_app.app.handles import (
    HUD_WIDTH_PX,
    INPUT_BROWSER,
    INPUT_JOYSTICK,
    NO_MODEL,
    NO_SESSION,
    TARGET_FREE,
    TARGET_GUIDED,
    ClientView,
    Handles,
    track_descriptions,
)
from ndst_app.app.input import InputHub
from ndst_app.app.input_js import input_script
from ndst_app.app.plots import AXES_FIX_JS, PlotsView
from ndst_app.app.settings import AppConfig
from ndst_app.app.texts import AB_IDLE_TEXT, CLEAN_IDLE_TEXT, IDLE_TEXT, KEYS_HELP
from ndst_app.app.timeline import PLOT_OPTIONS, PLOT_SERIES, plot_data
from ndst_app.app.viser_hooks import element_uuid, run_javascript
from ndst_app.limits import MAX_DISTANCE_M, MAX_DURATION_S
from ndst_app.sim.track import bundled_track_names


class Panels:
    """Builds the GUI and turns its events into commands."""

    def __init__(
        self,
        server: viser.ViserServer,
        cfg: AppConfig,
        commands: queue.Queue,
        hub: InputHub,
    ) -> None:
        self.server = server
        self.cfg = cfg
        self.commands = commands
        self.hub = hub
        self._clients: dict[int, ClientView] = {}
        self._lock = threading.Lock()
        # The values the loop accepted, to put back what a watcher changed.
        self.accepted: dict[str, Any] = {}
        # The take the confirmation button names ("driver/session id"), set by the loop.
        self.discard_offer: str | None = None
        self.h = self._build()
        server.on_client_connect(self._client_connected)
        server.on_client_disconnect(self._client_left)

    # -- building -----------------------------------------------------------------------
    def _build(self) -> Handles:
        gui = self.server.gui
        cfg = self.cfg
        gui.configure_theme(dark_mode=False, control_width="large", show_share_button=False)
        gui.set_panel_label("NDST: drive, personalize, compare")
        # The HUD floats over the top of the road view (the sky) in a panel of its own:
        # scrolling through a tab's controls never takes speed, OFF ROAD or REC out of view.
        cockpit = gui.add_panel()
        with cockpit.add_tab("Cockpit", viser.Icon.GAUGE):
            hud = gui.add_html("<i>starting...</i>")
        camera = gui.add_image(
            np.zeros((160, 320, 3), np.uint8),
            label="Car camera (what the network sees)",
            format="jpeg",
            jpeg_quality=80,
            order=1,
        )
        tabs = gui.add_tab_group(order=10)
        with tabs.add_tab("Drive", viser.Icon.STEERING_WHEEL):
            driver = gui.add_text("Driver", cfg.driver, hint="letters, digits, _ . -")
            names = bundled_track_names()
            about = track_descriptions(names)
            track = gui.add_dropdown(
                "Track",
                names,
                initial_value=cfg.track if cfg.track in names else names[0],
                hint="; ".join(f"{n}: {d}" for n, d in about.items()),
            )
            track_note = gui.add_markdown("")
            with gui.add_folder("What each track is", expand_by_default=False):
                gui.add_markdown("\n".join(f"- **{n}**: {d}" for n, d in about.items()))
            target_mode = gui.add_dropdown(
                "Target",
                (TARGET_GUIDED, TARGET_FREE),
                initial_value=TARGET_GUIDED,
                hint="guided: follow the HUD's target programme (stops, launches, fast "
                "stretches), which covers what Personalize needs; free: your own set speed",
            )
            guided_seed = gui.add_number("Programme seed", 0, min=0, step=1)
            guided_note = gui.add_markdown("")
            zones = gui.add_checkbox("Track speed zones", True, hint="where the track has them")
            set_speed = gui.add_slider("Set speed m/s", 0.0, 40.0, 1.0, 20.0)
            input_source = gui.add_dropdown(
                "Input", (INPUT_BROWSER, INPUT_JOYSTICK), initial_value=INPUT_BROWSER
            )
            record = gui.add_button("Record", color="red", icon=viser.Icon.PLAYER_RECORD)
            stop_recording = gui.add_button(
                "Stop recording", icon=viser.Icon.PLAYER_STOP, disabled=True
            )
            discard = gui.add_button("Discard take", icon=viser.Icon.TRASH, disabled=True)
            discard_confirm = gui.add_button(
                "Confirm discard", color="red", icon=viser.Icon.TRASH, visible=False
            )
            reset_car = gui.add_button("Reset to start", icon=viser.Icon.ARROW_BACK_UP)
            back_on_road = gui.add_button("Back on road", icon=viser.Icon.ROAD)
            drive_status = gui.add_markdown(KEYS_HELP)
            sessions = gui.add_markdown("")
            rerun = gui.add_checkbox(
                "Log to Rerun", False, hint="the live drive, step by step, in Rerun"
            )
            rerun_status = gui.add_markdown("")
            with gui.add_folder("Clean a session", expand_by_default=False):
                clean_session = gui.add_dropdown("Session", (NO_SESSION,), initial_value=NO_SESSION)
                clean_plot = gui.add_uplot(
                    plot_data(None, 0.0, 0.0),
                    PLOT_SERIES,
                    **PLOT_OPTIONS,  # timeline.py
                )
                # In the take's own time: 0 s is its first row, whatever the sim clock said.
                clean_from = gui.add_number("From s (take time)", 0.0, min=0.0, step=1.0)
                clean_to = gui.add_number("To s (take time)", 10.0, min=0.0, step=1.0)
                exclude_range = gui.add_button("Exclude the range", icon=viser.Icon.SCISSORS)
                exclude_session = gui.add_button("Exclude the session", icon=viser.Icon.ERASER)
                include_all = gui.add_button("Use all of it again", icon=viser.Icon.RESTORE)
                clean_status = gui.add_markdown(CLEAN_IDLE_TEXT)
        with tabs.add_tab("Coverage", viser.Icon.CHART_DOTS):
            coverage = gui.add_html("")
        with tabs.add_tab("Personalize", viser.Icon.USER):
            # Progress, status and the loss curve first: they are what one watches while a
            # job runs, and the recipe below is set once.
            personalize = gui.add_button("Personalize", color="green", icon=viser.Icon.SPARKLES)
            cancel = gui.add_button("Cancel training", icon=viser.Icon.X, disabled=True)
            progress = gui.add_progress_bar(0.0, animated=False)
            job_status = gui.add_markdown(IDLE_TEXT)
            loss_plot = gui.add_uplot(
                (np.zeros(1), np.full(1, np.nan), np.full(1, np.nan)),
                (
                    {"label": "epoch"},
                    {"label": "train", "stroke": "#1c7ed6", "width": 2},
                    {
                        "label": "validation",
                        "stroke": "#e8590c",
                        "width": 2,
                        "points": {"show": True, "size": 6},
                    },
                ),
                title="Loss (scaled MSE)",
                scales={"x": {"time": False}, "y": {"range": (0.0, 1.0)}},
                aspect=1.8,
                padding=(12, 16, 0, 0),
            )
            models = gui.add_markdown("")
            with gui.add_folder("Recipe"):
                epochs = gui.add_number("Epochs", cfg.personalize.epochs, min=1, max=200, step=1)
                lookahead = gui.add_checkbox(
                    "Road look-ahead",
                    cfg.personalize.lookahead,
                    hint="default recipe, not the paper's: the PB also reads the road's "
                    "curvature 400 m ahead from the track map (untick both for the paper's "
                    "four-input PB)",
                )
                retrain_all_rows = gui.add_checkbox(
                    "Train again on all rows",
                    cfg.personalize.retrain_all_rows,
                    hint="default recipe, not the paper's: once early stopping has chosen the "
                    "epoch count, train again on every row, the validation chunks too",
                )
        with tabs.add_tab("Autopilot", viser.Icon.ROBOT):
            model = gui.add_dropdown("Model", ("baseline",), initial_value="baseline")
            pb_on = gui.add_checkbox("PB on", True, hint="the personalized block (personal models)")
            record_auto = gui.add_checkbox("Record the drive", False)
            start_auto = gui.add_button("Start autopilot", color="blue", icon=viser.Icon.ROBOT)
            stop_auto = gui.add_button("Stop autopilot", icon=viser.Icon.PLAYER_STOP, disabled=True)
            hand_back = gui.add_button(
                "Hand back to autopilot", icon=viser.Icon.ARROW_FORWARD, visible=False
            )
            auto_status = gui.add_markdown(
                "The car drives itself from its camera. Any drive key takes over."
            )
        with tabs.add_tab("A/B", viser.Icon.ARROWS_SPLIT):
            # The result first: the style table at the end of a drive is what this tab is for.
            ab_result = gui.add_markdown(AB_IDLE_TEXT)
            ab_model = gui.add_dropdown("B: personal model", (NO_MODEL,), initial_value=NO_MODEL)
            ab_distance = gui.add_number(
                "Distance m (0 = one lap)", float(cfg.ab_distance_m), min=0.0, step=100.0
            )
            ab_start_speed = gui.add_number("Start speed m/s", 0.0, min=0.0, max=40.0, step=1.0)
            start_ab = gui.add_button("Start A/B", color="orange", icon=viser.Icon.ARROWS_SPLIT)
            stop_ab = gui.add_button("Stop A/B", icon=viser.Icon.PLAYER_STOP, disabled=True)
        with tabs.add_tab("Stats", viser.Icon.GAUGE):
            stats = gui.add_markdown("")
        panel = gui.add_panel()
        with panel.add_tab("Plots", viser.Icon.CHART_LINE):
            plots = PlotsView(gui)
        panel.dock_right()
        panel.set_width(420)
        gui.main_panel.dock_left()
        cockpit.float(x=-8, y=8, width=HUD_WIDTH_PX)

        h = Handles(
            hud, camera, driver, track, zones, set_speed, input_source, record, stop_recording,
            discard, reset_car, back_on_road, drive_status, sessions, rerun, rerun_status,
            clean_session, clean_from, clean_to, exclude_range, exclude_session, include_all,
            clean_status, coverage, epochs, lookahead, retrain_all_rows,
            personalize, cancel, progress, job_status, loss_plot, models, model, pb_on,
            record_auto, start_auto, stop_auto, hand_back, auto_status, ab_model, ab_distance,
            ab_start_speed, start_ab, stop_ab, ab_result, stats, plots, target_mode,
            guided_seed, guided_note, discard_confirm, clean_plot, track_note,
        )  # fmt: skip
        self._register_values(h)
        self._wire(h)
        self.accepted = {
            "driver": driver.value,
            "track": track.value,
            "zones": zones.value,
            "target_mode": target_mode.value,
            "guided_seed": guided_seed.value,
            "set_speed": set_speed.value,
            "input_source": input_source.value,
            "pb_on": pb_on.value,
            "rerun": rerun.value,
        }
        return h

    def _register_values(self, h: Handles) -> None:
        """Every input widget, held to its own range and options (app/gui_values.py)."""
        self.values = GuiValues()
        self.values.register_all(
            (h.driver, h.track, h.zones, h.set_speed, h.input_source, h.rerun, h.clean_session)
            + (h.epochs, h.lookahead, h.retrain_all_rows, h.model, h.pb_on, h.record_auto)
            + (h.ab_model, h.ab_start_speed, h.target_mode)
        )
        self.values.register(h.guided_seed, high=2**31 - 1)
        self.values.register(h.ab_distance, high=MAX_DISTANCE_M)
        self.values.register(h.clean_from, high=MAX_DURATION_S)
        self.values.register(h.clean_to, high=MAX_DURATION_S)

    def _wire(self, h: Handles) -> None:
        put = self.commands.put

        def action(make: Callable[[Any], st.Command]) -> Callable[[Any], None]:
            def cb(event: Any) -> None:
                self.values.accept_all()  # the action reads other widgets
                if self.allowed(event):
                    put(make(event))

            return cb

        def setting(key: str, make: Callable[[Any], st.Command]) -> Callable[[Any], None]:
            def cb(event: Any) -> None:
                if not self.values.accept(event.target):
                    return  # a value the widget cannot send: put back, nothing done
                self.values.accept_all()  # the command reads other widgets too
                if self.allowed(event):
                    self.accepted[key] = event.target.value
                    put(make(event))
                else:
                    event.target.value = self.accepted[key]  # a watcher's edit is put back

            return cb

        h.driver.on_update(setting("driver", lambda e: st.SetDriver(e.client_id, e.target.value)))
        h.track.on_update(setting("track", lambda e: st.SetTrack(e.client_id, e.target.value)))

        def target(e: Any) -> st.SetTarget:
            return st.SetTarget(
                e.client_id,
                h.zones.value,
                float(h.set_speed.value),
                h.target_mode.value == TARGET_GUIDED,
                int(h.guided_seed.value),
            )

        h.zones.on_update(setting("zones", target))
        h.set_speed.on_update(setting("set_speed", target))
        h.target_mode.on_update(setting("target_mode", target))
        h.guided_seed.on_update(setting("guided_seed", target))
        h.input_source.on_update(
            setting(
                "input_source",
                lambda e: st.SetInputSource(
                    e.client_id, "joystick" if e.target.value == INPUT_JOYSTICK else "browser"
                ),
            )
        )
        h.record.on_click(action(lambda e: st.Record(e.client_id)))
        h.stop_recording.on_click(action(lambda e: st.StopRecording(e.client_id)))
        h.discard.on_click(action(lambda e: st.AskDiscard(e.client_id)))
        h.discard_confirm.on_click(
            action(lambda e: st.DiscardTake(e.client_id, self.discard_offer or ""))
        )
        h.reset_car.on_click(action(lambda e: st.ResetCar(e.client_id)))
        h.back_on_road.on_click(action(lambda e: st.BackOnRoad(e.client_id)))
        h.personalize.on_click(
            action(
                lambda e: st.StartPersonalize(
                    e.client_id,
                    int(h.epochs.value),
                    bool(h.lookahead.value),
                    bool(h.retrain_all_rows.value),
                )
            )
        )
        h.cancel.on_click(action(lambda e: st.CancelPersonalize(e.client_id)))
        h.start_auto.on_click(
            action(
                lambda e: st.StartAutopilot(
                    e.client_id, h.model.value, bool(h.pb_on.value), bool(h.record_auto.value)
                )
            )
        )
        h.stop_auto.on_click(action(lambda e: st.StopDrive(e.client_id)))
        h.hand_back.on_click(action(lambda e: st.HandBack(e.client_id)))
        h.pb_on.on_update(setting("pb_on", lambda e: st.SetPB(e.client_id, bool(e.target.value))))
        h.start_ab.on_click(
            action(
                lambda e: st.StartAB(
                    e.client_id,
                    h.ab_model.value,
                    float(h.ab_distance.value),
                    float(h.ab_start_speed.value),
                )
            )
        )
        h.stop_ab.on_click(action(lambda e: st.StopDrive(e.client_id)))
        h.rerun.on_update(
            setting("rerun", lambda e: st.SetRerun(e.client_id, bool(e.target.value)))
        )

        def clean(kind: str) -> Callable[[Any], st.Command]:
            return lambda e: st.CleanSession(
                e.client_id,
                h.clean_session.value,
                kind,
                float(h.clean_from.value),
                float(h.clean_to.value),
            )

        # Which session's timeline is shown, and its range: views only, for every tab.
        h.clean_session.on_update(lambda e: put(st.ChooseCleanSession(None, e.target.value)))
        h.clean_from.on_update(lambda e: put(st.CleanRangeChanged(None)))
        h.clean_to.on_update(lambda e: put(st.CleanRangeChanged(None)))
        h.exclude_range.on_click(action(clean("range")))
        h.exclude_session.on_click(action(clean("session")))
        h.include_all.on_click(action(clean("clear")))

    # -- control between tabs -----------------------------------------------------------
    def allowed(self, event: Any) -> bool:
        """Whether this event's tab may change the drive; the first to act takes control."""
        cid = event.client_id
        if cid is None:
            return True
        controller = self.hub.controller
        if controller is None:
            self.hub.set_controller(cid)
            self.commands.put(st.ControlChanged(cid))
            return True
        if controller == cid:
            return True
        if event.client is not None:
            event.client.add_notification(
                "You are watching",
                "Another tab drives. Press 'Take control' to drive from this tab.",
                auto_close_seconds=4.0,
                color="yellow",
            )
        return False

    def _client_connected(self, client: Any) -> None:
        cfg = self.cfg
        text = client.gui.add_text("ndst-input", "", visible=False)

        async def on_input(event: Any) -> None:
            # Inline on viser's event loop (async): no thread-pool hop between key and state.
            self.hub.update(event.client_id, event.target.value)

        text.on_update(on_input)
        status = client.gui.add_markdown("", order=2)
        take = client.gui.add_button("Take control", icon=viser.Icon.HAND_GRAB, order=3)
        chase = client.gui.add_checkbox("Chase camera", True, order=4, hint="off: orbit freely")
        view = ClientView(client, text, status, take, chase)

        def take_control(event: Any) -> None:
            self.hub.set_controller(event.client_id)
            self.commands.put(st.ControlChanged(event.client_id))

        def release(event: Any) -> None:
            if self.hub.controller == event.client_id:
                self.hub.set_controller(None)
                self.commands.put(st.ControlChanged(event.client_id))

        take.on_click(
            lambda e: release(e) if self.hub.controller == e.client_id else take_control(e)
        )
        chase.on_update(lambda e: self.commands.put(st.ChaseChanged(e.client_id, e.target.value)))
        with self._lock:
            self._clients[client.client_id] = view
        if self.hub.controller is None:
            self.hub.set_controller(client.client_id)
        client.camera.near = 0.5
        client.camera.far = 6000.0
        run_javascript(client, input_script(element_uuid(text), cfg.heartbeat_ms))
        run_javascript(client, AXES_FIX_JS)
        self.commands.put(st.ControlChanged(client.client_id))

    def _client_left(self, client: Any) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)
        was_controller = self.hub.controller == client.client_id
        self.hub.forget(client.client_id)
        if was_controller:
            self.commands.put(st.ControlChanged(client.client_id))

    def clients(self) -> list[ClientView]:
        with self._lock:
            return list(self._clients.values())

    def show_control(self) -> None:
        """Every tab's 'driving / watching' line and button."""
        controller = self.hub.controller
        for v in self.clients():
            if v.client.client_id == controller:
                v.status.content = "**You drive** from this tab."
                v.take.label = "Release control"
            elif controller is None:
                v.status.content = "Nobody drives. Take control to drive from this tab."
                v.take.label = "Take control"
            else:
                v.status.content = "Watching: another tab drives."
                v.take.label = "Take control"

    def notify(self, client_id: int | None, title: str, body: str, color: str = "red") -> None:
        """A notification to one tab (or every tab when client_id is None)."""
        for v in self.clients():
            if client_id is None or v.client.client_id == client_id:
                v.client.add_notification(title, body, auto_close_seconds=8.0, color=color)

    def set_choices(
        self, handle: Any, options: list[str], keep: str | None = None, empty: str = NO_MODEL
    ) -> None:
        """Dropdown options, keeping the current choice when it is still offered."""
        options = options or [empty]
        current = keep if keep is not None else handle.value
        if tuple(handle.options) != tuple(options):
            handle.options = options
        if current in options and handle.value != current:
            handle.value = current
        elif current not in options:
            handle.value = options[0]
