"""Screenshots of the app's cockpit for docs/design.md, taken in headless Chromium at 1280x800.

    python scripts/cockpit_screenshots.py [--out docs/img] [--chromium PATH]

Chromium is --chromium, else $NDST_CHROMIUM, else `chromium` on the PATH (as for the browser
tests, whose set-up in tests/browser_support.py this script shares).

Starts the app on a scratch folder (the shipped baseline, a 40 s scripted take of driver
`demo`), drives by key presses, personalizes on a one-epoch budget, lets the autopilot drive
with the PB switched off and on again, and runs a short A/B. It saves:

- cockpit-drive.png: a manual drive (the HUD over the road view, the tabs, the plots)
- cockpit-plots.png: the speed plot with the PB switches and the G-G diagram (you, autopilot)
- cockpit-ab.png: an A/B drive, both cars on the road
- cockpit-ab-table.png: the A/B tab at the end of the drive, the style table first

Each PNG is reduced to a 256-colour palette so that it stays small enough for the repo.
Takes two to four minutes on two cores.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # browser_support: the browser tests' set-up

from browser_support import (  # noqa: E402
    NO_CHROMIUM,
    browser_app,
    chromium_path,
    close_toasts,
    field,
    open_page,
)
from PIL import Image  # noqa: E402

from ndst_app.app.bench import record_scripted  # noqa: E402
from ndst_app.app.settings import AppConfig  # noqa: E402
from ndst_app.app.state import Mode  # noqa: E402
from ndst_app.personalize_config import PersonalizeConfig  # noqa: E402

DRIVER = "demo"
VIEWPORT = {"width": 1280, "height": 800}


def wait_until(pred, timeout_s: float = 120.0, what: str = "condition") -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.1)


def save(png: bytes, path: Path) -> None:
    """A screenshot as a palette PNG (a 1280x800 view: about 150-250 KB instead of 700)."""
    tmp = path.with_suffix(".raw.png")
    tmp.write_bytes(png)
    with Image.open(tmp) as im:
        im.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    tmp.unlink()
    print(f"{path} ({path.stat().st_size // 1024} KB)")


def close_notifications(page) -> None:
    """Close the toasts (viser's 'Software WebGL rendering detected' stays until closed)."""
    close_toasts(page)
    time.sleep(1.0)  # their fade-out, which a screenshot would catch half-way


def run(out: Path, chromium: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ndst-shots-") as tmp:
        root = Path(tmp)
        models, sessions = root / "models", root / "sessions"
        shutil.copytree(ROOT / "models" / "baseline", models / "baseline")
        record_scripted(sessions, DRIVER, 40.0, seed=0)
        cfg = AppConfig(
            sessions_dir=sessions,
            models_dir=models,
            port=0,
            open_browser=False,
            driver=DRIVER,
            personalize=PersonalizeConfig.app(epochs=1, patience_epochs=1, chunk_s=5.0),
            rerun_target="save",
            rerun_dir=root / "rerun",
            ab_timeout_s=40.0,  # a one-epoch PB may not get round; the table comes anyway
            autopilot_off_road_s=2.0,
        )
        with browser_app(cfg, chromium) as (app, browser):
            page = open_page(browser, app.url, VIEWPORT["width"], VIEWPORT["height"], hud=True)
            time.sleep(2.0)
            close_notifications(page)
            loop = app.loop

            # Personalize first, on a tiny budget, so that the autopilot and A/B have a PB.
            page.get_by_role("tab", name="Personalize").click()
            page.get_by_role("button", name="Personalize", exact=True).click()
            wait_until(lambda: loop.training.job is not None, what="the job")
            wait_until(lambda: loop.training.job.reported, 300.0, "training")
            if loop.training.job.state.error is not None:
                raise RuntimeError(f"personalize failed: {loop.training.job.state.error}")
            wait_until(lambda: loop.h.model.value.startswith("personal:"), what="the new model")
            page.get_by_role("tab", name="Drive").click()
            close_notifications(page)

            # A manual drive: W held until the car goes at 14 m/s (however slow the machine).
            page.mouse.click(620, 600)
            page.keyboard.down("KeyW")
            wait_until(lambda: loop.obs[0].speed_mps > 14.0, 60.0, "14 m/s")
            save(page.screenshot(), out / "cockpit-drive.png")
            page.keyboard.up("KeyW")

            # The autopilot with the PB: off, then on again (the dots on the speed plot).
            # It takes over from the moving car: a one-epoch PB need not launch from standstill.
            page.get_by_role("tab", name="Autopilot").click()
            page.get_by_role("button", name="Start autopilot").click()
            wait_until(lambda: loop.mode is Mode.AUTOPILOT, what="the autopilot")
            time.sleep(4.0)
            page.get_by_label("PB on").uncheck()
            time.sleep(4.0)
            page.get_by_label("PB on").check()
            time.sleep(4.0)
            close_notifications(page)
            panel = page.locator(".uplot-container").filter(has_text="G-G diagram of this drive")
            plots = page.locator(".uplot-container").filter(has_text="Speed, last minute")
            box_a, box_b = plots.bounding_box(), panel.bounding_box()
            clip = {
                "x": box_a["x"],
                "y": box_a["y"],
                "width": box_a["width"],
                "height": min(VIEWPORT["height"], box_b["y"] + box_b["height"]) - box_a["y"],
            }
            save(page.screenshot(clip=clip), out / "cockpit-plots.png")
            page.get_by_role("button", name="Stop autopilot").click()
            wait_until(lambda: loop.mode is Mode.MANUAL, what="manual again")

            # A/B: both cars on the road, then the style table.
            page.get_by_role("tab", name="A/B").click()
            field(page, "Distance m (0 = one lap)").fill("400")
            # A flying start: a one-epoch PB need not launch from standstill (the default, 0).
            field(page, "Start speed m/s").fill("12")
            wait_until(lambda: loop.h.ab_distance.value == 400, what="the distance")
            wait_until(lambda: loop.h.ab_start_speed.value == 12, what="the start speed")
            page.get_by_role("button", name="Start A/B").click()
            wait_until(lambda: loop.mode is Mode.AB and loop.ab is not None, what="A/B")
            # Early, while the two are close: a one-epoch B may fall behind the baseline.
            wait_until(lambda: max(o.progress_m for o in loop.obs) > 30.0, what="the cars")
            close_notifications(page)
            save(page.screenshot(), out / "cockpit-ab.png")
            wait_until(lambda: loop.ab is not None and loop.ab.done, 400.0, "the A/B end")
            page.get_by_text("A/B finished").first.wait_for()
            time.sleep(1.0)
            close_notifications(page)
            save(page.screenshot(), out / "cockpit-ab-table.png")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img", help="docs/img")
    ap.add_argument("--chromium", help="Chromium to drive (default: $NDST_CHROMIUM, PATH)")
    args = ap.parse_args()
    chromium = args.chromium or chromium_path()
    if chromium is None:
        print(f"cockpit_screenshots: error: {NO_CHROMIUM}", file=sys.stderr)
        return 2
    run(args.out, chromium)
    return 0


if __name__ == "__main__":
    sys.exit(main())
