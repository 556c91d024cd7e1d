"""The set-up every headless-Chromium run shares: the browser tests (through the `chromium`
fixture in conftest.py) and scripts/cockpit_screenshots.py.

Finding Chromium, starting the app on a free port with Playwright's Chromium beside it,
opening a page once the app's input script has loaded, and stopping all of it again. The app
and Playwright are imported only when used, so that the fast tier's conftest stays light.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

NO_CHROMIUM = "no Chromium: apt-get install chromium, or set NDST_CHROMIUM to its path"
PAGE_LOAD_MS = 60000  # software WebGL on a loaded 2-core machine


def chromium_path() -> str | None:
    """Chromium for the browser tests: $NDST_CHROMIUM, else `chromium` on the PATH."""
    given = os.environ.get("NDST_CHROMIUM")
    if given:
        return given if Path(given).is_file() else None
    return shutil.which("chromium") or shutil.which("chromium-browser")


def wait_until(
    pred: Callable[[], Any], timeout_s: float = 60.0, what: str = "condition", every_s: float = 0.1
) -> None:
    """Poll `pred` until it holds; an AssertionError naming `what` after `timeout_s`."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(every_s)


@contextlib.contextmanager
def browser_app(cfg: Any, chromium: str) -> Iterator[tuple[Any, Any]]:
    """(app, browser): the app started from `cfg` (an AppConfig) and a headless Chromium;
    the browser, Playwright and the app stopped afterwards, in that order, however it ends."""
    from playwright.sync_api import sync_playwright

    from ndst_app.app.bench import CHROMIUM_ARGS
    from ndst_app.app.server import App

    app = App(cfg).start()
    try:
        pw = sync_playwright().start()
        try:
            browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            try:
                yield app, browser
            finally:
                browser.close()
        finally:
            pw.stop()
    finally:
        app.stop()


def open_page(browser: Any, url: str, width: int, height: int, hud: bool = False) -> Any:
    """A new page on the app at `url`, once its input script runs (and the HUD shows, when
    `hud`): before that, a key press would go nowhere."""
    page = browser.new_page(viewport={"width": width, "height": height})
    page.goto(url)
    page.wait_for_function("window.__ndstInput !== undefined", timeout=PAGE_LOAD_MS)
    if hud:
        page.locator('[data-testid="hud-speed"]').wait_for(timeout=PAGE_LOAD_MS)
    return page


def field(page: Any, label: str) -> Any:
    """The input of a labelled viser element (the label sits in a box beside it)."""
    return page.locator(f"xpath=//label[normalize-space()='{label}']/../../..//input").first


def close_toasts(page: Any) -> None:
    """Close the toasts, as a person would (viser's 'Software WebGL rendering detected' in a
    headless browser stays until closed, over the top of the road view)."""
    for toast in page.get_by_role("alert").all():
        with contextlib.suppress(Exception):  # a toast that closed by itself meanwhile
            toast.get_by_role("button").first.click(timeout=3000)
