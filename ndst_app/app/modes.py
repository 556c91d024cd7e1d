"""Who drives: the person (manual), a neural driver (autopilot) or both A/B policies.

One mode object is in force at a time in the loop. Each owns what only it needs (the loaded
policy and the takeover state; the A/B run and car A's render process) and does one control
step with the loop's world, recorder and GUI. The functions at the end start and end the
drives for the loop's commands: a model loads on the I/O thread and the drive begins when it
has landed (`begin_*`), at a step boundary.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ndst_app.app import state as st
from ndst_app.app.ab import AB_A, AB_B, LABELS, ABRun
from ndst_app.app.handles import NO_MODEL
from ndst_app.app.library import LoadedPolicy, load_policy
from ndst_app.app.loaded import ABLoad, AutopilotLoad
from ndst_app.app.render_worker import FramesAhead, start_worker
from ndst_app.app.state import Mode
from ndst_app.data.names import InvalidNameError, validate_driver_name
from ndst_app.drivers.neural import act_pair, shares_bdm
from ndst_app.sim.world import World
from ndst_app.types import Control, Observation

if TYPE_CHECKING:
    from ndst_app.app.loop import SimLoop

BRAKE = Control(0.0, 0.0, 1.0)


def drive_one_car(
    loop: SimLoop, u: Control, extra: dict[str, float] | None, writing: bool
) -> Observation:
    """Record, log and step the single car with command u; returns its new observation.
    `extra` (the policy's row) is given when the autopilot drives: its G-G points are its own."""
    if loop.recorder.recording:
        if writing:
            loop.recorder.write(loop.seen(0), u, extra)
        else:
            loop.recorder.pause()
    if loop.rerun.logging:
        image = loop.image(0) if loop.rerun.wants_image() else None
        loop.rerun.log(loop.obs[0], u, extra, image)
    loop.last_controls = [u]
    loop.obs = loop.world.step([u])
    new = loop.obs[0]
    loop.cloud.add("you" if extra is None else "autopilot", new.ay_mps2, new.ax_mps2)
    # Sampled by simulated time: a late step must not draw the same speed twice.
    if new.frame % loop.plot_every == 0:
        loop.window.append(new.t_s, new.speed_mps, new.target_speed_mps)
    return new


class ManualMode:
    """A person drives car 0 (keyboard, gamepad, wheel) and may record a take."""

    kind = Mode.MANUAL

    def step(self, loop: SimLoop) -> None:
        u = loop.human_driver.act(loop.obs[0])
        # Rows of a car nobody drives (silence) are not the take's.
        writing = not loop.human_driver.silent and loop.recorder.source == "human"
        new = drive_one_car(loop, u, None, writing)
        if loop.recorder.recording:
            loop.ahead.ask(new.x_m, new.y_m, new.yaw_rad)  # the take's next frame

    def frame(self, i: int, o: Observation) -> np.ndarray | None:
        return None

    def label(self) -> str:
        return "Manual"

    def end(self, loop: SimLoop) -> None:
        pass


class AutopilotMode:
    """A neural driver drives car 0 from its camera; any drive key takes over."""

    kind = Mode.AUTOPILOT

    def __init__(self, policy: LoadedPolicy) -> None:
        self.policy = policy
        self.takeover = False  # the person drives during the autopilot drive
        self.off_road_since_s: float | None = None

    def step(self, loop: SimLoop) -> None:
        if not self.takeover and loop.human.active():
            take_over(loop)
        if self.takeover:
            u = loop.human_driver.act(loop.obs[0])
            # A takeover's rows are not the autopilot's (nor the person's take).
            writing = not loop.human_driver.silent and loop.recorder.source == "human"
            drive_one_car(loop, u, None, writing)
            return
        driver = self.policy.driver
        driver.track = loop.track  # a look-ahead PB reads the road ahead
        try:
            u = driver.act(loop.seen(0))
        except ValueError as e:  # PolicyError: a damaged model cannot drive on
            loop.panels.notify(None, "Autopilot stopped", str(e))
            loop.end_drive()
            return
        new = drive_one_car(loop, u, driver.last, True)
        loop.ahead.ask(new.x_m, new.y_m, new.yaw_rad)  # the policy's next frame
        self._watch_off_road(loop, new)

    def _watch_off_road(self, loop: SimLoop, o: Observation) -> None:
        if loop.world.at_end(0):
            loop.end_drive()
            return
        if not o.off_road:
            self.off_road_since_s = None
        elif self.off_road_since_s is None:
            self.off_road_since_s = o.t_s
        elif o.t_s - self.off_road_since_s >= loop.cfg.autopilot_off_road_s:
            loop.panels.notify(
                None, "Autopilot stopped", "The car left the road; you drive again.", "orange"
            )
            loop.end_drive()

    def frame(self, i: int, o: Observation) -> np.ndarray | None:
        return None

    def label(self) -> str:
        text = f"Autopilot: {self.policy.label}"
        return text + " (you took over)" if self.takeover else text

    def end(self, loop: SimLoop) -> None:
        if loop.recorder.source == "policy":
            loop.stop_recording()
        loop.human.reset(loop.last_controls[0], loop.obs[0].speed_mps)
        loop.h.hand_back.visible = False
        loop.h.auto_status.content = "Autopilot stopped: you drive."


class ABMode:
    """A (baseline) and B (personal) drive the same road at once, in a world of two cars.

    Both cars' next frames are asked of render processes right after each step (car A's own,
    car B's the loop's), so they render while the loop refreshes the GUI and waits for the
    next step; both frames then go through the shared BDM as one batch when A's BDM is B's."""

    kind = Mode.AB

    def __init__(self, run: ABRun, frames: FramesAhead, shared_bdm: bool = False) -> None:
        self.run = run
        self.frames = frames  # car A's next frame
        self.shared_bdm = shared_bdm  # both cars' frames go through the BDM as one batch

    def step(self, loop: SimLoop) -> None:
        ab = self.run
        active = [i for i in (AB_B, AB_A) if not (ab.finished[i] or ab.done)]
        drivers = {i: ab.policy(i).driver for i in active}
        seen = {i: loop.seen(i) for i in active}
        for d in drivers.values():
            d.track = loop.track
        if len(active) == 2 and self.shared_bdm:
            pair = act_pair(drivers[AB_B], drivers[AB_A], seen[AB_B], seen[AB_A])
            u = {AB_B: pair[0], AB_A: pair[1]}
        else:
            u = {i: drivers[i].act(seen[i]) for i in active}
        for i in active:
            ab.logs[i].add(seen[i], u[i], float(drivers[i].last.get("guard", 0.0)))
        if AB_B in u and loop.rerun.logging:
            image = seen[AB_B].image if loop.rerun.wants_image() else None
            loop.rerun.log(seen[AB_B], u[AB_B], drivers[AB_B].last, image)
        controls = [u.get(i, BRAKE) for i in (AB_B, AB_A)]
        loop.last_controls = controls
        loop.obs = loop.world.step(controls)
        a, b = loop.obs[AB_A], loop.obs[AB_B]
        self.frames.ask(a.x_m, a.y_m, a.yaw_rad)
        loop.ahead.ask(b.x_m, b.y_m, b.yaw_rad)
        for i in (AB_B, AB_A):
            ab.after_step(
                i,
                loop.obs[i],
                loop.cfg.autopilot_off_road_s,
                loop.cfg.ab_timeout_s,
                loop.world.at_end(i),
            )
        if all(ab.finished) and not ab.done:
            table = ab.finish(loop.track, (loop.world.laps(AB_B), loop.world.laps(AB_A)))
            loop.h.ab_result.content = "**A/B finished.**\n\n" + table
            loop.panels.notify(None, "A/B finished", "The style table is in the A/B tab.", "green")
            loop.views.buttons(loop.button_state())

    def frame(self, i: int, o: Observation) -> np.ndarray | None:
        return self.frames.take(i, (o.x_m, o.y_m, o.yaw_rad))

    def label(self) -> str:
        return "A/B: finished" if self.run.done else "A/B drive"

    def end(self, loop: SimLoop) -> None:
        self.frames.close()
        leave_ab(loop, self.run)


# -- starting and ending the drives (the loop's commands) --------------------------------------
def can_drive_models(loop: SimLoop, client_id: int | None) -> bool:
    if not loop.baseline_ok:
        loop.panels.notify(client_id, "No baseline", loop.baseline_note)
    return loop.baseline_ok


# -- autopilot ----------------------------------------------------------------------
def start_autopilot(loop: SimLoop, cmd: st.StartAutopilot) -> None:
    if not can_drive_models(loop, cmd.client_id) or cmd.model == NO_MODEL:
        return
    if cmd.record:
        try:
            validate_driver_name(loop.h.driver.value.strip())
        except InvalidNameError as e:
            loop.panels.notify(cmd.client_id, "Invalid driver name", str(e))
            return
    loop.stop_everything()
    loop.pending = "autopilot"
    loop.h.auto_status.content = f"Loading `{cmd.model}`..."
    models, vehicle, dt = loop.cfg.models_dir, loop.vehicle, loop.dt_s

    def load() -> AutopilotLoad:
        return AutopilotLoad(load_policy(models, cmd.model, vehicle, dt, cmd.pb_on), cmd.record)

    loop.io.submit(loop.background, "autopilot", load)
    loop.views.buttons(loop.button_state())


def begin_autopilot(loop: SimLoop, load: AutopilotLoad) -> None:
    pol = load.policy
    loop.drive = AutopilotMode(pol)
    pol.driver.reset()
    if loop.obs[0].off_road:
        loop.obs = [loop.world.reset_to_road(0)]
    if load.record:
        loop.tab.open_take(
            validate_driver_name(loop.h.driver.value.strip()),
            "policy",
            {"policy": pol.key, "driver_model": pol.describe, "pb": pol.driver.pb_enabled},
        )
    loop.h.auto_status.content = f"Autopilot drives: **{pol.label}**."


def take_over(loop: SimLoop) -> None:
    """A drive key during the autopilot: the person drives from the command in force."""
    loop.drive.takeover = True
    loop.human.reset(loop.last_controls[0], loop.obs[0].speed_mps)
    loop.h.hand_back.visible = True
    loop.h.auto_status.content = (
        "**You took over.** Press *Hand back to autopilot* to let it drive again."
    )


def hand_back(loop: SimLoop) -> None:
    if loop.takeover:
        loop.drive.takeover = False
        loop.h.hand_back.visible = False
        loop.h.auto_status.content = f"Autopilot drives: **{loop.autopilot.label}**."


# -- A/B ----------------------------------------------------------------------------
def start_ab(loop: SimLoop, cmd: st.StartAB) -> None:
    if not can_drive_models(loop, cmd.client_id):
        return
    if not cmd.model.startswith("personal:"):
        loop.panels.notify(
            cmd.client_id, "No personal model", "Personalize first: B is your personal model."
        )
        return
    loop.stop_everything()
    loop.pending = "ab"
    loop.h.ab_result.content = "Loading the models..."
    models, vehicle, dt = loop.cfg.models_dir, loop.vehicle, loop.dt_s
    ahead, track, camera = loop.cfg.render_ahead, loop.track, loop.world_cfg.camera

    def load() -> ABLoad:
        a = load_policy(models, "baseline", vehicle, dt, pb_on=False)
        b = load_policy(models, cmd.model, vehicle, dt, pb_on=True)
        worker = start_worker(track, camera) if ahead else None
        shared = shares_bdm(b.driver, a.driver)
        return ABLoad(a, b, cmd.distance_m, cmd.start_speed_mps, worker, shared)

    loop.io.submit(loop.background, "ab", load)
    loop.views.buttons(loop.button_state())


def reference_session(loop: SimLoop) -> Any:
    """The driver's newest own drive on this track (the human reference), or None."""
    if loop.driver_data is None:
        return None
    for s in loop.driver_data.own_sessions:
        if Path(s.meta.track).stem == loop.track.name and len(s) > 20:
            return s
    return None


def begin_ab(loop: SimLoop, load: ABLoad) -> None:
    distance_m = load.distance_m
    if distance_m <= 0:
        length = loop.track.length_m
        distance_m = length if loop.track.closed else length - 10.0
    human = reference_session(loop)
    loop.world.close()
    # One programme per car: a guided programme keeps the state of its stops.
    loop.world = World(loop.track, loop.world_cfg, 2, [loop.target.copy(), loop.target.copy()])
    v0 = load.start_speed_mps
    loop.obs = [loop.world.reset(i, 0.0, None, v0) for i in (AB_B, AB_A)]
    load.a.driver.reset()
    load.b.driver.reset()
    run = ABRun(load.a, load.b, distance_m, human, loop.cfg.gg_quantum_mps2)
    loop.drive = ABMode(run, FramesAhead(AB_A, load.worker), load.shared_bdm)
    loop.scene.set_cars(list(LABELS), ghost_index=AB_A)
    loop.h.plots.show_ab(True)
    ref = f"your drive `{human.meta.session_id}`" if human is not None else "no drive of yours"
    loop.h.ab_result.content = (
        f"A/B on {loop.track.name}: **A** baseline (blue) against **B** "
        f"{load.b.label} (red), {distance_m:.0f} m; reference: {ref}."
    )


def leave_ab(loop: SimLoop, run: ABRun) -> None:
    """Back to one car where B was (ABMode.end)."""
    o = loop.obs[AB_B]
    loop.world.close()
    loop.world = World(loop.track, loop.world_cfg, 1, [loop.target])
    loop.obs = [loop.world.reset(0, o.station_m, o.road_offset_m, o.speed_mps)]
    loop.last_controls = loop.last_controls[:1]
    loop.human.reset(None, o.speed_mps)
    loop.scene.set_cars(None)
    loop.h.plots.show_ab(False)
    loop.reset_plots()
    if not run.done:
        loop.h.ab_result.content = "A/B stopped before the end."
