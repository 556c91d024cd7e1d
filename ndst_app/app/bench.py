"""Speed figures of the app: loop period by mode, with a training job, key latency, plot rate.

    python -m ndst_app.app.bench [--seconds S] [--browser] [--models-dir DIR] [--json]

Runs the real app in this process on a free port, with a throwaway sessions folder (and a
small untrained baseline when the models folder has none). Each scenario runs the paced 20 Hz
loop for S seconds and reports the step period (start to start, p50/p95/p99) and the work per
step: manual (a take recorded with keys held), autopilot (baseline), A/B (baseline against a
one-epoch PB), then the three again while Personalize trains in the background; and how long
Cancel takes to end the job, in training and while the features are cached. With --browser a
headless Chromium is connected (the GUI's costs included), the manual drive is driven by real
key presses, and the key-event-to-applied-command latency and the plot refreshes that reach the
browser are measured as well.
Figures, not pass/fail: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from ndst_app.app import state as st
from ndst_app.app.server import App
from ndst_app.app.settings import AppConfig
from ndst_app.app.state import Mode
from ndst_app.app.stats import percentile

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]

# Counts the uPlot redraws the page receives (viser keeps each chart under __viserTestpoints).
_COUNT_PLOTS_JS = """() => {
  window.__ndstPlotSets = window.__ndstPlotSets || 0;
  const wrap = () => {
    const reg = (window.__viserTestpoints || {}).uplots || {};
    for (const k of Object.keys(reg)) {
      const c = reg[k].chart;
      if (c && !c.__ndstWrapped) {
        const orig = c.setData.bind(c);
        // Count new data only (a resize re-sets the same arrays).
        c.setData = (d, r) => {
          if (d !== c.__ndstLast) { window.__ndstPlotSets++; c.__ndstLast = d; }
          return orig(d, r);
        };
        c.__ndstWrapped = true;
      }
    }
  };
  wrap();
  if (!window.__ndstWrapTimer) window.__ndstWrapTimer = setInterval(wrap, 500);
}"""


def ensure_baseline(models_dir: Path) -> None:
    """An untrained BDM when there is none (the figures are about speed, not driving)."""
    if (models_dir / "baseline" / "model.pt").is_file():
        return
    import torch

    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.checkpoint import save_model
    from ndst_app.nn.preprocess import ActionScale

    torch.manual_seed(0)
    save_model(models_dir / "baseline", BDM(), {"action_scale": ActionScale()})


def record_scripted(sessions_dir: Path, driver: str, seconds: float, seed: int) -> None:
    """A scripted session to personalize from (the trainer needs data to chew on)."""
    from ndst_app.config import WorldConfig
    from ndst_app.data.session import SessionWriter
    from ndst_app.drivers.scripted import PRESETS, ScriptedDriver
    from ndst_app.recording import StopRule, describe_world, run_drive
    from ndst_app.sim.targets import ConstantTarget
    from ndst_app.sim.track import load_track
    from ndst_app.sim.world import World

    track = load_track("circuit-train")
    config = WorldConfig()
    # A constant set speed: RandomZones never starts its first zone from the start line
    # (the start projects to a progress of -1e-12, short of the zone end at 0).
    with World(track, config, profiles=[ConstantTarget(18.0)]) as world:
        driver_ = ScriptedDriver(track, PRESETS["style-b"], config.vehicle, config.dt_s, seed)
        writer = SessionWriter(
            sessions_dir, driver, track.name, "scripted", config.control_hz, **describe_world(world)
        )
        run_drive(world, driver_, StopRule(duration_s=seconds), writer)


class FakeKeys:
    """Key states sent to the hub at 20 Hz, as a tab would (for runs without a browser)."""

    def __init__(self, app: App, client_id: int = 1) -> None:
        self.app, self.cid = app, client_id
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        app.hub.set_controller(client_id)

    def __enter__(self) -> FakeKeys:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        # Keys released, as a tab would say: a held key would take the next autopilot over.
        msg = {"seq": 10**9, "keys": [], "ev_seq": 0, "ev_ms": 0, "ms": time.time() * 1000}
        self.app.hub.update(self.cid, json.dumps(msg))

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            seq += 1
            phase = seq % 100
            # Mostly throttle, a steer each way, then a brake: 5 s per cycle.
            keys = ["KeyW"]
            if 40 <= phase < 48:
                keys.append("KeyA")
            elif 80 <= phase < 88:
                keys.append("KeyD")
            elif phase >= 90:
                keys = ["KeyS"]
            msg = {"seq": seq, "keys": keys, "ev_seq": 0, "ev_ms": 0, "ms": time.time() * 1000}
            self.app.hub.update(self.cid, json.dumps(msg))
            self._stop.wait(0.05)


def _wait(pred: Any, timeout_s: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.05)
    return False


def _measure(app: App, seconds: float) -> dict[str, float | None]:
    """The loop's figures over `seconds` (every step, not only the Stats tab's last 10 s)."""
    loop = app.loop
    steps: list[tuple[float, float, float]] = []
    behind0 = loop.stats.behind_total
    plots0 = loop.h.plots.updates
    t0 = time.monotonic()
    last = loop.clock()
    while time.monotonic() - t0 < seconds:
        time.sleep(min(1.0, max(0.0, seconds - (time.monotonic() - t0))))
        new = loop.stats.steps_after(last)
        if new:
            steps += new
            last = new[-1][0]
    periods = [p for _, p, _ in steps]
    work = [w for _, _, w in steps]
    wall = time.monotonic() - t0
    return {
        "steps": len(steps),
        "period_ms_p50": percentile(periods, 50),
        "period_ms_p95": percentile(periods, 95),
        "period_ms_p99": percentile(periods, 99),
        "period_ms_max": max(periods) if periods else None,
        "work_ms_p50": percentile(work, 50),
        "work_ms_p95": percentile(work, 95),
        "behind_per_min": (loop.stats.behind_total - behind0) * 60.0 / wall,
        # Two charts are visible at a time (speed and G-G): per chart, half of this.
        "plot_updates_per_s": (loop.h.plots.updates - plots0) / wall,
        "load_average_1min": os.getloadavg()[0],
    }


def bench_app(
    seconds: float = 10.0,
    browser: bool = False,
    models_dir: Path | None = None,
    train_seconds_of_data: float = 240.0,
    viewport: tuple[int, int] = (1280, 800),
) -> dict[str, Any]:
    """All scenarios in one app; returns {scenario: figures}."""
    from ndst_app.personalize import personalize
    from ndst_app.personalize_config import PersonalizeConfig

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sessions = root / "sessions"
        models = Path(models_dir) if models_dir else root / "models"
        ensure_baseline(models)
        record_scripted(sessions, "bench", train_seconds_of_data, seed=1)
        # B of the A/B drive: a one-epoch PB, trained before the app starts (not measured).
        quick = PersonalizeConfig(epochs=1, patience_epochs=1, retrain_all_rows=False)
        personalize("bench", sessions, models, quick, log=lambda m: None)
        cfg = AppConfig(
            sessions_dir=sessions,
            models_dir=models,
            port=0,
            driver="bench",
            open_browser=False,
            personalize=PersonalizeConfig.app(epochs=30, patience_epochs=30),
            # An untrained baseline leaves the road at once; keep it driving for the figures.
            autopilot_off_road_s=1e9,
        )
        app = App(cfg).start()
        page = pw = chromium = None
        try:
            if browser:
                from playwright.sync_api import sync_playwright

                pw = sync_playwright().start()
                chromium = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = chromium.new_page(viewport={"width": viewport[0], "height": viewport[1]})
                page.goto(app.url)
                page.wait_for_function("window.__ndstInput !== undefined", timeout=30000)
                page.evaluate(_COUNT_PLOTS_JS)
                time.sleep(2.0)
            out["load_average_1min_at_start"] = os.getloadavg()[0]
            _wait(lambda: bool(_models(app)), 60.0)
            _modes(app, page, seconds, out, "")
            app.commands.put(st.StartPersonalize(None, cfg.personalize.epochs))
            training = app.loop.training
            _wait(lambda: training.job is not None and training.job.state.stage == "train", 300.0)
            _modes(app, page, seconds, out, "_while_training")
            out["cancel_while_training_s"] = _cancel(app)
            # Cancel while the frames are read or the features cached (the stage of issue 18).
            app.commands.put(st.StartPersonalize(None, cfg.personalize.epochs))
            _wait(
                lambda: training.job is not None and training.job.state.stage == "features", 300.0
            )
            out["cancel_while_caching_features_s"] = _cancel(app)
            if page is not None:
                # Counted over the charts on screen (two: speed and G-G).
                out["browser_plot_updates_per_s"] = _browser_plot_rate(page, 5.0)
            s = app.loop.stats_dict()
            out["key_to_command_ms_p50"] = s["key_to_command_ms_p50"]
            out["key_to_command_ms_p95"] = s["key_to_command_ms_p95"]
            out["key_transit_ms_p50"] = s["key_transit_ms_p50"]
            out["key_transit_ms_p95"] = s["key_transit_ms_p95"]
            out["key_samples"] = s["key_samples"]
        finally:
            if chromium is not None:
                chromium.close()
            if pw is not None:
                pw.stop()
            app.stop()
    return out


def _models(app: App) -> list[str]:
    data = app.loop.driver_data
    return data.models if data is not None else []


def _modes(app: App, page: Any, seconds: float, out: dict[str, Any], suffix: str) -> None:
    """Manual (a take recorded with keys held), autopilot, A/B: `seconds` each."""
    training = app.loop.training

    def measure(name: str) -> None:
        out[name + suffix] = _measure(app, seconds) | {"training": training.busy}

    app.commands.put(st.Record(None))
    if page is not None:
        out["manual" + suffix] = _drive_with_keys(app, page, seconds)
    else:
        with FakeKeys(app):
            measure("manual")
    app.commands.put(st.StopRecording(None))
    app.commands.put(st.StartAutopilot(None, "baseline", False, False))
    _wait(lambda: app.loop.mode is Mode.AUTOPILOT, 60.0)
    measure("autopilot")
    app.commands.put(st.StopDrive(None))
    app.commands.put(st.StartAB(None, _models(app)[0], 0.0, 0.0))
    _wait(lambda: app.loop.mode is Mode.AB, 60.0)
    measure("ab")
    app.commands.put(st.StopDrive(None))
    _wait(lambda: app.loop.mode is Mode.MANUAL, 10.0)


def _cancel(app: App) -> float | None:
    """Seconds from Cancel to the job's end (its last word read by the loop)."""
    job = app.loop.training.job
    if job is None or job.state.finished:
        return None
    t0 = time.monotonic()
    app.commands.put(st.CancelPersonalize(None))
    _wait(lambda: job.state.finished, 60.0)
    return round(time.monotonic() - t0, 3) if job.state.finished else None


