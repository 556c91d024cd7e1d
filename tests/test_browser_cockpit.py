"""The cockpit in headless Chromium: input that holds, a HUD that stays in view, readable plots.

Each test opens its own page on one app started with the app's default dead-man timeout (the
adaptive one; nothing here raises it). Waits poll the app's state; nothing asserts how fast
anything happened, only that a held key keeps driving.
"""

import threading
import time

import pytest
from browser_support import browser_app, close_toasts, field, wait_until
from browser_support import open_page as open_app_page

from ndst_app.app import input as inp
from ndst_app.app.settings import AppConfig

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def env(tmp_path_factory, chromium):
    root = tmp_path_factory.mktemp("cockpit")
    cfg = AppConfig(
        sessions_dir=root / "sessions",
        models_dir=root / "models",  # no baseline: manual driving needs none
        port=0,
        open_browser=False,
        track="straight-10km",  # nothing to steer for: the held W is the whole test
    )
    assert cfg.input_timeout_s == AppConfig().input_timeout_s  # the default, not raised
    with browser_app(cfg, chromium) as (app, browser):
        yield {"app": app, "browser": browser}


def open_page(env, width, height):
    return open_app_page(env["browser"], env["app"].url, width, height, hud=True)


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


SCROLL_TABS_TO_END_JS = """() => {
  // The scroll container of the tabs' controls: the nearest scrolling ancestor of the Driver
  // field. It is scrolled to its end, and every other scrolling element too.
  const label = Array.from(document.querySelectorAll('label'))
    .find((l) => l.textContent.trim() === 'Driver');
  let el = label;
  while (el && !(el.scrollHeight > el.clientHeight + 1 &&
                 ['auto', 'scroll'].includes(getComputedStyle(el).overflowY))) {
    el = el.parentElement;
  }
  if (!el) return null;
  el.scrollTop = el.scrollHeight;
  return {scrolled: el.scrollTop, height: el.scrollHeight, client: el.clientHeight};
}"""


def in_viewport(page, selector, width, height):
    """Whether the element lies inside the viewport, measured in the page in one go (the HUD
    is redrawn ten times a second)."""
    box = page.evaluate(
        "(sel) => { const e = document.querySelector(sel); if (!e) return null;"
        " const r = e.getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; }",
        selector,
    )
    if box is None:
        return False
    x, y, w, h = box
    return w > 0 and h > 0 and x >= 0 and y >= 0 and x + w <= width and y + h <= height


def test_the_hud_stays_in_view_at_1280x800_when_the_tabs_scroll_to_their_end(env):
    page = open_page(env, 1280, 800)
    try:
        time.sleep(1.0)  # viser shows its WebGL toast a moment after the page loads
        close_toasts(page)
        page.get_by_text("Clean a session").first.click()  # the Drive tab at its longest
        wait_until(lambda: in_viewport(page, '[data-testid="hud-speed"]', 1280, 800), 10.0, "HUD")
        scrolled = page.evaluate(SCROLL_TABS_TO_END_JS)
        assert scrolled is not None and scrolled["scrolled"] > 0, scrolled  # it did scroll
        page.get_by_role("button", name="Use all of it again").wait_for()
        time.sleep(0.5)
        assert page.get_by_role("button", name="Use all of it again").is_visible()
        hud_seen = lambda: in_viewport(page, '[data-testid="hud-speed"]', 1280, 800)  # noqa: E731
        wait_until(hud_seen, 10.0, "the HUD in view after scrolling")
        # Not under anything either: the element at its centre is the speed itself.
        on_top = page.evaluate(
            """() => { const e = document.querySelector('[data-testid="hud-speed"]');
                 const r = e.getBoundingClientRect();
                 const hit = document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2);
                 return hit === e || e.contains(hit); }"""
        )
        assert on_top
    finally:
        page.close()


GG_TICKS_JS = """() => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  for (const k of Object.keys(reg)) {
    const c = reg[k].chart;
    if (!c.root.querySelector('.u-title').textContent.startsWith('G-G diagram of this')) continue;
    return {labels: c.axes.map((a) => a.label), values: c.axes.map((a) => a._values || []),
            series: c.series.map((s) => s.label)};
  }
  return null;
}"""


def test_the_gg_plot_has_axis_labels_with_numbers(env):
    page = open_page(env, 1280, 800)
    try:
        page.wait_for_function(
            f"() => {{ const g = ({GG_TICKS_JS})(); "
            "return g && g.values.every((v) => v.length >= 3); }",
            timeout=60000,
        )
        gg = page.evaluate(GG_TICKS_JS)
        assert "m/s²" in gg["labels"][0] and "m/s²" in gg["labels"][1]
        for values in gg["values"]:
            numbers = [float(v) for v in values]
            assert min(numbers) < 0 < max(numbers)  # ticks on both sides of zero
        assert {"you", "autopilot", "friction rings"} <= set(gg["series"])
        # The numbers are on the page, not only in the chart's state.
        chart = page.locator(".uplot-container").filter(has_text="G-G diagram of this drive")
        assert chart.is_visible()
    finally:
        page.close()


def throttle(hub):
    reading = hub.reading()
    return reading is not None and reading.keys.throttle


def test_keys_drive_after_a_dropdown_and_the_hud_says_when_a_text_field_has_them(env):
    app = env["app"]
    page = open_page(env, 1280, 800)
    try:
        time.sleep(1.0)
        close_toasts(page)
        wait_until(lambda: app.hub.status().kind == inp.OK, what="this page to drive")
        hud = page.locator('[data-testid="hud"]')
        # A text field keeps its keys, and the HUD says how to get them back.
        driver = field(page, "Driver")
        driver.click()
        wait_until(lambda: app.hub.status().typing, what="typing")
        wait_until(lambda: "Keys go to the text field" in hud.inner_text(), what="the HUD")
        page.keyboard.press("KeyW")
        assert not throttle(app.hub)
        page.keyboard.press("Escape")  # out of the text field
        wait_until(lambda: not app.hub.status().typing, what="the keys back")
        # A dropdown that was used keeps the focus, but not the keys.
        target = field(page, "Target")
        target.click()
        page.get_by_role("option", name="Guided take (for Personalize)").click()
        page.keyboard.down("KeyW")
        try:
            wait_until(lambda: throttle(app.hub), what="W from the dropdown")
            assert not app.hub.status().typing
        finally:
            page.keyboard.up("KeyW")
    finally:
        page.close()
