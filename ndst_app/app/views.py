"""What the loop shows, each at its own rate: scene and chase camera, plots, HUD, camera image.

Every refresh reads the loop's state and writes GUI handles; none of them changes the drive.
Rates are wall-clock (a refresh is about what the person sees), and a late step skips a
refresh rather than sending a burst to catch up.
"""

from __future__ import annotations

import logging
import warnings
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ndst_app.app import texts
from ndst_app.app.ab import AB_A, AB_B, LABELS
from ndst_app.app.panels import NO_SESSION
from ndst_app.app.state import Mode

if TYPE_CHECKING:
    from ndst_app.app.loop import SimLoop

log = logging.getLogger(__name__)


class Views:
    """The loop's GUI refreshes."""

    def __init__(self, loop: SimLoop) -> None:
        self.loop = loop
        self.h = loop.h
        self._due: dict[str, float] = {}
        self._newest_session: str | None = None
        self._pb_on: bool | None = None  # the PB state last drawn on the speed plot

    def _due_now(self, key: str, now: float, hz: float) -> bool:
        due = self._due.get(key, 0.0)
        if now + 1e-4 < due:
            return False
        # Keep the phase (no drift), but never schedule into the past after a stall.
        self._due[key] = max(due + 1.0 / hz, now)
        return True

    def refresh(self, now: float) -> None:
        # One wake-up of viser's event loop for the whole refresh, not one per message
        # (each costs a socket write on this thread).
        with self.loop.panels.server.atomic():
            self._refresh(now)

    def _refresh(self, now: float) -> None:
        cfg = self.loop.cfg
        if self._due_now("scene", now, cfg.scene_hz):
            self.scene()
        if self._due_now("plot", now, cfg.plot_hz):
            self.plots()
        if self._due_now("hud", now, cfg.hud_hz):
            self.hud()
        if self._due_now("image", now, cfg.panel_image_hz):
            self.image()
        rows = self.loop.recorder.coverage.take_rows
        if self._due_now("coverage", now, cfg.coverage_hz) and rows:
            self.coverage()
        if self._due_now("stats", now, 1.0):
            self.stats()

    # -- 3D -----------------------------------------------------------------------------
    def scene(self) -> None:
        loop = self.loop
        loop.scene.update_cars([(o.x_m, o.y_m, o.yaw_rad) for o in loop.obs])
        followed = loop.obs[0]
        position, look_at = loop.scene.chase_camera(followed.x_m, followed.y_m, followed.yaw_rad)
        for v in loop.panels.clients():
            if v.chase.value:
                self.set_camera(v.client, position, look_at)

    @staticmethod
    def set_camera(client: Any, position: np.ndarray, look_at: np.ndarray) -> None:
        # A tab may close between listing the tabs and moving its camera: not an error.
        try:
            with warnings.catch_warnings(), client.atomic():
                warnings.simplefilter("ignore", UserWarning)  # "queued on a closed connection"
                client.camera.position = position
                client.camera.look_at = look_at
        except Exception:  # noqa: BLE001
            log.debug("camera update failed", exc_info=True)

    def overview_camera(self, client_id: int | None) -> None:
        position, look_at = self.loop.scene.overview()
        for v in self.loop.panels.clients():
            if v.client.client_id == client_id:
                self.set_camera(v.client, position, look_at)

    # -- panels -------------------------------------------------------------------------
    def plots(self) -> None:
        loop = self.loop
        if loop.mode is Mode.AB and loop.ab is not None:
            ab = loop.ab
            self.h.plots.update_ab(ab.traces[AB_A], ab.traces[AB_B], ab.human_trace, ab.clouds)
            return
        o = loop.obs[0]
        self._mark_pb_switch()
        self.h.plots.update_live(
            loop.window, loop.cloud, (o.ay_mps2, o.ax_mps2), self._targets_ahead(o)
        )

    def _mark_pb_switch(self) -> None:
        """A dot on the speed plot where the autopilot's PB went on or off (its weight crossing
        one half of the 0.5 s blend)."""
        loop = self.loop
        auto = loop.autopilot if loop.mode is Mode.AUTOPILOT else None
        if auto is None or not auto.driver.has_pb:
            self._pb_on = None
            return
        on = auto.driver.pb_weight >= 0.5
        if self._pb_on is not None and on != self._pb_on:
            loop.window.mark_pb(on)
        self._pb_on = on

    def _targets_ahead(self, o: Any) -> tuple[np.ndarray, np.ndarray] | None:
        """A guided take's targets over the next plot_ahead_s, placed in time at the current
        speed (5 m/s at least, so that a stop's launch still shows)."""
        loop = self.loop
        v = max(o.speed_mps, 5.0)
        ahead = loop.target.ahead(o.progress_m, v * loop.cfg.plot_ahead_s)
        if ahead is None:
            return None
        d, g = ahead
        return o.t_s + d / v, g

    def image(self) -> None:
        loop = self.loop
        if loop.mode is Mode.AB and len(loop.obs) == 2:
            imgs = []
            for i in (AB_B, AB_A):
                img = loop.image(i).copy()
                cv2.putText(
                    img, LABELS[i], (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1
                )
                imgs.append(img)
            gap = np.full((3, imgs[0].shape[1], 3), 255, np.uint8)
            self.h.camera.image = np.vstack([imgs[0], gap, imgs[1]])
        else:
            self.h.camera.image = loop.image(0)

    def banner(self) -> texts.HudBanner:
        loop = self.loop
        note = ""
        if loop.mode is Mode.AB:
            mode = "A/B: finished" if loop.ab and loop.ab.done else "A/B drive"
        elif loop.mode is Mode.AUTOPILOT and loop.autopilot is not None:
            mode = f"Autopilot: {loop.autopilot.label}"
            if loop.takeover:
                mode += " (you took over)"
        else:
            mode = "Manual"
            if loop.pending:
                note = "loading the model..."
        pb = None
        if loop.mode is Mode.AUTOPILOT and loop.autopilot and loop.autopilot.driver.has_pb:
            d = loop.autopilot.driver
            pb = d.pb_weight
            if not loop.takeover:
                note = note or texts.guard_note(d.rule_counts, d.last.get("guard", 0.0))
        human_driving = loop.mode is Mode.MANUAL or loop.takeover
        if human_driving and loop.human.source == "browser":
            note = note or texts.input_note(loop.hub.status())
        elif human_driving and loop.human_driver.silent:
            note = note or "Dead-man stop: no joystick reading on this machine, so the car brakes."
        rec = loop.recorder
        return texts.HudBanner(
            mode=mode,
            recording=rec.recording,
            paused=rec.paused,
            rec_s=(loop.obs[0].t_s - (rec.started_t_s or 0.0)) if rec.recording else 0.0,
            rec_frames=rec.frames,
            pb_weight=pb,
            note=note,
        )

    def hud(self) -> None:
        loop = self.loop
        ab = loop.mode is Mode.AB
        labels = LABELS if ab else ("",)
        guidance = None if ab else loop.target.upcoming(loop.obs[0].progress_m)
        cars = [
            texts.HudState(
                o.speed_mps,
                o.target_speed_mps,
                u.steering,
                u.throttle,
                u.brake,
                o.lap,
                o.off_road,
                label,
                guidance,
            )  # fmt: skip
            for o, u, label in zip(loop.obs, loop.last_controls, labels, strict=False)
        ]
        self.h.hud.content = texts.hud_html(self.banner(), cars)

    def sessions(self) -> None:
        data = self.loop.driver_data
        rows = data.rows if data else []
        self.h.sessions.content = texts.sessions_markdown(rows, self.loop.driver)
        ids = [r["id"] for r in rows]
        # A new take is what one most likely wants to clean; otherwise the choice stays.
        newest = ids[0] if ids else None
        keep = newest if newest != self._newest_session else None
        self._newest_session = newest
        self.loop.panels.set_choices(self.h.clean_session, ids, keep=keep, empty=NO_SESSION)

    def models(self, select: str | None = None) -> None:
        loop = self.loop
        models = loop.driver_data.models if loop.driver_data else []
        auto = (["baseline"] if loop.baseline_ok else []) + models
        keep = select if select in models else None
        loop.panels.set_choices(self.h.model, auto, keep=keep)
        loop.panels.set_choices(self.h.ab_model, models, keep=keep)
        self.h.models.content = texts.models_markdown(loop.baseline_ok, loop.baseline_note, models)

    def coverage(self) -> None:
        loop = self.loop
        view = loop.recorder.coverage.view(loop.track) if loop.driver else None
        self.h.coverage.content = texts.coverage_html(view)

    def guided_note(self) -> None:
        """Under the track: what it is; under the target choice: what a guided take asks for,
        and what the track cannot give (a gentle driver's top speed on short straights)."""
        loop = self.loop
        self.h.track_note.content = f"*{loop.track.description or loop.track.name}*"
        if not loop.target.guided:
            self.h.guided_note.content = (
                "Free driving: the set speed (or the track's zones) is the target."
            )
            return
        lines = [
            "**Guided take**: follow the target on the HUD (it says the next change and how "
            "far ahead it is; the speed plot shows the targets to come). It restarts with "
            "each take and asks for launches, stops, fast stretches and varied speeds."
        ]
        lines += [f"- {n}" for n in loop.target.notes()]
        self.h.guided_note.content = "\n".join(lines)

    def buttons(self) -> None:
        loop, h = self.loop, self.h
        recording = loop.recorder.recording
        manual = loop.mode is Mode.MANUAL
        busy = loop.pending is not None
        no_model = not loop.baseline_ok
        h.record.disabled = recording or not manual or busy
        # A take belongs to one driver on one track: neither changes while it records.
        h.driver.disabled = recording
        h.track.disabled = recording
        # The programme is the take's: switching it mid-take would mix two programmes.
        h.target_mode.disabled = recording
        h.guided_seed.disabled = recording or not loop.target.guided
        h.zones.disabled = h.set_speed.disabled = loop.target.guided
        h.stop_recording.disabled = not recording
        h.discard.disabled = not (recording or loop.recorder.last_take is not None)
        h.start_auto.disabled = no_model or busy or loop.mode is Mode.AUTOPILOT
        h.stop_auto.disabled = loop.mode is not Mode.AUTOPILOT
        h.start_ab.disabled = no_model or busy or loop.mode is Mode.AB
        h.stop_ab.disabled = loop.mode is not Mode.AB
        h.personalize.disabled = loop.training.busy or no_model
        h.cancel.disabled = not loop.training.busy
        if loop.mode is Mode.AUTOPILOT and loop.autopilot is not None:
            h.pb_on.disabled = not loop.autopilot.driver.has_pb
        else:
            h.pb_on.disabled = False

    def stats(self) -> None:
        s = self.loop.stats_dict()

        def f(v: float | None) -> str:
            return "-" if v is None else f"{v:.1f}"

        training = " *while training*" if self.loop.training.busy else ""
        self.h.stats.content = "\n".join(
            [
                f"**Control loop** (last {len(self.loop.stats.periods_ms)} steps, "
                f"target 50 ms){training}",
                "",
                f"- period p50 {f(s['period_ms_p50'])} ms, p95 {f(s['period_ms_p95'])} ms, "
                f"max {f(s['period_ms_max'])} ms",
                f"- work per step p50 {f(s['work_ms_p50'])} ms, p95 {f(s['work_ms_p95'])} ms",
                f"- steps behind schedule: {s['overruns']}",
                f"- key event to applied command: p50 {f(s['key_to_command_ms_p50'])} ms, "
                f"p95 {f(s['key_to_command_ms_p95'])} ms ({s['key_samples']} key events)",
                f"- of which key event to server: p50 {f(s['key_transit_ms_p50'])} ms",
                f"- plot updates sent: {s['plot_updates']}",
            ]
        )
