"""The one simulation loop: owns the world and the pybullet client, steps at 20 Hz, acts.

Each step: apply queued commands, pick every car's command (person, autopilot or both A/B
policies), record the row, step the world, render only what someone needs (a neural driver's
next frame, the recorder's, the panel's at a few Hz), then refresh the GUI at its own slower
rates. Rendering is the dominant cost (10-15 ms a frame), so the world is built without a
renderer and the loop renders per car on demand through its own one.

Nothing here raises into the thread's top level: a failing step is reported in the GUI and
the loop goes on. Background work (disk, model loading) runs on an I/O thread and comes back
as `Loaded` commands; training runs in its own process (jobs.py).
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ndst_app.app import state as st
from ndst_app.app import texts
from ndst_app.app.input import HumanInput, InputHub
from ndst_app.app.jobs import PersonalizeJob
from ndst_app.app.library import (
    DriverData,
    LoadedPolicy,
    baseline_status,
    load_driver_data,
    load_policy,
    warm_up,
)
from ndst_app.app.live_coverage import LiveCoverage
from ndst_app.app.panels import INPUT_BROWSER, NO_MODEL, Panels
from ndst_app.app.plots import DistanceTrace, GGCloud, TimeWindow
from ndst_app.app.scene import SceneView
from ndst_app.app.settings import AppConfig
from ndst_app.app.state import Mode
from ndst_app.config import WorldConfig
from ndst_app.data.names import InvalidNameError, validate_driver_name
from ndst_app.data.session import SessionWriter
from ndst_app.drivers.human import HumanDriver
from ndst_app.recording import describe_world, telemetry_row
from ndst_app.sim.render import Renderer
from ndst_app.sim.track import Track, TrackError, load_track
from ndst_app.sim.world import World
from ndst_app.types import Control, Observation

log = logging.getLogger(__name__)

AB_B, AB_A = 0, 1  # car indices in an A/B world: B (personal, solid) first, A the ghost
DISTANCE_STEP_M = 5.0  # grid of the A/B speed-against-distance plot


@dataclass
class _Track:
    """A drive's arrays, for the metrics at its end."""

    cols: dict[str, list[float]] = field(
        default_factory=lambda: {
            k: []
            for k in (
                "t_s",
                "speed_mps",
                "ax_mps2",
                "ay_mps2",
                "station_m",
                "lateral_offset_m",
                "target_speed_mps",
                "steering",
                "throttle",
                "brake",
                "guard",
                "progress_m",
            )
        }
    )
    off_road: list[bool] = field(default_factory=list)

    def add(self, obs: Observation, u: Control, guard: float) -> None:
        c = self.cols
        for k in ("t_s", "speed_mps", "ax_mps2", "ay_mps2", "station_m", "lateral_offset_m"):
            c[k].append(getattr(obs, k))
        c["target_speed_mps"].append(obs.target_speed_mps)
        c["steering"].append(u.steering)
        c["throttle"].append(u.throttle)
        c["brake"].append(u.brake)
        c["guard"].append(guard)
        c["progress_m"].append(obs.progress_m)
        self.off_road.append(obs.off_road)

    def metrics(self, track: Track, laps: int) -> dict[str, Any]:
        from ndst_app.analysis.metrics import Trace, drive_metrics

        arrays = {k: np.asarray(v, float) for k, v in self.cols.items()}
        trace = Trace(**arrays, off_road=np.asarray(self.off_road, bool))
        return drive_metrics(trace, track, laps_completed=laps)


@dataclass
class ABRun:
    """An A/B drive in progress."""

    a: LoadedPolicy
    b: LoadedPolicy
    distance_m: float
    traces: list[DistanceTrace]  # per car index
    clouds: list[GGCloud]  # A, B, human (the order of the plot's series)
    human_trace: DistanceTrace | None
    human: Any  # the reference Session, or None
    rows: list[_Track] = field(default_factory=lambda: [_Track(), _Track()])
    finished: list[bool] = field(default_factory=lambda: [False, False])
    off_since_s: list[float | None] = field(default_factory=lambda: [None, None])
    done: bool = False