def _drive_with_keys(app: App, page: Any, seconds: float) -> dict[str, Any]:
    """Real key presses for `seconds` while the loop is measured."""
    result: dict[str, Any] = {}

    def measure() -> None:
        result.update(_measure(app, seconds))

    t = threading.Thread(target=measure)
    t.start()
    page.keyboard.down("KeyW")
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end:
        key = "KeyA" if i % 2 else "KeyD"
        page.keyboard.down(key)
        time.sleep(0.25)
        page.keyboard.up(key)
        time.sleep(0.5)
        i += 1
    page.keyboard.up("KeyW")
    t.join()
    return result


def _browser_plot_rate(page: Any, seconds: float) -> float:
    n0 = page.evaluate("window.__ndstPlotSets || 0")
    time.sleep(seconds)
    return (page.evaluate("window.__ndstPlotSets || 0") - n0) / seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="per scenario (10)")
    p.add_argument("--browser", action="store_true", help="connect a headless Chromium")
    p.add_argument("--models-dir", type=Path, help="use this baseline (default: an untrained one)")
    p.add_argument(
        "--viewport",
        default="1280x800",
        help="browser window WxH (1280x800); software WebGL costs grow with it",
    )
    p.add_argument("--json", action="store_true", help="print JSON only")
    args = p.parse_args(argv)
    w, _, h = args.viewport.partition("x")
    # viser prints a banner on stdout: keep stdout for the figures (--json must parse).
    with contextlib.redirect_stdout(sys.stderr):
        figures = bench_app(args.seconds, args.browser, args.models_dir, viewport=(int(w), int(h)))
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    for name, v in figures.items():
        if isinstance(v, dict):
            parts = ", ".join(
                f"{k} {x:.1f}" if isinstance(x, float) else f"{k} {x}" for k, x in v.items()
            )
            print(f"{name}: {parts}")
        else:
            print(f"{name}: {v:.1f}" if isinstance(v, float) else f"{name}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
