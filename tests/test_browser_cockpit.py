"""The cockpit in headless Chromium: input that holds, a HUD that stays in view, readable plots.

Each test opens its own page on one app started with the app's default dead-man timeout (the
adaptive one; nothing here raises it). Waits poll the app's state; nothing asserts how fast
anything happened, only that a held key keeps driving.
"""

import threading
import time

import pytest
from conftest import chromium_path

from ndst_app.app import input as inp
from ndst_app.app.bench import CHROMIUM_ARGS
from ndst_app.app.server import App
from ndst_app.app.settings import AppConfig

pytestmark = pytest.mark.browser
CHROMIUM = chromium_path()


def wait_until(pred, timeout_s=60.0, what="condition"):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("no Chromium: apt-get install chromium, or set NDST_CHROMIUM to its path")
    from playwright.sync_api import sync_playwright

    root = tmp_path_factory.mktemp("cockpit")
    cfg = AppConfig(
        sessions_dir=root / "sessions",
        models_dir=root / "models",  # no baseline: manual driving needs none
        port=0,
        open_browser=False,
        track="straight-10km",  # nothing to steer for: the held W is the whole test
    )
    assert cfg.input_timeout_s == AppConfig().input_timeout_s  # the default, not raised
    app = App(cfg).start()
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    yield {"app": app, "browser": browser}
    browser.close()
    pw.stop()
    app.stop()


def open_page(env, width, height):
    page = env["browser"].new_page(viewport={"width": width, "height": height})
    page.goto(env["app"].url)
    page.wait_for_function("window.__ndstInput !== undefined", timeout=60000)
    page.locator('[data-testid="hud-speed"]').wait_for(timeout=60000)
    return page


class StatusWatch:
    """The hub's status every 50 ms on a thread, while a key is held."""

    def __init__(self, hub):
        self.hub = hub
        self.silences: list[tuple[str, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            s = self.hub.status()
            if s.silent:
                self.silences.append((s.kind, round(s.quiet_s, 2), round(s.timeout_s, 2)))
            self._stop.wait(0.05)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def test_w_held_for_10_s_at_1920x1080_drives_without_a_dead_man_stop(env):
    app = env["app"]
    page = open_page(env, 1920, 1080)
    try:
        hud = page.locator('[data-testid="hud"]')
        # Before any key: how to drive, not "the car brakes".
        wait_until(lambda: "press W to drive" in hud.inner_text(), what="the drive hint")
        assert "the car brakes" not in hud.inner_text()
        wait_until(lambda: app.hub.status().kind == inp.OK, what="this page to drive")
        page.mouse.click(960, 700)  # the road view, as the hint says
        v0 = app.loop.obs[0].speed_mps
        with StatusWatch(app.hub) as watch:
            page.keyboard.down("KeyW")
            time.sleep(10.0)
            speed = app.loop.obs[0].speed_mps
            page.keyboard.up("KeyW")
        assert watch.silences == [], f"dead-man stops while W was held: {watch.silences[:5]}"
        assert speed > 15.0, f"{v0:.1f} -> {speed:.1f} m/s after 10 s of W"
    finally:
        page.close()
