"""What the GUI shows of the loop at one moment, as plain values the views render.

The loop builds a snapshot when a refresh is due (`snapshot_of`, `buttons_of` and `stats_of`
below are the only code that reads the loop for the GUI); views.py renders it and never reads
the loop's own state, so what the GUI shows and how the loop keeps it can change apart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ndst_app.app import texts
from ndst_app.app.ab import AB_A, AB_B, LABELS
from ndst_app.app.plots import DistanceTrace, GGCloud, SourceClouds, TimeWindow
from ndst_app.app.state import Guidance, Mode
from ndst_app.app.stats import percentile
from ndst_app.types import Control, Observation

if TYPE_CHECKING:
    from ndst_app.app.loop import SimLoop


@dataclass(frozen=True)
class CarView:
    """One car as the HUD and the 3D view show it."""

    obs: Observation  # its state now
    control: Control  # the command it drove the last step with
    label: str  # "A baseline", "B personal"; "" for the single car


@dataclass(frozen=True)
class LivePlots:
    """The speed and G-G plots of the single car."""

    window: TimeWindow  # speed and target over the last minute
    cloud: SourceClouds  # the drive's G-G points, per driver
    now: tuple[float, float]  # (ay, ax) m/s^2 this step
    # A guided take's targets to come (t_s, m/s), or None; computed only when plotted.
    ahead: Callable[[], tuple[np.ndarray, np.ndarray] | None]


@dataclass(frozen=True)
class ABPlots:
    """A/B's plots against distance."""

    a: DistanceTrace  # the baseline's speed
    b: DistanceTrace  # the personal model's speed
    human: DistanceTrace | None  # the driver's own drive on this track, None without one
    clouds: list[GGCloud]  # A, B, human


@dataclass(frozen=True)
class Snapshot:
    """The periodic views' input (scene, plots, HUD, camera image)."""

    mode: Mode
    cars: tuple[CarView, ...]  # car 0 first (B in A/B)
    frame: Callable[[int], np.ndarray]  # car i's camera image now (rendered at most once)
    mode_label: str  # the banner's "Manual", "Autopilot: ...", "A/B drive"
    note: str  # the banner's warning ("" when none)
    pb_weight: float | None  # the autopilot's PB weight, None without a PB
    recording: bool
    paused: bool  # the take pauses (nobody drives)
    rec_s: float  # simulated seconds since the take started
    rec_frames: int
    guidance: Guidance | None  # a guided take's next change (single car only)
    live: LivePlots | None  # None in A/B
    ab: ABPlots | None  # None outside A/B


@dataclass(frozen=True)
class ButtonState:
    """What the buttons' enabled states depend on."""

    mode: Mode
    recording: bool
    loading: bool  # a model is loading for the autopilot or A/B
    baseline_ok: bool
    guided: bool  # the Drive tab's target is a guided programme
    can_discard: bool  # the current driver has a take to discard
    training: bool  # a Personalize job runs
    pb_switchable: bool  # the PB toggle does something now


def buttons_of(loop: SimLoop) -> ButtonState:
    pol = loop.autopilot
    return ButtonState(
        mode=loop.mode,
        recording=loop.recorder.recording,
        loading=loop.pending is not None,
        baseline_ok=loop.baseline_ok,
        guided=loop.target.guided,
        can_discard=loop.recorder.take_of(loop.driver) is not None,
        training=loop.training.busy,
        pb_switchable=pol.driver.has_pb if pol is not None else True,
    )


def _banner(loop: SimLoop) -> tuple[str, float | None]:
    """The banner's warning and the autopilot's PB weight (None without a PB)."""
    note, pb = "", None
    if loop.mode is Mode.MANUAL and loop.pending:
        note = "loading the model..."
    pol = loop.autopilot
    if pol is not None and pol.driver.has_pb:
        d = pol.driver
        pb = d.pb_weight
        if not loop.takeover:
            note = texts.guard_note(d.rule_counts, d.last.get("guard", 0.0))
    human_driving = loop.mode is Mode.MANUAL or loop.takeover
    if human_driving and loop.human.source == "browser":
        note = note or texts.input_note(loop.hub.status())
    elif human_driving and loop.human_driver.silent:
        note = note or "Dead-man stop: no joystick reading on this machine, so the car brakes."
    return note, pb


def _targets_ahead(loop: SimLoop, o: Observation) -> tuple[np.ndarray, np.ndarray] | None:
    """A guided take's targets over the next plot_ahead_s, placed in time at the current
    speed (5 m/s at least, so that a stop's launch still shows)."""
    v = max(o.speed_mps, 5.0)
    ahead = loop.target.ahead(o.progress_m, v * loop.cfg.plot_ahead_s)
    if ahead is None:
        return None
    d, g = ahead
    return o.t_s + d / v, g


def snapshot_of(loop: SimLoop) -> Snapshot:
    ab = loop.ab
    labels = LABELS if ab is not None else ("",)
    cars = tuple(
        CarView(o, u, label)
        for o, u, label in zip(loop.obs, loop.last_controls, labels, strict=False)
    )
    note, pb = _banner(loop)
    rec, o = loop.recorder, loop.obs[0]
    live = abp = None
    if ab is None:
        live = LivePlots(
            loop.window, loop.cloud, (o.ay_mps2, o.ax_mps2), lambda: _targets_ahead(loop, o)
        )
    else:
        abp = ABPlots(ab.traces[AB_A], ab.traces[AB_B], ab.human_trace, ab.clouds)
    return Snapshot(
        mode=loop.mode,
        cars=cars,
        frame=loop.image,
        mode_label=loop.drive.label(),
        note=note,
        pb_weight=pb,
        recording=rec.recording,
        paused=rec.paused,
        rec_s=(o.t_s - (rec.started_t_s or 0.0)) if rec.recording else 0.0,
        rec_frames=rec.frames,
        guidance=None if ab is not None else loop.target.upcoming(o.progress_m),
        live=live,
        ab=abp,
    )


def stats_of(loop: SimLoop) -> dict[str, Any]:
    now = loop.clock()
    loop.stats.add_plot_count(now, loop.h.plots.updates)
    r = loop.stats.rates(now)
    lat, transit = list(loop.human.latencies_ms), list(loop.hub.transit_ms)
    return {
        **asdict(r),
        "key_to_command_ms_p50": percentile(lat, 50),
        "key_to_command_ms_p95": percentile(lat, 95),
        "key_samples": len(lat),
        "key_transit_ms_p50": percentile(transit, 50),
        "key_transit_ms_p95": percentile(transit, 95),
        "training": loop.training.busy,
        "errors": loop.errors,
        "ticks": loop.ticks,
    }
