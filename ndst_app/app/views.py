"""What the loop shows, each at its own rate: scene and chase camera, plots, HUD, camera image.

Every refresh renders a snapshot of the loop (snapshot.py) or the plain values it is given,
and writes GUI handles; none of them reads or changes the loop's own state. Rates are
wall-clock (a refresh is about what the person sees), and a late step skips a refresh rather
than sending a burst to catch up. Nothing is encoded for nobody: without a tab connected the
camera image (a JPEG per refresh) is not sent.
"""

from __future__ import annotations

import logging
import warnings
from typing import Any, Protocol

import cv2
import numpy as np

from ndst_app.app import texts
from ndst_app.app.ab import AB_A, AB_B, LABELS
from ndst_app.app.handles import NO_SESSION
from ndst_app.app.panels import Panels
from ndst_app.app.scene import SceneView
from ndst_app.app.settings import AppConfig
from ndst_app.app.snapshot import ButtonState, Snapshot
from ndst_app.app.state import Mode

log = logging.getLogger(__name__)


class ViewSource(Protocol):
    """What the periodic refreshes read (the loop)."""

    mode: Mode  # the mode in force (sets the plots' rate)

    def snapshot(self) -> Snapshot: ...

    def stats_dict(self) -> dict[str, Any]: ...

    def take_rows(self) -> int: ...

    def coverage_args(self) -> tuple[Any, Any, str]: ...


