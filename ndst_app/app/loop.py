"""The one simulation loop: owns the world and the pybullet client, steps at 20 Hz, acts.

Each step: apply queued commands, let the mode in force drive (modes.py: the person, the
autopilot, or both A/B policies), which records the row, steps the world and renders only what
someone needs (a neural driver's next frame, the recorder's, the panel's a few times a
second); then the GUI is refreshed at its own slower rates from a snapshot (views.py).
Rendering is the dominant cost, so the world is built without a renderer and the loop renders
per car on demand through its own; a driving policy's car has its next frame rendered in a
process of its own while the loop waits for the next step (render_worker.py).

Nothing raises out of a step: a failure is shown in the GUI and the loop goes on. Disk reads
and model loading run on a background I/O thread and come back as `Loaded` commands with a
typed payload (loaded.py); training runs in its own process (jobs.py, training.py).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from ndst_app.app import modes
from ndst_app.app import state as st
from ndst_app.app.ab import ABRun
from ndst_app.app.drive_tab import DriveTab
from ndst_app.app.handles import TARGET_GUIDED
from ndst_app.app.input import HumanInput, InputHub
from ndst_app.app.library import DriverData, baseline_status, warm_up
from ndst_app.app.live_coverage import LiveCoverage
from ndst_app.app.loaded import AutopilotLoad
from ndst_app.app.modes import ABMode, AutopilotMode, ManualMode
from ndst_app.app.panels import Panels
from ndst_app.app.plots import SourceClouds, TimeWindow
from ndst_app.app.recorder import Recorder
from ndst_app.app.render_worker import FramesAhead, start_worker
from ndst_app.app.rerun_switch import RerunSwitch, open_live
from ndst_app.app.scene import SceneView
from ndst_app.app.settings import AppConfig
from ndst_app.app.snapshot import ButtonState, Snapshot, buttons_of, snapshot_of, stats_of
from ndst_app.app.state import Mode
from ndst_app.app.stats import LoopStats
from ndst_app.app.training import Training
from ndst_app.app.views import Views
from ndst_app.config import WorldConfig
from ndst_app.data.names import InvalidNameError, validate_driver_name
from ndst_app.drivers.human import HumanDriver
from ndst_app.sim.render import Renderer
from ndst_app.sim.track import load_track
from ndst_app.sim.world import World
from ndst_app.types import Control, Observation

log = logging.getLogger(__name__)

DriveMode = ManualMode | AutopilotMode | ABMode


class SimLoop:
    """The app's simulation loop: `start()` runs it in its own thread; tests call `tick()`."""

    def __init__(
        self,
        cfg: AppConfig,
        panels: Panels,
        scene: SceneView,
        hub: InputHub,
        commands: queue.Queue,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.cfg = cfg
        self.panels = panels
        self.h = panels.h
        self.scene = scene
        self.hub = hub
        self.commands = commands
        self.clock = clock
        self.world_cfg = WorldConfig(render=False)
        self.dt_s = self.world_cfg.dt_s
        self.vehicle = self.world_cfg.vehicle
        self.io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ndst-io")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

        self.human = HumanInput(hub, self.dt_s, cfg.ramps, self.vehicle)
        self.human_driver = HumanDriver(
            lambda obs: self.human.command(obs.speed_mps), cfg.silent_brake
        )
        self.joystick = None  # a LocalJoystick once the wheel input is chosen
        self.drive: DriveMode = ManualMode()
        self.pending: str | None = None  # "autopilot" or "ab" while its models load
        # The live coverage leaves out what Personalize will (excursions off the road).
        live = LiveCoverage(
            excursions=cfg.personalize.excursion_margins,
            wheel_track_m=self.vehicle.track_width_m,
        )
        self.recorder = Recorder(cfg.sessions_dir, self.world_cfg.control_hz, live)
        self.training = Training(cfg, self.h, panels.notify)
        self.rerun = RerunSwitch(cfg.rerun_image_every)
        self.driver = ""  # the valid driver name in force ("" when none)
        self.driver_data: DriverData | None = None
        self.baseline_ok, self.baseline_note = baseline_status(cfg.models_dir)
        self.window = TimeWindow(cfg.plot_window_s, cfg.plot_hz)
        self.plot_every = max(1, round(self.world_cfg.control_hz / cfg.plot_hz))
        self.cloud = SourceClouds(cfg.gg_quantum_mps2)  # the G-G points, per driver
        self.stats = LoopStats()
        self.ticks = 0
        self.errors = 0
        self._last_error_notice = -1e9
        self._last_tick_start: float | None = None
        self._select_model: str | None = None  # a new model to pick once it is listed
        self.last_controls: list[Control] = [Control(0.0, 0.0, 0.0)]

        self.track = load_track(cfg.track)
        self.renderer = Renderer(self.track, self.world_cfg.camera)
        self.target = st.SetSpeedTarget(
            self.track,
            True,
            float(self.h.set_speed.value),
            guided=self.h.target_mode.value == TARGET_GUIDED,
            seed=int(self.h.guided_seed.value),
        )
        self.world = World(self.track, self.world_cfg, 1, [self.target])
        self.obs: list[Observation] = [self.world.observe(0)]
        # Car 0's next frame, rendered ahead while recording and for a policy (its process
        # starts in the background; until then, and without it, the loop renders itself).
        self.ahead = FramesAhead(0, None)
        self.start_ahead()
        self.views = Views(panels, scene, cfg)
        self.tab = DriveTab(self)
        self.scene.show_track(self.track)
        self.scene.set_cars(None)
        self.h.zones.visible = bool(self.track.speed_zones)
        self.views.guided_note(self.target, self.track)
        self.views.buttons(self.button_state())
        self.views.models(None, self.baseline_ok, self.baseline_note)
        self.tab.set_driver(cfg.driver)
        self.show_no_baseline()
        if cfg.warm_up_models and self.baseline_ok:
            self.io.submit(self.background, "warm", lambda: warm_up(cfg.models_dir))

    def start_ahead(self) -> None:
        """(Re)start car 0's render process for the track now driven."""
        self.ahead.close()
        if self.cfg.render_ahead:
            track, camera = self.track, self.world_cfg.camera
            self.io.submit(
                self.background, "ahead", lambda: (track.name, start_worker(track, camera))
            )

    def show_no_baseline(self) -> None:
        """The app still drives and records; what needs the baseline says why it cannot."""
        if not self.baseline_ok:
            for status in (self.h.auto_status, self.h.ab_result, self.h.job_status):
                status.content = f"**No baseline model.** {self.baseline_note}"

    # -- what the mode in force is -------------------------------------------------------
    @property
    def mode(self) -> Mode:
        return self.drive.kind

    @property
    def autopilot(self) -> Any:
        """The autopilot's LoadedPolicy, None outside an autopilot drive."""
        return self.drive.policy if isinstance(self.drive, AutopilotMode) else None

    @property
    def takeover(self) -> bool:
        return isinstance(self.drive, AutopilotMode) and self.drive.takeover

    @property
    def ab(self) -> ABRun | None:
        return self.drive.run if isinstance(self.drive, ABMode) else None

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="ndst-loop", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self.shutdown()

    def shutdown(self) -> None:
        """Close what the loop owns: the take (complete: every row on disk is good), the job."""
        self.recorder.stop()
        self.training.shutdown()
        self.rerun.close()
        if self.joystick is not None:
            self.joystick.stop()
        self.ahead.close()
        if isinstance(self.drive, ABMode):
            self.drive.frames.close()
        self.io.shutdown(wait=False, cancel_futures=True)
        self.world.close()
        self.renderer.close()

    def run(self) -> None:
        next_t = self.clock()
        while not self._stop.is_set():
            self.tick()
            next_t += self.dt_s
            delay = next_t - self.clock()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -self.dt_s:
                # Behind by more than a step: start afresh rather than race to catch up.
                self.stats.add_behind(self.clock())
                next_t = self.clock()

    # -- one step -----------------------------------------------------------------------
    def tick(self) -> None:
        t0 = self.clock()
        try:
            self._drain()
            ended, key = self.training.poll()
            if ended:
                self._select_model = key
                self.views.buttons(self.button_state())
                self.tab.refresh_driver()
            self.drive.step(self)
            self.views.refresh(t0, self)
        except Exception as e:  # noqa: BLE001 - the loop must survive anything a step does
            self._report(e, t0)
        if self._last_tick_start is not None:
            work = (self.clock() - t0) * 1000.0
            self.stats.add_step(t0, (t0 - self._last_tick_start) * 1000.0, work)
        self._last_tick_start = t0
        self.ticks += 1

    def _report(self, e: Exception, t0: float) -> None:
        self.errors += 1
        log.exception("simulation step failed")
        if t0 - self._last_error_notice > 5.0:  # one notice per burst, not one per step
            self._last_error_notice = t0
            self.panels.notify(None, "Simulation error", f"{type(e).__name__}: {e}")
            self.h.drive_status.content = (
                f"**Error** in the simulation step: `{type(e).__name__}: {e}`\n\n"
                f"```\n{traceback.format_exc(limit=3)}\n```"
            )

    def _drain(self) -> None:
        while True:
            try:
                cmd = self.commands.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(cmd)
            except Exception as e:  # noqa: BLE001 - a bad command must not end the loop
                log.exception("command %r failed", cmd)
                self.panels.notify(cmd.client_id, "Error", f"{type(e).__name__}: {e}")

    def image(self, i: int) -> np.ndarray:
        """Car i's camera image now, rendered at most once per step."""
        o = self.obs[i]
        if o.image is None:
            img = self.ahead.take(i, (o.x_m, o.y_m, o.yaw_rad))
            if img is None:
                img = self.drive.frame(i, o)
            if img is None:
                img = self.renderer.render(o.x_m, o.y_m, o.yaw_rad)
            self.obs[i] = o = dataclasses.replace(o, image=img)
        return o.image

    def seen(self, i: int) -> Observation:
        """Car i's observation with its camera image."""
        self.image(i)
        return self.obs[i]

    # -- commands -----------------------------------------------------------------------
    def _apply(self, cmd: st.Command) -> None:
        tab = self.tab
        match cmd:
            case st.SetDriver(name=name):
                tab.set_driver(name)
            case st.SetTrack(name=name):
                tab.set_track(name, cmd.client_id)
            case st.SetTarget(use_zones=zones, speed_mps=v, guided=guided, seed=seed):
                self.target.use_zones, self.target.speed_mps = zones, float(v)
                self.target.set_guided(guided, int(seed))
                self.views.guided_note(self.target, self.track)
                self.views.buttons(self.button_state())
            case st.SetInputSource(source=source):
                tab.set_input_source(source, cmd.client_id)
            case st.Record():
                tab.record(cmd.client_id)
            case st.StopRecording():
                tab.stop_recording()
            case st.AskDiscard():
                tab.ask_discard(cmd.client_id)
            case st.DiscardTake(take=name):
                tab.discard(name)
            case st.ResetCar():
                self._reset_car()
            case st.BackOnRoad():
                self._back_on_road()
            case st.StartAutopilot():
                modes.start_autopilot(self, cmd)
            case st.StopDrive():
                self.end_drive()
            case st.HandBack():
                modes.hand_back(self)
            case st.SetPB(on=on):
                if self.autopilot is not None:
                    self.autopilot.driver.set_pb(on)
            case st.StartAB():
                modes.start_ab(self, cmd)
            case st.StartPersonalize():
                self._start_personalize(
                    cmd.client_id, cmd.epochs, cmd.lookahead, cmd.retrain_all_rows
                )
            case st.CancelPersonalize():
                self.training.cancel()
            case st.ChaseChanged(on=on):
                if on:
                    self.scene.reset_camera_smoothing()
                else:
                    self.views.overview_camera(cmd.client_id)
            case st.SetRerun(on=on):
                self._set_rerun(on)
            case st.CleanSession():
                tab.clean(cmd)
            case st.ChooseCleanSession(session_id=sid):
                tab.choose_clean_session(sid)
            case st.CleanRangeChanged():
                tab.range_changed()
            case st.ControlChanged():
                self.panels.show_control()
            case st.Refresh():
                tab.refresh_driver()
            case st.Loaded():
                self._loaded(cmd)
            case _:
                raise ValueError(f"unknown command {cmd!r}")

    def background(self, what: str, fn: Callable[[], Any]) -> None:
        """Runs on the I/O thread; hands the result (or the error) back to the loop."""
        try:
            self.commands.put(st.Loaded(None, what, fn()))
        except Exception as e:  # noqa: BLE001 - reported in the GUI by the loop
            log.exception("background %s failed", what)
            self.commands.put(st.Loaded(None, what, None, f"{type(e).__name__}: {e}"))

    def _loaded(self, cmd: st.Loaded) -> None:
        if cmd.what == "driver":
            if cmd.error:
                self.h.sessions.content = f"**Cannot read the sessions**: {cmd.error}"
            elif cmd.payload.driver == self.driver:  # not a name changed meanwhile
                self.driver_data = cmd.payload
                self.recorder.coverage.saved = cmd.payload.coverage
                # A newly chosen session loads its timeline through the dropdown's callback.
                self.views.sessions(self.driver_data, self.driver)
                self.views.models(
                    self.driver_data, self.baseline_ok, self.baseline_note, self._select_model
                )
                self._select_model = None
                self.views.coverage(self.recorder.coverage, self.track, self.driver)
        elif cmd.what in ("autopilot", "ab"):
            wanted, self.pending = self.pending, None
            if cmd.error:
                self.panels.notify(None, "Cannot load the model", cmd.error)
                status = self.h.auto_status if cmd.what == "autopilot" else self.h.ab_result
                status.content = f"**Cannot load the model**: {cmd.error}"
            elif wanted == cmd.what:  # not stopped or replaced meanwhile
                if isinstance(cmd.payload, AutopilotLoad):
                    modes.begin_autopilot(self, cmd.payload)
                else:
                    modes.begin_ab(self, cmd.payload)
            elif cmd.payload is not None and cmd.payload.worker is not None:
                cmd.payload.worker.close()  # a drive stopped or replaced while it loaded
            self.views.buttons(self.button_state())
        elif cmd.what == "rerun":
            if cmd.error:
                self.rerun.opening = self.rerun.on = False
                self.panels.accepted["rerun"] = False
                self.h.rerun.value = False
                self.h.rerun_status.content = f"**Cannot log to Rerun**: {cmd.error}"
                self.panels.notify(None, "Cannot log to Rerun", cmd.error)
                return
            self.rerun.attach(*cmd.payload)
            self.h.rerun_status.content = self.rerun.status()
        elif cmd.what == "clean":
            self.tab.cleaned(cmd.payload, cmd.error)
        elif cmd.what == "ahead" and not cmd.error:
            track, worker = cmd.payload
            if worker is None:
                return
            if track != self.track.name:  # the track changed while it started
                worker.close()
                return
            self.ahead.close()
            self.ahead = FramesAhead(0, worker)
        elif cmd.what == "timeline":
            self.tab.show_timeline(None if cmd.error else cmd.payload)

    def _set_rerun(self, on: bool) -> None:
        self.rerun.on = on
        if on and self.rerun.live is None and not self.rerun.opening:
            self.rerun.opening = True
            cfg, track = self.cfg, self.track.name
            self.io.submit(self.background, "rerun", lambda: open_live(cfg, track))
        if self.rerun.live is not None or self.rerun.opening:  # else an error may be showing
            self.h.rerun_status.content = self.rerun.status()

    # -- the car ------------------------------------------------------------------------
    def stop_recording(self) -> None:
        self.tab.stop_recording()

    def stop_everything(self) -> None:
        self.tab.stop_recording()
        self.end_drive()
        self.pending = None

    def end_drive(self) -> None:
        """End the autopilot or the A/B drive; the person drives again."""
        if self.drive.kind is Mode.MANUAL:
            return
        ending, self.drive = self.drive, ManualMode()
        ending.end(self)
        self.views.buttons(self.button_state())

    def _reset_car(self) -> None:
        if self.mode is Mode.AB:
            self.end_drive()
        # A reset restarts the world's clock: a take cannot go on through it.
        self.tab.stop_recording()
        self.obs = [self.world.reset(0)]
        self.human.reset()
        self.scene.reset_camera_smoothing()
        self.reset_plots()

    def _back_on_road(self) -> None:
        if self.mode is Mode.AB:
            return
        self.obs = [self.world.reset_to_road(0)]
        self.human.reset()
        self.recorder.coverage.break_segment()
        self.scene.reset_camera_smoothing()

    def reset_plots(self) -> None:
        self.window.clear()
        self.cloud.clear()

    # -- personalize --------------------------------------------------------------------
    def _start_personalize(
        self,
        client_id: int | None,
        epochs: int,
        lookahead: bool = True,
        retrain_all_rows: bool = True,
    ) -> None:
        if self.training.busy:
            self.panels.notify(client_id, "Already training", "Wait for it, or cancel it.")
            return
        try:
            driver = validate_driver_name(self.h.driver.value.strip())
        except InvalidNameError as e:
            self.h.job_status.content = f"**Cannot personalize**: {e}"
            return
        if not self.baseline_ok:
            self.h.job_status.content = f"**Cannot personalize**: {self.baseline_note}"
            return
        if self.recorder.source == "human":
            self.tab.stop_recording()  # the take being recorded is part of the data
        self.training.start(driver, epochs, lookahead, retrain_all_rows)
        self.views.buttons(self.button_state())

    # -- what the views show (snapshot.py builds it) -----------------------------------
    def button_state(self) -> ButtonState:
        return buttons_of(self)

    def snapshot(self) -> Snapshot:
        return snapshot_of(self)

    def stats_dict(self) -> dict[str, Any]:
        return stats_of(self)

    def take_rows(self) -> int:
        return self.recorder.coverage.take_rows

    def coverage_args(self) -> tuple[Any, Any, str]:
        return self.recorder.coverage, self.track, self.driver