class SimLoop:
    """The app's simulation loop (run() in its own thread, or tick() from a test)."""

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
        self.joystick = None
        self.mode = Mode.MANUAL
        self.autopilot: LoadedPolicy | None = None
        self.takeover = False
        self.off_road_since_s: float | None = None
        self.ab: ABRun | None = None
        self.pending: str | None = None  # "autopilot" / "ab" while models load
        self.writer: SessionWriter | None = None
        self.writer_source = ""
        self.last_take: SessionWriter | None = None
        self.rec_started_t: float | None = None
        self.rec_paused = False
        self.driver = ""
        self.driver_data: DriverData | None = None
        self.live_cov = LiveCoverage()
        self.job: PersonalizeJob | None = None
        self.baseline_ok, self.baseline_note = baseline_status(cfg.models_dir)
        self.window = TimeWindow(cfg.plot_window_s, cfg.plot_hz)
        self._plot_every = max(1, round(self.world_cfg.control_hz / cfg.plot_hz))
        self.cloud = GGCloud(cfg.gg_quantum_mps2)
        self.stats = st.TickStats()
        self.ticks = 0
        self.errors = 0
        self._last_error_notice = -1e9
        self._due: dict[str, float] = {}
        self._last_tick_start: float | None = None
        self.last_controls: list[Control] = [Control(0.0, 0.0, 0.0)]
        self._select_after_refresh: str | None = None  # a new model to pick once listed
        self.ab_result_metrics: dict[str, Any] | None = None  # the last A/B's metrics

        self.track = load_track(cfg.track)
        self.renderer = Renderer(self.track, self.world_cfg.camera)
        self.target = st.SetSpeedTarget(self.track, True, float(self.h.set_speed.value))
        self.world = World(self.track, self.world_cfg, 1, [self.target])
        self.obs: list[Observation] = [self.world.observe(0)]
        self.scene.show_track(self.track)
        self.scene.set_cars(None)
        self._show_target_controls()
        self._show_buttons()
        self._show_models()
        if cfg.driver:
            self._set_driver(cfg.driver)
        else:
            self._show_sessions()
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
        if self.writer is not None:
            self.writer.close(complete=True)
            self.writer = None
        if self.job is not None and not self.job.state.finished:
            self.job.cancel()
            self.job.join(10.0)
        if self.joystick is not None:
            self.joystick.stop()
        self.io.shutdown(wait=False, cancel_futures=True)
        self.world.close()
        self.renderer.close()

    def run(self) -> None:
        # One torch thread in this process: the trainer has the other core.
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:
            pass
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
            self._poll_job()
            self._step()
            self._refresh_views(t0)
        except Exception as e:  # noqa: BLE001 - the loop must survive anything a step does
            self.errors += 1
            log.exception("simulation step failed")
            if t0 - self._last_error_notice > 5.0:
                self._last_error_notice = t0
                self.panels.notify(None, "Simulation error", f"{type(e).__name__}: {e}")
                self.h.drive_status.content = (
                    f"**Error** in the simulation step: `{type(e).__name__}: {e}`\n\n"
                    f"```\n{traceback.format_exc(limit=3)}\n```"
                )
        period = (t0 - self._last_tick_start) * 1000.0 if self._last_tick_start else None
        self._last_tick_start = t0
        if period is not None:
            self.stats.add(period, (self.clock() - t0) * 1000.0, keep=400)
        self.ticks += 1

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

    def _image(self, i: int) -> np.ndarray:
        o = self.obs[i]
        if o.image is None:
            img = self.renderer.render(o.x_m, o.y_m, o.yaw_rad)
            self.obs[i] = o = dataclasses.replace(o, image=img)
        return o.image

    def _obs_with_image(self, i: int) -> Observation:
        self._image(i)
        return self.obs[i]

    def _step(self) -> None:
        if self.mode is Mode.AB and self.ab is not None:
            self._step_ab()
            return
        obs = self.obs[0]
        extra = None
        autopiloting = self.mode is Mode.AUTOPILOT and self.autopilot is not None
        if autopiloting and not self.takeover and self.human.active():
            self._take_over()
        if self.mode is Mode.AUTOPILOT and self.autopilot is not None and not self.takeover:
            u = self.autopilot.driver.act(self._obs_with_image(0))
            extra = self.autopilot.driver.last
            writing = True
        else:
            u = self.human_driver.act(obs)
            # Rows of a car nobody drives (silent input) or of a takeover are not the take.
            writing = not self.human_driver.silent and not (
                self.mode is Mode.AUTOPILOT and self.writer_source == "policy"
            )
        if self.writer is not None:
            if writing:
                obs = self._obs_with_image(0)
                self.writer.append(telemetry_row(obs, u, extra), obs.image)
                if self.writer_source == "human":
                    self.live_cov.add_row(obs.speed_mps, obs.ax_mps2, obs.station_m)
                if self.rec_paused:
                    self.rec_paused = False
            elif not self.rec_paused:
                self.rec_paused = True
                self.live_cov.break_segment()
        self.last_controls = [u]
        self.obs = self.world.step([u])
        new = self.obs[0]
        if self.mode is Mode.AUTOPILOT and not self.takeover:
            self._watch_off_road(new)
        self.cloud.add(new.ay_mps2, new.ax_mps2)
        # Sampled by simulated time: a late step must not draw the same speed twice.
        if new.frame % self._plot_every == 0:
            self.window.append(new.t_s, new.speed_mps, new.target_speed_mps)

    def _step_ab(self) -> None:
        ab = self.ab
        assert ab is not None
        controls = []
        for i, pol in ((AB_B, ab.b), (AB_A, ab.a)):
            if ab.finished[i] or ab.done:
                controls.append(Control(0.0, 0.0, 1.0))
                continue
            obs = self._obs_with_image(i)
            u = pol.driver.act(obs)
            ab.rows[i].add(obs, u, float(pol.driver.last.get("guard", 0.0)))
            controls.append(u)
        self.last_controls = controls
        self.obs = self.world.step(controls)
        t = self.obs[0].t_s
        for i in (AB_B, AB_A):
            o = self.obs[i]
            if ab.finished[i]:
                continue
            ab.traces[i].record(o.progress_m, o.speed_mps, o.target_speed_mps)
            ab.clouds[0 if i == AB_A else 1].add(o.ay_mps2, o.ax_mps2)
            if o.off_road:
                ab.off_since_s[i] = ab.off_since_s[i] if ab.off_since_s[i] is not None else t
            else:
                ab.off_since_s[i] = None
            left_road = (
                ab.off_since_s[i] is not None
                and t - ab.off_since_s[i] >= self.cfg.autopilot_off_road_s
            )
            if (
                o.progress_m >= ab.distance_m
                or left_road
                or self.world.at_end(i)
                or t >= self.cfg.ab_timeout_s
            ):
                ab.finished[i] = True
        if all(ab.finished) and not ab.done:
            self._finish_ab()

    def _watch_off_road(self, o: Observation) -> None:
        if not o.off_road:
            self.off_road_since_s = None
            return
        if self.off_road_since_s is None:
            self.off_road_since_s = o.t_s
        elif o.t_s - self.off_road_since_s >= self.cfg.autopilot_off_road_s:
            self.panels.notify(
                None, "Autopilot stopped", "The car left the road; you drive again.", "orange"
            )
            self._end_autopilot()
        if self.world.at_end(0):
            self._end_autopilot()

    def _take_over(self) -> None:
        self.takeover = True
        last = self.last_controls[0]
        self.human.reset(last, self.obs[0].speed_mps)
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
            case st.SetTarget(use_zones=zones, speed_mps=v):
                self.target.use_zones = zones
                self.target.speed_mps = float(v)
            case st.SetInputSource(source=source):
                self._set_input_source(source, cmd.client_id)
            case st.Record():
                self._record(cmd.client_id)
            case st.StopRecording():
                self._stop_recording()
            case st.DiscardTake():
                self._discard(cmd.client_id)
            case st.ResetCar():
                self._reset_car()
            case st.BackOnRoad():
                self._back_on_road()
            case st.StartAutopilot():
                self._start_autopilot(cmd)
            case st.StopDrive():
                if self.mode is Mode.AB:
                    self._end_ab()
                elif self.mode is Mode.AUTOPILOT:
                    self._end_autopilot()
            case st.HandBack():
                if self.mode is Mode.AUTOPILOT and self.takeover:
                    self.takeover = False
                    self.h.hand_back.visible = False
                    self.h.auto_status.content = f"Autopilot drives: {self.autopilot.label}."
            case st.SetPB(on=on):
                if self.autopilot is not None:
                    self.autopilot.driver.set_pb(on)
            case st.StartAB():
                self._start_ab(cmd)
            case st.StartPersonalize(epochs=epochs):
                self._start_personalize(cmd.client_id, epochs)
            case st.CancelPersonalize():
                if self.job is not None and not self.job.state.finished:
                    self.job.cancel()
                    self.h.job_status.content = "Cancelling..."
            case st.ChaseChanged(on=on):
                if not on:
                    self._overview_camera(cmd.client_id)
                else:
                    self.scene.reset_camera_smoothing()
            case st.ControlChanged():
                self.panels.show_control()
            case st.Refresh():
                self._refresh_driver()
            case st.Loaded():
                self._loaded(cmd)
            case _:
                raise ValueError(f"unknown command {cmd!r}")

    def _background(self, what: str, fn: Callable[[], Any]) -> None:
        """Run on the I/O thread; hand the result (or the error) back to the loop."""
        try:
            self.commands.put(st.Loaded(None, what, fn()))
        except Exception as e:  # noqa: BLE001 - reported in the GUI by the loop
            log.exception("background %s failed", what)
            self.commands.put(st.Loaded(None, what, None, f"{type(e).__name__}: {e}"))

    def _loaded(self, cmd: st.Loaded) -> None:
        if cmd.what == "warm":
            return
        if cmd.what == "driver":
            if cmd.error:
                self.h.sessions.content = f"**Cannot read the sessions**: {cmd.error}"
                return
            data: DriverData = cmd.payload
            if data.driver != self.driver:
                return  # the name changed meanwhile
            self.driver_data = data
            self.live_cov.saved = data.coverage
            self._show_sessions()
            self._show_models()
            self._show_coverage()
            return
        if cmd.what in ("autopilot", "ab"):
            wanted = self.pending
            self.pending = None
            if cmd.error:
                self.panels.notify(None, "Cannot load the model", cmd.error)
                status = self.h.auto_status if cmd.what == "autopilot" else self.h.ab_result
                status.content = f"**Cannot load the model**: {cmd.error}"
                self._show_buttons()
                return
            if wanted != cmd.what:
                return  # stopped or replaced meanwhile
            if cmd.what == "autopilot":
                self._begin_autopilot(*cmd.payload)
            else:
                self._begin_ab(*cmd.payload)

    def _set_driver(self, name: str) -> None:
        name = name.strip()
        if self.writer is not None and name != self.driver:
            self._stop_recording()
        try:
            self.driver = validate_driver_name(name) if name else ""
            self.h.drive_status.content = self._keys_help()
        except InvalidNameError as e:
            self.driver = ""
            self.h.drive_status.content = f"**Invalid driver name**: {e}"
        self.driver_data = None
        self.live_cov.saved = None
        self._show_sessions()
        self._show_models()
        self._show_coverage()
        if self.driver:
            self._refresh_driver()

    def _refresh_driver(self) -> None:
        if self.driver:
            d, cfg = self.driver, self.cfg
            self.io.submit(
                self._background,
                "driver",
                lambda: load_driver_data(cfg.sessions_dir, cfg.models_dir, d),
            )

    @staticmethod
    def _keys_help() -> str:
        return (
            "Keys: **W/S** or **Up/Down** throttle and brake, **A/D** or **Left/Right** steer, "
            "**Space** brake."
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
        self.target.track = track
        self.world = World(track, self.world_cfg, 1, [self.target])
        self.obs = [self.world.observe(0)]
        self.scene.show_track(track)
        self.scene.set_cars(None)
        self._reset_plots()
        self._show_target_controls()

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

    def _show_target_controls(self) -> None:
        # Only tracks with speed zones offer them; elsewhere the set speed is the target.
        self.h.zones.visible = bool(self.track.speed_zones)

    # -- recording ----------------------------------------------------------------------
    def _record(self, client_id: int | None) -> None:
        if self.writer is not None:
            return
        if self.mode is not Mode.MANUAL:
            self.panels.notify(client_id, "Not now", "Stop the autopilot or A/B drive first.")
            return
        try:
            driver = validate_driver_name(self.h.driver.value.strip())
        except InvalidNameError as e:
            # Nothing is written for a bad name: the writer is never created.
            self.h.drive_status.content = f"**Cannot record**: {e}"
            self.panels.notify(client_id, "Invalid driver name", str(e))
            return
        self.driver = driver
        self._open_writer(driver, "human", {"input": self.human.source})

    def _open_writer(self, driver: str, source: str, extra: dict[str, Any]) -> None:
        self.writer = SessionWriter(
            self.cfg.sessions_dir,
            driver,
            self.track.name,
            source,
            self.world_cfg.control_hz,
            extra={"app": "ndst-app serve", "target_profile": self.target.describe(), **extra},
            policy_columns=source == "policy",
            **describe_world(self.world),
        )
        self.writer_source = source
        self.rec_started_t = self.obs[0].t_s
        self.rec_paused = False
        if self.last_take is not None:
            self.last_take = None
        if source == "human":
            self.live_cov.clear_take()
            self.live_cov.break_segment()
        self.h.drive_status.content = (
            f"Recording **{driver}** on {self.track.name}: `{self.writer.path.name}`"
        )
        self._show_buttons()

    def _stop_recording(self) -> None:
        if self.writer is None:
            return
        w = self.writer
        self.writer = None
        path = w.close(complete=True)
        self.last_take = w
        self.h.drive_status.content = (
            f"Saved `{path.name}`: {w.frame_count} frames. *Discard take* deletes it."
        )
        self.live_cov.clear_take()
        self._show_buttons()
        self._refresh_driver()

    def _discard(self, client_id: int | None) -> None:
        w = self.writer or self.last_take
        if w is None:
            return
        w.discard()
        self.writer = None
        self.last_take = None
        self.live_cov.clear_take()
        self.h.drive_status.content = f"Discarded `{w.path.name}`."
        self._show_buttons()
        self._refresh_driver()

    # -- driving modes ------------------------------------------------------------------
    def _stop_everything(self) -> None:
        self._stop_recording()
        if self.mode is Mode.AB:
            self._end_ab()
        elif self.mode is Mode.AUTOPILOT:
            self._end_autopilot()
        self.pending = None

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
        self.live_cov.break_segment()
        self.scene.reset_camera_smoothing()

    def _reset_plots(self) -> None:
        self.window.clear()
        self.cloud.clear()

    def _model_ready_check(self, client_id: int | None) -> bool:
        if not self.baseline_ok:
            self.panels.notify(client_id, "No baseline", self.baseline_note)
            return False
        return True

    def _start_autopilot(self, cmd: st.StartAutopilot) -> None:
        if not self._model_ready_check(cmd.client_id):
            return
        if cmd.model == NO_MODEL:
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
        self._show_buttons()

    def _begin_autopilot(self, pol: LoadedPolicy, record: bool) -> None:
        self.autopilot = pol
        self.mode = Mode.AUTOPILOT
        self.takeover = False
        self.off_road_since_s = None
        pol.driver.reset()
        if self.obs[0].off_road:
            self.obs = [self.world.reset_to_road(0)]
        if record:
            driver = validate_driver_name(self.h.driver.value.strip())
            self._open_writer(
                driver,
                "policy",
                {"policy": pol.key, "driver_model": pol.describe, "pb": pol.driver.pb_enabled},
            )
        self.h.pb_on.disabled = not pol.driver.has_pb
        self.h.auto_status.content = f"Autopilot drives: **{pol.label}**."
        self._show_buttons()

    def _end_autopilot(self) -> None:
        if self.writer is not None and self.writer_source == "policy":
            self._stop_recording()
        self.mode = Mode.MANUAL
        self.autopilot = None
        self.takeover = False
        self.human.reset(self.last_controls[0], self.obs[0].speed_mps)
        self.h.hand_back.visible = False
        self.h.auto_status.content = "Autopilot stopped: you drive."
        self._show_buttons()

    def _start_ab(self, cmd: st.StartAB) -> None:
        if not self._model_ready_check(cmd.client_id):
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
        self._show_buttons()

    def _reference_session(self) -> Any:
        """The driver's newest own drive on this track (the human reference), or None."""
        data = self.driver_data
        if data is None:
            return None
        for s in data.own_sessions:
            if Path(s.meta.track).stem == self.track.name and len(s) > 20:
                return s
        return None

    def _begin_ab(self, a: LoadedPolicy, b: LoadedPolicy, distance_m: float, v0: float) -> None:
        from ndst_app.analysis.metrics import trace_from_session

        length = self.track.length_m
        if distance_m <= 0:
            distance_m = length if self.track.closed else length - 10.0
        human = self._reference_session()
        human_trace = None
        clouds = [GGCloud(self.cfg.gg_quantum_mps2) for _ in range(3)]
        if human is not None:
            tr = trace_from_session(human, self.track)
            human_trace = DistanceTrace(DISTANCE_STEP_M, distance_m)
            progress = tr.progress_m if tr.progress_m is not None else np.zeros(len(tr))
            human_trace.fill_from(progress, tr.speed_mps)
            clouds[2].add_many(tr.ay_mps2, tr.ax_mps2)
        self.world.close()
        self.world = World(self.track, self.world_cfg, 2, [self.target, self.target])
        self.obs = [self.world.reset(i, 0.0, None, v0) for i in (AB_B, AB_A)]
        a.driver.reset()
        b.driver.reset()
        self.ab = ABRun(
            a,
            b,
            distance_m,
            [DistanceTrace(DISTANCE_STEP_M, distance_m) for _ in range(2)],
            clouds,
            human_trace,
            human,
        )
        self.mode = Mode.AB
        self.scene.set_cars(["B personal", "A baseline"], ghost_index=AB_A)
        self.h.plots.show_ab(True)
        ref = f"your drive `{human.meta.session_id}`" if human is not None else "no drive of yours"
        self.h.ab_result.content = (
            f"A/B on {self.track.name}: **A** baseline (translucent) vs **B** {b.label}, "
            f"{distance_m:.0f} m; reference: {ref}."
        )
        self._show_buttons()

    def _finish_ab(self) -> None:
        from ndst_app.analysis.metrics import session_metrics, style_fidelity

        ab = self.ab
        assert ab is not None
        ab.done = True
        ma = ab.rows[AB_A].metrics(self.track, self.world.laps(AB_A))
        mb = ab.rows[AB_B].metrics(self.track, self.world.laps(AB_B))
        mh = session_metrics(ab.human) if ab.human is not None else None
        fa = style_fidelity(ma, mh) if mh else None
        fb = style_fidelity(mb, mh) if mh else None
        self.ab_result_metrics = {"a": ma, "b": mb, "human": mh, "fid_a": fa, "fid_b": fb}
        self.h.ab_result.content = "**A/B finished.**\n\n" + texts.style_table_markdown(
            ma, mb, mh, fa, fb
        )
        self.panels.notify(None, "A/B finished", "The style table is in the A/B tab.", "green")
        self._show_buttons()

    def _end_ab(self) -> None:
        ab = self.ab
        self.mode = Mode.MANUAL
        self.ab = None
        o = self.obs[AB_B]
        self.world.close()
        self.world = World(self.track, self.world_cfg, 1, [self.target])
        self.obs = [self.world.reset(0, o.station_m, o.road_offset_m, o.speed_mps)]
        self.human.reset(None, o.speed_mps)
        self.scene.set_cars(None)
        self.h.plots.show_ab(False)
        self._reset_plots()
        if ab is not None and not ab.done:
            self.h.ab_result.content = "A/B stopped before the end."
        self._show_buttons()

    # -- personalize --------------------------------------------------------------------
    def _start_personalize(self, client_id: int | None, epochs: int) -> None:
        if self.job is not None and not self.job.state.finished:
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
        if self.writer is not None and self.writer_source == "human":
            self._stop_recording()  # the take being recorded is part of the data
        budget = dataclasses.replace(self.cfg.budget, epochs=max(1, int(epochs)))
        self.job = PersonalizeJob(driver, self.cfg.sessions_dir, self.cfg.models_dir, budget)
        self.job.start()
        self.h.progress.value = 0.0
        self.h.progress.animated = True
        self.h.job_status.content = f"Training **{driver}**'s PB ({budget.epochs} epochs max)..."
        self.h.loss_plot.data = (np.zeros(1), np.full(1, np.nan), np.full(1, np.nan))
        self._show_buttons()

    def _poll_job(self) -> None:
        job = self.job
        if job is None or job.joined:
            return
        events = job.poll()
        if not events:
            return
        s = job.state
        self.h.progress.value = round(100.0 * s.fraction, 1)
        if s.train_loss:
            self._show_loss(s)
        if not s.finished:
            eta = f", ETA {s.eta_s:.0f} s" if s.eta_s is not None else ""
            what = (
                "Reading frames and caching the baseline's features"
                if s.stage in ("features", "starting")
                else f"Epoch {s.epoch} of {s.epochs}"
            )
            last = s.train_loss[-1][1] if s.train_loss else None
            loss = f", loss {last:.4f}" if last is not None else ""
            val = f", validation {s.val_loss[-1][1]:.4f}" if s.val_loss else ""
            self.h.job_status.content = f"{what}: {100 * s.fraction:.0f} %{eta}{loss}{val}."
            return
        self.h.progress.animated = False
        if s.error:
            self.h.job_status.content = f"**Personalize failed**: {s.error}"
            self.panels.notify(None, "Personalize failed", s.error)
        elif s.cancelled:
            self.h.job_status.content = "Cancelled: no model saved."
        else:
            r = s.result or {}
            name = Path(r["model_dir"]).name
            self.h.job_status.content = (
                f"**Done**: model `{name}`, best validation loss "
                f"{r.get('best_val_loss') or float('nan'):.4f} after {r.get('epochs_done')} "
                f"epoch(s), {r.get('n_train')} training samples."
                + ("" if r.get("coverage_ok") else " Coverage had gaps (see Coverage).")
            )
            self.panels.notify(None, "Personal model ready", f"{job.driver}/{name}", "green")
            self._select_after_refresh = f"personal:{job.driver}/{name}"
        job.join(5.0)
        self._show_buttons()
        self._refresh_driver()

    def _show_loss(self, s: Any) -> None:
        xs = [x for x, _ in s.train_loss] + [x for x, _ in s.val_loss]
        order = np.argsort(xs, kind="stable")
        x = np.asarray(xs, float)[order]
        n_train = len(s.train_loss)
        train = np.full(len(xs), np.nan)
        val = np.full(len(xs), np.nan)
        train[:n_train] = [v for _, v in s.train_loss]
        val[n_train:] = [v for _, v in s.val_loss]
        self.h.loss_plot.data = (x, train[order], val[order])

    # -- views --------------------------------------------------------------------------
    def _due_now(self, key: str, now: float, hz: float) -> bool:
        due = self._due.get(key, 0.0)
        if now + 1e-4 < due:
            return False
        # Keep the phase (no drift), but never schedule into the past after a stall.
        self._due[key] = max(due + 1.0 / hz, now)
        return True

    def _refresh_views(self, now: float) -> None:
        cfg = self.cfg
        if self._due_now("scene", now, cfg.scene_hz):
            self._show_scene()
        if self._due_now("plot", now, cfg.plot_hz):
            self._show_plots()
        if self._due_now("hud", now, cfg.hud_hz):
            self._show_hud()
        if self._due_now("image", now, cfg.panel_image_hz):
            self._show_image()
        if self._due_now("coverage", now, cfg.coverage_hz) and self.live_cov.take_rows:
            self._show_coverage()
        if self._due_now("stats", now, 1.0):
            self._show_stats()

    def _show_scene(self) -> None:
        poses = [(o.x_m, o.y_m, o.yaw_rad) for o in self.obs]
        self.scene.update_cars(poses)
        followed = self.obs[0]
        position, look_at = self.scene.chase_camera(followed.x_m, followed.y_m, followed.yaw_rad)
        for v in self.panels.clients():
            if not (v.camera_ready and v.chase.value):
                continue
            try:
                with v.client.atomic():
                    v.client.camera.position = position
                    v.client.camera.look_at = look_at
            except Exception:  # noqa: BLE001 - a tab closing mid-update is not an error
                log.debug("camera update failed", exc_info=True)

    def _overview_camera(self, client_id: int | None) -> None:
        position, look_at = self.scene.overview()
        for v in self.panels.clients():
            if v.client.client_id == client_id:
                with v.client.atomic():
                    v.client.camera.position = position
                    v.client.camera.look_at = look_at

    def _show_plots(self) -> None:
        o = self.obs[0]
        if self.mode is Mode.AB and self.ab is not None:
            ab = self.ab
            self.h.plots.update_ab(ab.traces[AB_A], ab.traces[AB_B], ab.human_trace, ab.clouds)
            return
        self.h.plots.update_live(self.window, self.cloud, (o.ay_mps2, o.ax_mps2))

    def _show_image(self) -> None:
        if self.mode is Mode.AB and len(self.obs) == 2:
            imgs = []
            for i, label in ((AB_B, "B personal"), (AB_A, "A baseline")):
                img = self._image(i).copy()
                cv2.putText(img, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
                imgs.append(img)
            sep = np.full((3, imgs[0].shape[1], 3), 255, np.uint8)
            self.h.camera.image = np.vstack([imgs[0], sep, imgs[1]])
        else:
            self.h.camera.image = self._image(0)

    def _hud_banner(self) -> texts.HudBanner:
        note = ""
        if self.mode is Mode.AB:
            mode = "A/B: finished" if self.ab and self.ab.done else "A/B drive"
        elif self.mode is Mode.AUTOPILOT and self.autopilot is not None:
            mode = f"Autopilot: {self.autopilot.label}"
            if self.takeover:
                mode += " (you took over)"
        else:
            mode = "Manual"
            if self.pending:
                note = "loading the model..."
        pb = None
        if self.mode is Mode.AUTOPILOT and self.autopilot and self.autopilot.driver.has_pb:
            pb = self.autopilot.driver.pb_weight
        human_driving = self.mode is Mode.MANUAL or self.takeover
        if human_driving and self.human_driver.silent:
            note = note or (
                "Input silent (tab hidden, not in control, or no input yet): the car brakes."
                if self.hub.controller is not None or self.human.source == "joystick"
                else "Nobody drives: press Take control."
            )
        w = self.writer
        return texts.HudBanner(
            mode=mode,
            recording=w is not None,
            paused=self.rec_paused,
            rec_s=(self.obs[0].t_s - (self.rec_started_t or 0.0)) if w else 0.0,
            rec_frames=w.frame_count if w else 0,
            pb_weight=pb,
            note=note,
        )

    def _show_hud(self) -> None:
        cars = []
        labels = ("B personal", "A baseline") if self.mode is Mode.AB else ("",)
        for o, u, label in zip(self.obs, self.last_controls, labels, strict=False):
            cars.append(
                texts.HudState(
                    o.speed_mps,
                    o.target_speed_mps,
                    u.steering,
                    u.throttle,
                    u.brake,
                    o.lap,
                    o.off_road,
                    label,
                )
            )
        self.h.hud.content = texts.hud_html(self._hud_banner(), cars)

    def _show_sessions(self) -> None:
        rows = self.driver_data.rows if self.driver_data else []
        self.h.sessions.content = texts.sessions_markdown(rows, self.driver)

    def _show_models(self) -> None:
        models = self.driver_data.models if self.driver_data else []
        select = self._select_after_refresh
        if select is not None and select in models:
            self._select_after_refresh = None
        else:
            select = None
        auto = (["baseline"] if self.baseline_ok else []) + models
        self.panels.set_choices(self.h.model, auto, keep=select)
        self.panels.set_choices(self.h.ab_model, models, keep=select)
        self.h.models.content = texts.models_markdown(self.baseline_ok, self.baseline_note, models)

    def _show_coverage(self) -> None:
        view = self.live_cov.view(self.track) if self.driver else None
        self.h.coverage.content = texts.coverage_html(view)

    def _show_buttons(self) -> None:
        h = self.h
        recording = self.writer is not None
        manual = self.mode is Mode.MANUAL
        h.record.disabled = recording or not manual or self.pending is not None
        h.stop_recording.disabled = not recording
        h.discard.disabled = not (recording or self.last_take is not None)
        no_model = not self.baseline_ok
        busy = self.pending is not None
        h.start_auto.disabled = no_model or busy or self.mode is Mode.AUTOPILOT
        h.stop_auto.disabled = self.mode is not Mode.AUTOPILOT
        h.start_ab.disabled = no_model or busy or self.mode is Mode.AB
        h.stop_ab.disabled = self.mode is not Mode.AB
        training = self.job is not None and not self.job.state.finished
        h.personalize.disabled = training or no_model
        h.cancel.disabled = not training
        if self.mode is not Mode.AUTOPILOT:
            h.pb_on.disabled = False

    def stats_dict(self) -> dict[str, Any]:
        p = self.stats.periods_ms
        w = self.stats.work_ms
        lat = list(self.human.latencies_ms)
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
            "key_transit_ms_p50": st.percentile(list(self.hub.transit_ms), 50),
            "key_transit_ms_p95": st.percentile(list(self.hub.transit_ms), 95),
            "plot_updates": self.h.plots.updates,
            "errors": self.errors,
            "ticks": self.ticks,
        }

    def _show_stats(self) -> None:
        s = self.stats_dict()

        def f(v: float | None) -> str:
            return "-" if v is None else f"{v:.1f}"

        training = self.job is not None and not self.job.state.finished
        self.h.stats.content = "\n".join(
            [
                f"**Control loop** (last {len(self.stats.periods_ms)} steps, target 50 ms)"
                + (" *while training*" if training else ""),
                "",
                f"- period p50 {f(s['period_ms_p50'])} ms, p95 {f(s['period_ms_p95'])} ms, "
                f"max {f(s['period_ms_max'])} ms",
                f"- work per step p50 {f(s['work_ms_p50'])} ms, p95 {f(s['work_ms_p95'])} ms",
                f"- steps behind schedule: {s['overruns']}",
                f"- key event to applied command: p50 {f(s['key_to_command_ms_p50'])} ms, "
                f"p95 {f(s['key_to_command_ms_p95'])} ms ({s['key_samples']} keys)",
                f"- plot updates sent: {s['plot_updates']}",
                f"- input: {INPUT_BROWSER if self.human.source == 'browser' else 'local joystick'}",
            ]
        )