class Views:
    """The loop's GUI refreshes."""

    def __init__(self, panels: Panels, scene: SceneView, cfg: AppConfig) -> None:
        self.panels = panels
        self.scene_view = scene
        self.cfg = cfg
        self.h = panels.h
        self._due: dict[str, float] = {}
        self._pb_on: bool | None = None  # the PB state last drawn on the speed plot
        self._newest_session: str | None = None

    def _due_now(self, key: str, now: float, hz: float) -> bool:
        due = self._due.get(key, 0.0)
        if now + 1e-4 < due:
            return False
        # Keep the phase (no drift), but never schedule into the past after a stall.
        self._due[key] = max(due + 1.0 / hz, now)
        return True

    def refresh(self, now: float, source: ViewSource) -> None:
        # One wake-up of viser's event loop for the whole refresh, not one per message
        # (each costs a socket write on this thread).
        with self.panels.server.atomic():
            self._refresh(now, source)

    def _refresh(self, now: float, source: ViewSource) -> None:
        cfg = self.cfg
        ab = source.mode is Mode.AB
        due = [
            name
            for name, hz in (
                ("scene", cfg.scene_hz),
                ("plot", cfg.ab_plot_hz if ab else cfg.plot_hz),
                ("hud", cfg.hud_hz),
                ("image", cfg.panel_image_hz),
            )
            if self._due_now(name, now, hz)
        ]
        if due:
            snap = source.snapshot()
            for name in due:
                getattr(self, name if name != "plot" else "plots")(snap)
        if source.take_rows() and self._due_now("coverage", now, cfg.coverage_hz):
            self.coverage(*source.coverage_args())
        if self._due_now("stats", now, 1.0):
            self.stats(source.stats_dict())

    # -- 3D -----------------------------------------------------------------------------
    def scene(self, snap: Snapshot) -> None:
        obs = [c.obs for c in snap.cars]
        self.scene_view.update_cars([(o.x_m, o.y_m, o.yaw_rad) for o in obs])
        followed = obs[0]
        position, look_at = self.scene_view.chase_camera(
            followed.x_m, followed.y_m, followed.yaw_rad
        )
        for v in self.panels.clients():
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
        position, look_at = self.scene_view.overview()
        for v in self.panels.clients():
            if v.client.client_id == client_id:
                self.set_camera(v.client, position, look_at)

    # -- panels -------------------------------------------------------------------------
    def plots(self, snap: Snapshot) -> None:
        if snap.ab is not None:
            ab = snap.ab
            self.h.plots.update_ab(ab.a, ab.b, ab.human, ab.clouds)
            return
        live = snap.live
        self._mark_pb_switch(snap)
        self.h.plots.update_live(live.window, live.cloud, live.now, live.ahead())

    def _mark_pb_switch(self, snap: Snapshot) -> None:
        """A dot on the speed plot where the autopilot's PB went on or off (its weight crossing
        one half of the 0.5 s blend)."""
        if snap.mode is not Mode.AUTOPILOT or snap.pb_weight is None or snap.live is None:
            self._pb_on = None
            return
        on = snap.pb_weight >= 0.5
        if self._pb_on is not None and on != self._pb_on:
            snap.live.window.mark_pb(on)
        self._pb_on = on

    def image(self, snap: Snapshot) -> None:
        if not self.panels.clients():
            return  # a JPEG encode nobody would see
        if snap.mode is Mode.AB and len(snap.cars) == 2:
            imgs = []
            for i in (AB_B, AB_A):
                img = snap.frame(i).copy()
                cv2.putText(
                    img, LABELS[i], (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1
                )
                imgs.append(img)
            gap = np.full((3, imgs[0].shape[1], 3), 255, np.uint8)
            self.h.camera.image = np.vstack([imgs[0], gap, imgs[1]])
        else:
            self.h.camera.image = snap.frame(0)

    @staticmethod
    def banner(snap: Snapshot) -> texts.HudBanner:
        return texts.HudBanner(
            mode=snap.mode_label,
            recording=snap.recording,
            paused=snap.paused,
            rec_s=snap.rec_s,
            rec_frames=snap.rec_frames,
            pb_weight=snap.pb_weight,
            note=snap.note,
        )

    def hud(self, snap: Snapshot) -> None:
        cars = [
            texts.HudState(
                c.obs.speed_mps,
                c.obs.target_speed_mps,
                c.control.steering,
                c.control.throttle,
                c.control.brake,
                c.obs.lap,
                c.obs.off_road,
                c.label,
                snap.guidance,
            )  # fmt: skip
            for c in snap.cars
        ]
        self.h.hud.content = texts.hud_html(self.banner(snap), cars)

    def sessions(self, data: Any, driver: str) -> None:
        """The driver's session list and the sessions *Clean a session* offers."""
        rows = data.rows if data else []
        self.h.sessions.content = texts.sessions_markdown(rows, driver)
        ids = [r["id"] for r in rows]
        # A new take is what one most likely wants to clean; otherwise the choice stays.
        newest = ids[0] if ids else None
        keep = newest if newest != self._newest_session else None
        self._newest_session = newest
        self.panels.set_choices(self.h.clean_session, ids, keep=keep, empty=NO_SESSION)

    def models(
        self, data: Any, baseline_ok: bool, baseline_note: str, select: str | None = None
    ) -> None:
        models = data.models if data else []
        auto = (["baseline"] if baseline_ok else []) + models
        keep = select if select in models else None
        self.panels.set_choices(self.h.model, auto, keep=keep)
        self.panels.set_choices(self.h.ab_model, models, keep=keep)
        self.h.models.content = texts.models_markdown(baseline_ok, baseline_note, models)

    def coverage(self, live: Any, track: Any, driver: str) -> None:
        view = live.view(track) if driver else None
        self.h.coverage.content = texts.coverage_html(view)

    def guided_note(self, target: Any, track: Any) -> None:
        """Under the track: what it is; under the target choice: what a guided take asks for,
        and what the track cannot give (a gentle driver's top speed on short straights)."""
        self.h.track_note.content = f"*{track.description or track.name}*"
        if not target.guided:
            self.h.guided_note.content = (
                "Free driving: the set speed (or the track's zones) is the target."
            )
            return
        lines = [
            "**Guided take**: follow the target on the HUD (it says the next change and how "
            "far ahead it is; the speed plot shows the targets to come). It restarts with "
            "each take and asks for launches, stops, fast stretches and varied speeds."
        ]
        lines += [f"- {n}" for n in target.notes()]
        self.h.guided_note.content = "\n".join(lines)

    def buttons(self, b: ButtonState) -> None:
        h = self.h
        recording = b.recording
        manual = b.mode is Mode.MANUAL
        busy = b.loading
        no_model = not b.baseline_ok
        h.record.disabled = recording or not manual or busy
        # A take belongs to one driver on one track: neither changes while it records.
        h.driver.disabled = recording
        h.track.disabled = recording
        # The programme is the take's: switching it mid-take would mix two programmes.
        h.target_mode.disabled = recording
        h.guided_seed.disabled = recording or not b.guided
        h.zones.disabled = h.set_speed.disabled = b.guided
        h.stop_recording.disabled = not recording
        h.discard.disabled = not b.can_discard
        h.start_auto.disabled = no_model or busy or b.mode is Mode.AUTOPILOT
        h.stop_auto.disabled = b.mode is not Mode.AUTOPILOT
        h.start_ab.disabled = no_model or busy or b.mode is Mode.AB
        h.stop_ab.disabled = b.mode is not Mode.AB
        h.personalize.disabled = b.training or no_model
        h.cancel.disabled = not b.training
        h.pb_on.disabled = not b.pb_switchable

    def stats(self, s: dict[str, Any]) -> None:
        self.h.stats.content = texts.stats_markdown(s)
