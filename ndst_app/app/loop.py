"""The one simulation loop: owns the world and the pybullet client, steps at 20 Hz, acts.

Each step: apply queued commands, pick every car's command (the person, the autopilot, or both
A/B policies), record the row, step the world, render only what someone needs (a neural
driver's next frame, the recorder's, the panel's a few times a second), then refresh the GUI
at its own slower rates (views.py). Rendering is the dominant cost (10-15 ms a frame), so the
world is built without a renderer and the loop renders per car on demand through its own.

Nothing raises out of a step: a failure is shown in the GUI and the loop goes on. Disk reads
and model loading run on a background I/O thread and come back as `Loaded` commands;
training runs in its own process (jobs.py, training.py).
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
from pathlib import Path
from typing import Any

import numpy as np

from ndst_app.app import state as st
from ndst_app.app.ab import AB_A, AB_B, LABELS, ABRun
from ndst_app.app.input import HumanInput, InputHub
from ndst_app.app.library import (
    DriverData,
    LoadedPolicy,
    baseline_status,
    load_driver_data,
    load_policy,
    warm_up,
)
from ndst_app.app.panels import NO_MODEL, NO_SESSION, TARGET_GUIDED, Panels
from ndst_app.app.plots import SourceClouds, TimeWindow
from ndst_app.app.recorder import Recorder
from ndst_app.app.rerun_switch import RerunSwitch, open_live
from ndst_app.app.scene import SceneView
from ndst_app.app.settings import AppConfig
from ndst_app.app.state import Mode
from ndst_app.app.training import Training
from ndst_app.app.views import Views
from ndst_app.config import WorldConfig
from ndst_app.data.names import InvalidNameError, validate_driver_name
from ndst_app.drivers.human import HumanDriver
from ndst_app.interop.cleaning import clear_exclusions, exclude_range, exclude_session
from ndst_app.recording import describe_world
from ndst_app.sim.render import Renderer
from ndst_app.sim.track import TrackError, load_track
from ndst_app.sim.world import World
from ndst_app.types import Control, Observation

log = logging.getLogger(__name__)

KEYS_HELP = (
    "Keys: **W/S** or **Up/Down** throttle and brake, **A/D** or **Left/Right** steer, "
    "**Space** brake."
)
BRAKE = Control(0.0, 0.0, 1.0)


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
        self.mode = Mode.MANUAL
        self.autopilot: LoadedPolicy | None = None
        self.takeover = False  # the person drives during an autopilot drive
        self.off_road_since_s: float | None = None
        self.ab: ABRun | None = None
        self.pending: str | None = None  # "autopilot" or "ab" while its models load
        self.recorder = Recorder(cfg.sessions_dir, self.world_cfg.control_hz)
        self.training = Training(cfg, self.h, panels.notify)
        self.rerun = RerunSwitch(cfg.rerun_image_every)
        self.driver = ""  # the valid driver name in force ("" when none)
        self.driver_data: DriverData | None = None
        self.baseline_ok, self.baseline_note = baseline_status(cfg.models_dir)
        self.window = TimeWindow(cfg.plot_window_s, cfg.plot_hz)
        self._plot_every = max(1, round(self.world_cfg.control_hz / cfg.plot_hz))
        self.cloud = SourceClouds(cfg.gg_quantum_mps2)  # the G-G points, per driver
        self.stats = st.TickStats()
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
        self.views = Views(self)
        self.scene.show_track(self.track)
        self.scene.set_cars(None)
        self.h.zones.visible = bool(self.track.speed_zones)
        self.views.guided_note()
        self.views.buttons()
        self.views.models()
        if not self.baseline_ok:
            # The app still drives and records; what needs the baseline says why it cannot.
            for status in (self.h.auto_status, self.h.ab_result, self.h.job_status):
                status.content = f"**No baseline model.** {self.baseline_note}"
        self._set_driver(cfg.driver)
        if cfg.warm_up_models and self.baseline_ok:
            self.io.submit(self._background, "warm", lambda: warm_up(cfg.models_dir))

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
                self.stats.overruns += 1
                next_t = self.clock()

    # -- one step -----------------------------------------------------------------------
    def tick(self) -> None:
        t0 = self.clock()
        try:
            self._drain()
            ended, key = self.training.poll()
            if ended:
                self._select_model = key
                self.views.buttons()
                self._refresh_driver()
            if self.mode is Mode.AB and self.ab is not None:
                self._step_ab()
            else:
                self._step()
            self.views.refresh(t0)
        except Exception as e:  # noqa: BLE001 - the loop must survive anything a step does
            self._report(e, t0)
        if self._last_tick_start is not None:
            work = (self.clock() - t0) * 1000.0
            self.stats.add((t0 - self._last_tick_start) * 1000.0, work, keep=400)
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
            img = self.renderer.render(o.x_m, o.y_m, o.yaw_rad)
            self.obs[i] = o = dataclasses.replace(o, image=img)
        return o.image

    def _seen(self, i: int) -> Observation:
        self.image(i)
        return self.obs[i]

    def _step(self) -> None:
        autopiloting = self.mode is Mode.AUTOPILOT and self.autopilot is not None
        if autopiloting and not self.takeover and self.human.active():
            self._take_over()
        extra = None
        if autopiloting and not self.takeover:
            self.autopilot.driver.track = self.track  # a look-ahead PB reads the road ahead
            try:
                u = self.autopilot.driver.act(self._seen(0))
            except ValueError as e:  # PolicyError: a damaged model cannot drive on
                self.panels.notify(None, "Autopilot stopped", str(e))
                self._end_autopilot()
                return
            extra = self.autopilot.driver.last
            writing = True
        else:
            u = self.human_driver.act(self.obs[0])
            # Rows of a car nobody drives (silence), or of a takeover, are not the take's.
            writing = not self.human_driver.silent and self.recorder.source == "human"
        if self.recorder.recording:
            if writing:
                self.recorder.write(self._seen(0), u, extra)
            else:
                self.recorder.pause()
        if self.rerun.logging:
            image = self.image(0) if self.rerun.wants_image() else None
            self.rerun.log(self.obs[0], u, extra, image)
        self.last_controls = [u]
        self.obs = self.world.step([u])
        new = self.obs[0]
        if self.mode is Mode.AUTOPILOT and not self.takeover:
            self._watch_off_road(new)
        who = "autopilot" if autopiloting and not self.takeover else "you"
        self.cloud.add(who, new.ay_mps2, new.ax_mps2)
        # Sampled by simulated time: a late step must not draw the same speed twice.
        if new.frame % self._plot_every == 0:
            self.window.append(new.t_s, new.speed_mps, new.target_speed_mps)

    def _step_ab(self) -> None:
        ab = self.ab
        controls = []
        for i in (AB_B, AB_A):
            if ab.finished[i] or ab.done:
                controls.append(BRAKE)
                continue
            driver = ab.policy(i).driver
            driver.track = self.track
            obs = self._seen(i)
            u = driver.act(obs)
            ab.logs[i].add(obs, u, float(driver.last.get("guard", 0.0)))
            if i == AB_B and self.rerun.logging:
                self.rerun.log(obs, u, driver.last, obs.image if self.rerun.wants_image() else None)
            controls.append(u)
        self.last_controls = controls
        self.obs = self.world.step(controls)
        for i in (AB_B, AB_A):
            ab.after_step(
                i,
                self.obs[i],
                self.cfg.autopilot_off_road_s,
                self.cfg.ab_timeout_s,
                self.world.at_end(i),
            )
        if all(ab.finished) and not ab.done:
            table = ab.finish(self.track, (self.world.laps(AB_B), self.world.laps(AB_A)))
            self.h.ab_result.content = "**A/B finished.**\n\n" + table
            self.panels.notify(None, "A/B finished", "The style table is in the A/B tab.", "green")
            self.views.buttons()

    def _watch_off_road(self, o: Observation) -> None:
        if self.world.at_end(0):
            self._end_autopilot()
            return
        if not o.off_road:
            self.off_road_since_s = None
        elif self.off_road_since_s is None:
            self.off_road_since_s = o.t_s
        elif o.t_s - self.off_road_since_s >= self.cfg.autopilot_off_road_s:
            self.panels.notify(
                None, "Autopilot stopped", "The car left the road; you drive again.", "orange"
            )
            self._end_autopilot()

    def _take_over(self) -> None:
        self.takeover = True
        self.human.reset(self.last_controls[0], self.obs[0].speed_mps)
        self.h.hand_back.visible = True
        self.h.auto_status.content = (
            "**You took over.** Press *Hand back to autopilot* to let it drive again."
        )

    # -- commands -----------------------------------------------------------------------
    def _apply(self, cmd: st.Command) -> None:
        match cmd:
            case st.SetDriver(name=name):
                self._set_driver(name)
            case st.SetTrack(name=name):
                self._set_track(name, cmd.client_id)
            case st.SetTarget(use_zones=zones, speed_mps=v, guided=guided, seed=seed):
                self.target.use_zones, self.target.speed_mps = zones, float(v)
                self.target.set_guided(guided, int(seed))
                self.views.guided_note()
                self.views.buttons()
            case st.SetInputSource(source=source):
                self._set_input_source(source, cmd.client_id)
            case st.Record():
                self._record(cmd.client_id)
            case st.StopRecording():
                self._stop_recording()
            case st.DiscardTake():
                self._discard()
            case st.ResetCar():
                self._reset_car()
            case st.BackOnRoad():
                self._back_on_road()
            case st.StartAutopilot():
                self._start_autopilot(cmd)
            case st.StopDrive():
                self._end_drive()
            case st.HandBack():
                self._hand_back()
            case st.SetPB(on=on):
                if self.autopilot is not None:
                    self.autopilot.driver.set_pb(on)
            case st.StartAB():
                self._start_ab(cmd)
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
                self._clean(cmd)
            case st.ControlChanged():
                self.panels.show_control()
            case st.Refresh():
                self._refresh_driver()
            case st.Loaded():
                self._loaded(cmd)
            case _:
                raise ValueError(f"unknown command {cmd!r}")

    def _background(self, what: str, fn: Callable[[], Any]) -> None:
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
                self.views.sessions()
                self.views.models(self._select_model)
                self._select_model = None
                self.views.coverage()
        elif cmd.what in ("autopilot", "ab"):
            wanted, self.pending = self.pending, None
            if cmd.error:
                self.panels.notify(None, "Cannot load the model", cmd.error)
                status = self.h.auto_status if cmd.what == "autopilot" else self.h.ab_result
                status.content = f"**Cannot load the model**: {cmd.error}"
            elif wanted == cmd.what:  # not stopped or replaced meanwhile
                if cmd.what == "autopilot":
                    self._begin_autopilot(*cmd.payload)
                else:
                    self._begin_ab(*cmd.payload)
            self.views.buttons()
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
            self.h.clean_status.content = (
                f"**Not changed**: {cmd.error}" if cmd.error else cmd.payload.describe()
            )
            self._refresh_driver()

    # -- inspection and cleaning --------------------------------------------------------
    def _set_rerun(self, on: bool) -> None:
        self.rerun.on = on
        if on and self.rerun.live is None and not self.rerun.opening:
            self.rerun.opening = True
            cfg, track = self.cfg, self.track.name
            self.io.submit(self._background, "rerun", lambda: open_live(cfg, track))
        if self.rerun.live is not None or self.rerun.opening:  # else an error may be showing
            self.h.rerun_status.content = self.rerun.status()

    def _clean(self, cmd: st.CleanSession) -> None:
        rows = {r["id"]: r for r in self.driver_data.rows} if self.driver_data else {}
        row = rows.get(cmd.session_id)
        if row is None or cmd.session_id == NO_SESSION:
            self.h.clean_status.content = "Pick one of the driver's sessions first."
            return
        writer = self.recorder.writer
        if writer is not None and writer.path == row["path"]:
            self.h.clean_status.content = "**Not changed**: stop recording that take first."
            return
        path = row["path"]
        work = {
            "range": lambda: exclude_range(path, cmd.from_s, cmd.to_s),
            "session": lambda: exclude_session(path),
            "clear": lambda: clear_exclusions(path),
        }[cmd.action]
        self.io.submit(self._background, "clean", work)

    # -- driver, track, input -----------------------------------------------------------
    def _set_driver(self, name: str) -> None:
        name = name.strip()
        if self.recorder.recording and name != self.driver:
            self._stop_recording()
        try:
            self.driver = validate_driver_name(name) if name else ""
            self.h.drive_status.content = KEYS_HELP
        except InvalidNameError as e:
            self.driver = ""
            self.h.drive_status.content = f"**Invalid driver name**: {e}"
        self.driver_data = None
        self.recorder.coverage.saved = None
        self.views.sessions()
        self.views.models()
        self.views.coverage()
        self._refresh_driver()

    def _refresh_driver(self) -> None:
        if self.driver:
            d, cfg = self.driver, self.cfg
            self.io.submit(
                self._background,
                "driver",
                lambda: load_driver_data(cfg.sessions_dir, cfg.models_dir, d),
            )

    def _set_track(self, name: str, client_id: int | None) -> None:
        if name == self.track.name:
            return
        try:
            track = load_track(name)
        except TrackError as e:
            self.panels.notify(client_id, "Cannot load the track", str(e))
            return
        self._stop_everything()
        self.renderer.close()
        self.world.close()
        self.track = track
        self.renderer = Renderer(track, self.world_cfg.camera)
        self.target.set_track(track)
        self.world = World(track, self.world_cfg, 1, [self.target])
        self.obs = [self.world.observe(0)]
        self.scene.show_track(track)
        self.scene.set_cars(None)
        self._reset_plots()
        if self.rerun.live is not None:
            self.rerun.live.log_track(track.name)
        self.h.zones.visible = bool(track.speed_zones)
        self.views.guided_note()

    def _set_input_source(self, source: str, client_id: int | None) -> None:
        if source == "joystick":
            if self.joystick is None:
                from ndst_app.app.joystick import LocalJoystick

                self.joystick = LocalJoystick()
                self.joystick.start()
            self.human.joystick = self.joystick
            self.panels.notify(
                client_id,
                "Local wheel / joystick",
                "Polling the first joystick on this machine; the car brakes while none is found.",
                "blue",
            )
        self.human.source = source

    # -- recording ----------------------------------------------------------------------
    def _record(self, client_id: int | None) -> None:
        if self.recorder.recording:
            return
        if self.mode is not Mode.MANUAL:
            self.panels.notify(client_id, "Not now", "Stop the autopilot or A/B drive first.")
            return
        try:
            driver = validate_driver_name(self.h.driver.value.strip())
        except InvalidNameError as e:
            # Nothing is written for a bad name: no writer, no folder.
            self.h.drive_status.content = f"**Cannot record**: {e}"
            self.panels.notify(client_id, "Invalid driver name", str(e))
            return
        self.driver = driver
        self._open_take(driver, "human", {"input": self.human.source})

    def _open_take(self, driver: str, source: str, extra: dict[str, Any]) -> None:
        if source == "human" and self.target.guided:
            # A guided take follows the programme from its first leg, wherever the car is.
            self.target.restart()
            self.obs = [self.world.observe(0)]
        path = self.recorder.start(
            driver,
            self.track.name,
            source,
            self.obs[0].t_s,
            {"app": "ndst-app serve", "target_profile": self.target.describe(), **extra},
            describe_world(self.world),
        )
        self.h.drive_status.content = f"Recording **{driver}** on {self.track.name}: `{path.name}`"
        self.views.buttons()

    def _stop_recording(self) -> None:
        w = self.recorder.stop()
        if w is None:
            return
        self.h.drive_status.content = (
            f"Saved `{w.path.name}`: {w.frame_count} frames. *Discard take* deletes it."
        )
        self.views.buttons()
        self._refresh_driver()

    def _discard(self) -> None:
        path = self.recorder.discard()
        if path is not None:
            self.h.drive_status.content = f"Discarded `{path.name}`."
            self.views.buttons()
            self._refresh_driver()

    # -- driving modes ------------------------------------------------------------------
    def _stop_everything(self) -> None:
        self._stop_recording()
        self._end_drive()
        self.pending = None

    def _end_drive(self) -> None:
        if self.mode is Mode.AB:
            self._end_ab()
        elif self.mode is Mode.AUTOPILOT:
            self._end_autopilot()

    def _reset_car(self) -> None:
        if self.mode is Mode.AB:
            self._end_ab()
        # A reset restarts the world's clock: a take cannot go on through it.
        self._stop_recording()
        self.obs = [self.world.reset(0)]
        self.human.reset()
        self.scene.reset_camera_smoothing()
        self._reset_plots()

    def _back_on_road(self) -> None:
        if self.mode is Mode.AB:
            return
        self.obs = [self.world.reset_to_road(0)]
        self.human.reset()
        self.recorder.coverage.break_segment()
        self.scene.reset_camera_smoothing()

    def _reset_plots(self) -> None:
        self.window.clear()
        self.cloud.clear()

    def _can_drive_models(self, client_id: int | None) -> bool:
        if not self.baseline_ok:
            self.panels.notify(client_id, "No baseline", self.baseline_note)
        return self.baseline_ok

    def _start_autopilot(self, cmd: st.StartAutopilot) -> None:
        if not self._can_drive_models(cmd.client_id) or cmd.model == NO_MODEL:
            return
        if cmd.record:
            try:
                validate_driver_name(self.h.driver.value.strip())
            except InvalidNameError as e:
                self.panels.notify(cmd.client_id, "Invalid driver name", str(e))
                return
        self._stop_everything()
        self.pending = "autopilot"
        self.h.auto_status.content = f"Loading `{cmd.model}`..."
        models, vehicle, dt = self.cfg.models_dir, self.vehicle, self.dt_s
        self.io.submit(
            self._background,
            "autopilot",
            lambda: (load_policy(models, cmd.model, vehicle, dt, cmd.pb_on), cmd.record),
        )
        self.views.buttons()

    def _begin_autopilot(self, pol: LoadedPolicy, record: bool) -> None:
        self.autopilot = pol
        self.mode = Mode.AUTOPILOT
        self.takeover = False
        self.off_road_since_s = None
        pol.driver.reset()
        if self.obs[0].off_road:
            self.obs = [self.world.reset_to_road(0)]
        if record:
            self._open_take(
                validate_driver_name(self.h.driver.value.strip()),
                "policy",
                {"policy": pol.key, "driver_model": pol.describe, "pb": pol.driver.pb_enabled},
            )
        self.h.auto_status.content = f"Autopilot drives: **{pol.label}**."

    def _hand_back(self) -> None:
        if self.mode is Mode.AUTOPILOT and self.takeover:
            self.takeover = False
            self.h.hand_back.visible = False
            self.h.auto_status.content = f"Autopilot drives: **{self.autopilot.label}**."

    def _end_autopilot(self) -> None:
        if self.recorder.source == "policy":
            self._stop_recording()
        self.mode = Mode.MANUAL
        self.autopilot = None
        self.takeover = False
        self.human.reset(self.last_controls[0], self.obs[0].speed_mps)
        self.h.hand_back.visible = False
        self.h.auto_status.content = "Autopilot stopped: you drive."
        self.views.buttons()

    def _start_ab(self, cmd: st.StartAB) -> None:
        if not self._can_drive_models(cmd.client_id):
            return
        if not cmd.model.startswith("personal:"):
            self.panels.notify(
                cmd.client_id, "No personal model", "Personalize first: B is your personal model."
            )
            return
        self._stop_everything()
        self.pending = "ab"
        self.h.ab_result.content = "Loading the models..."
        models, vehicle, dt = self.cfg.models_dir, self.vehicle, self.dt_s

        def load() -> tuple:
            a = load_policy(models, "baseline", vehicle, dt, pb_on=False)
            b = load_policy(models, cmd.model, vehicle, dt, pb_on=True)
            return a, b, cmd.distance_m, cmd.start_speed_mps

        self.io.submit(self._background, "ab", load)
        self.views.buttons()

    def _reference_session(self) -> Any:
        """The driver's newest own drive on this track (the human reference), or None."""
        if self.driver_data is None:
            return None
        for s in self.driver_data.own_sessions:
            if Path(s.meta.track).stem == self.track.name and len(s) > 20:
                return s
        return None

    def _begin_ab(self, a: LoadedPolicy, b: LoadedPolicy, distance_m: float, v0: float) -> None:
        if distance_m <= 0:
            length = self.track.length_m
            distance_m = length if self.track.closed else length - 10.0
        human = self._reference_session()
        self.world.close()
        # One programme per car: a guided programme keeps the state of its stops.
        self.world = World(self.track, self.world_cfg, 2, [self.target.copy(), self.target.copy()])
        self.obs = [self.world.reset(i, 0.0, None, v0) for i in (AB_B, AB_A)]
        a.driver.reset()
        b.driver.reset()
        self.ab = ABRun(a, b, distance_m, human, self.cfg.gg_quantum_mps2)
        self.mode = Mode.AB
        self.scene.set_cars(list(LABELS), ghost_index=AB_A)
        self.h.plots.show_ab(True)
        ref = f"your drive `{human.meta.session_id}`" if human is not None else "no drive of yours"
        self.h.ab_result.content = (
            f"A/B on {self.track.name}: **A** baseline (blue) against **B** {b.label} (red), "
            f"{distance_m:.0f} m; reference: {ref}."
        )

    def _end_ab(self) -> None:
        ab, o = self.ab, self.obs[AB_B]
        self.mode = Mode.MANUAL
        self.ab = None
        self.world.close()
        self.world = World(self.track, self.world_cfg, 1, [self.target])
        self.obs = [self.world.reset(0, o.station_m, o.road_offset_m, o.speed_mps)]
        self.last_controls = self.last_controls[:1]
        self.human.reset(None, o.speed_mps)
        self.scene.set_cars(None)
        self.h.plots.show_ab(False)
        self._reset_plots()
        if ab is not None and not ab.done:
            self.h.ab_result.content = "A/B stopped before the end."
        self.views.buttons()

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
            self._stop_recording()  # the take being recorded is part of the data
        self.training.start(driver, epochs, lookahead, retrain_all_rows)
        self.views.buttons()

    # -- figures ------------------------------------------------------------------------
    def stats_dict(self) -> dict[str, Any]:
        p, w = self.stats.periods_ms, self.stats.work_ms
        lat, transit = list(self.human.latencies_ms), list(self.hub.transit_ms)
        return {
            "period_ms_p50": st.percentile(p, 50),
            "period_ms_p95": st.percentile(p, 95),
            "period_ms_max": max(p) if p else None,
            "work_ms_p50": st.percentile(w, 50),
            "work_ms_p95": st.percentile(w, 95),
            "overruns": self.stats.overruns,
            "key_to_command_ms_p50": st.percentile(lat, 50),
            "key_to_command_ms_p95": st.percentile(lat, 95),
            "key_samples": len(lat),
            "key_transit_ms_p50": st.percentile(transit, 50),
            "key_transit_ms_p95": st.percentile(transit, 95),
            "plot_updates": self.h.plots.updates,
            "errors": self.errors,
            "ticks": self.ticks,
        }
