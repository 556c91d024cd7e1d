"""End to end in headless Chromium: the real server on a free port, driven like a person would.

The tests run in file order against one app and one page (as a person goes through the app):
record a take with key presses, personalize on a tiny budget, drive the autopilot with the PB
toggled, run an A/B, then hand control between two tabs and close the driving tab.
Waits poll the app's state; nothing asserts how fast anything happened.
"""

import re
import time
from pathlib import Path

import numpy as np
import pytest
from browser_support import browser_app, field, open_page, wait_until
from conftest import untrained_baseline

from ndst_app.app.bench import record_scripted
from ndst_app.app.settings import AppConfig
from ndst_app.app.state import Mode
from ndst_app.data.session import list_sessions
from ndst_app.personalize_config import PersonalizeConfig

pytestmark = pytest.mark.browser
DRIVER = "e2e-driver"


@pytest.fixture(scope="module")
def env(tmp_path_factory, chromium):
    root = tmp_path_factory.mktemp("browser")
    models, sessions = root / "models", root / "sessions"
    untrained_baseline(models)
    record_scripted(sessions, DRIVER, 12.0, seed=2)  # so that a reference drive exists
    cfg = AppConfig(
        sessions_dir=sessions,
        models_dir=models,
        port=0,
        open_browser=False,
        # Software WebGL on a loaded 2-core machine can hold the page's main thread for a
        # few hundred ms: a longer dead-man timeout keeps the heartbeat from reading as silence.
        input_timeout_s=1.0,
        scene_hz=10.0,
        personalize=PersonalizeConfig.app(epochs=1, patience_epochs=1, chunk_s=2.0),
        autopilot_off_road_s=1e9,  # an untrained baseline would leave the road at once
        rerun_target="save",  # no viewer or web server in a test
        rerun_dir=root / "rerun",
    )
    with browser_app(cfg, chromium) as (app, browser):
        page = open_page(browser, app.url, 1280, 800)
        yield {"app": app, "browser": browser, "page": page, "sessions": sessions}


def test_record_a_take_with_key_presses(env):
    app, page = env["app"], env["page"]
    h = app.loop.h
    field(page, "Driver").fill(DRIVER)
    wait_until(lambda: app.loop.driver == DRIVER, what="the driver name")
    page.get_by_role("button", name="Record", exact=True).click()
    wait_until(lambda: app.loop.recorder.writer is not None, what="recording")
    page.keyboard.down("KeyW")
    time.sleep(2.0)
    page.keyboard.down("KeyA")
    time.sleep(0.6)
    page.keyboard.up("KeyA")
    time.sleep(1.5)
    page.keyboard.up("KeyW")
    assert app.loop.obs[0].speed_mps > 2.0  # the car moves
    path = app.loop.recorder.writer.path
    page.get_by_role("button", name="Stop recording").click()
    wait_until(lambda: app.loop.recorder.writer is None, what="the take to close")
    (s,) = [s for s in list_sessions(env["sessions"], DRIVER) if s.path == path]
    # 4 s of driving: 80 rows at 20 Hz, far fewer when the 2 cores are busy with other work.
    assert s.meta.complete and s.meta.source == "human" and len(s) >= 20
    assert s.has_images() and (path / "frames" / f"{len(s) - 1:06d}.jpg").is_file()
    assert s.column("speed_mps").max() > 2.0
    steer = s.column("steering")
    assert len(np.unique(np.round(steer[steer > 0], 5))) >= 3  # ramped, not on/off
    wait_until(lambda: s.meta.session_id in h.sessions.content, what="the session list")
    assert page.get_by_text(s.meta.session_id).first.is_visible()
    assert app.loop.stats_dict()["key_samples"] >= 2


def test_a_guided_take_shows_the_next_change_on_the_hud(env):
    app, page = env["app"], env["page"]
    assert app.loop.target.guided  # the Drive tab's default way to record
    assert field(page, "Target").input_value() == "Guided take (for Personalize)"
    if app.loop.driver != DRIVER:  # run on its own, without the first test
        field(page, "Driver").fill(DRIVER)
        wait_until(lambda: app.loop.driver == DRIVER, what="the driver name")
    page.get_by_role("button", name="Record", exact=True).click()
    wait_until(lambda: app.loop.recorder.writer is not None, what="recording")
    line = page.locator('[data-testid="guided-next"]')
    line.wait_for(timeout=30000)

    def shown() -> tuple[int, int] | None:
        m = re.fullmatch(r"next: (\d+) m/s in (\d+) m", line.inner_text().strip())
        return (int(m[1]), int(m[2])) if m else None

    def agrees() -> bool:
        # The HUD may still show the last take's line for a frame or two after Record reset
        # the car and the programme: wait for it to show this programme's next change.
        now = shown()
        nxt = app.loop.target.upcoming(app.loop.obs[0].progress_m)
        return now is not None and abs(now[0] - nxt.next_mps) <= 0.5 and now[1] > 0

    wait_until(agrees, what="the programme's next change on the HUD")
    _, first_m = shown()
    page.keyboard.down("KeyW")
    try:
        # Driving towards it, the HUD counts the distance down.
        wait_until(lambda: (shown() or (0, first_m))[1] < first_m - 5, what="the distance")
    finally:
        page.keyboard.up("KeyW")
    path = app.loop.recorder.writer.path
    page.get_by_role("button", name="Stop recording").click()
    wait_until(lambda: app.loop.recorder.writer is None, what="the take to close")
    (s,) = [s for s in list_sessions(env["sessions"], DRIVER) if s.path == path]
    assert s.meta.extra["target_profile"] == "guided:0"


def test_driving_keys_do_not_move_the_camera(env):
    app, page = env["app"], env["page"]
    page.get_by_label("Chase camera").uncheck()
    (view,) = app.panels.clients()
    wait_until(lambda: not view.chase.value, what="chase off")
    time.sleep(1.5)  # the overview pose reaches the page and comes back
    before = np.array(view.client.camera.position)
    speed = app.loop.obs[0].speed_mps
    page.keyboard.down("KeyW")
    page.keyboard.down("KeyD")
    time.sleep(1.0)
    page.keyboard.up("KeyD")
    page.keyboard.up("KeyW")
    time.sleep(0.5)
    assert np.allclose(view.client.camera.position, before, atol=1e-3)
    assert app.loop.obs[0].speed_mps > speed  # the keys went to the car
    page.get_by_label("Chase camera").check()


def test_a_browser_gamepad_drives(env):
    app, page = env["app"], env["page"]
    # A standard-mapping pad: stick pushed left, right trigger at 80 %.
    page.evaluate(
        """() => {
      const button = (v) => ({value: v, pressed: v > 0.5});
      const pad = {connected: true, axes: [-1.0, 0, 0, 0],
                   buttons: [0, 0, 0, 0, 0, 0, 0, 0.8].map(button)};
      navigator.getGamepads = () => [pad];
    }"""
    )
    try:
        wait_until(
            lambda: (
                app.loop.last_controls[0].throttle > 0.5
                and app.loop.last_controls[0].steering > 0.0
            ),
            what="the pad's throttle and left steering",
        )
    finally:
        page.evaluate("() => { navigator.getGamepads = () => []; }")
    wait_until(lambda: app.loop.last_controls[0].throttle < 0.5, what="the pad gone")


def test_log_to_rerun_and_clean_a_session(env):
    app, page = env["app"], env["page"]
    h = app.loop.h
    page.get_by_label("Log to Rerun").check()
    wait_until(lambda: app.loop.rerun.logging, what="the Rerun stream")
    page.get_by_text("Logging to Rerun").first.wait_for()
    time.sleep(1.0)
    page.get_by_label("Log to Rerun").uncheck()
    wait_until(lambda: not app.loop.rerun.on, what="the switch off")
    assert app.loop.rerun.live.errors == 0 and app.loop.rerun._steps >= 5
    assert list((env["sessions"].parent / "rerun").glob("live-*.rrd"))

    page.get_by_text("Clean a session").click()
    newest = app.loop.driver_data.rows[0]
    assert h.clean_session.value == newest["id"]
    # The take's t_s is the app's clock (it starts when the app does, not at Record), so the
    # range is set to cover any take.
    h.clean_to.value = 100_000.0
    page.get_by_role("button", name="Exclude the range").click()
    page.get_by_text("rows left out of training").first.wait_for()
    wait_until(lambda: "excluded |" in h.sessions.content, what="the list to show it")
    page.get_by_role("button", name="Use all of it again").click()
    page.get_by_text("no exclusions").first.wait_for()
    (s,) = [s for s in list_sessions(env["sessions"], DRIVER) if s.path == newest["path"]]
    assert s.meta.excluded == () and not s.meta.excluded_all and len(s) == newest["frames"]


def test_personalize_on_a_tiny_budget(env):
    app, page = env["app"], env["page"]
    page.get_by_role("tab", name="Personalize").click()
    page.get_by_role("button", name="Personalize", exact=True).click()
    wait_until(lambda: app.loop.training.job is not None, what="the job")
    wait_until(lambda: app.loop.training.job.reported, timeout_s=180.0, what="training")
    assert app.loop.training.job.state.error is None, app.loop.training.job.state.error
    bar = page.get_by_role("progressbar")
    wait_until(lambda: bar.get_attribute("aria-valuenow") == "100", what="100 % in the page")
    page.get_by_text("Done").first.wait_for()
    model_id = Path(app.loop.training.job.state.result["model_dir"]).name
    wait_until(lambda: model_id in app.loop.h.models.content, what="the model list")
    page.get_by_text(model_id).first.wait_for()


def test_autopilot_with_the_pb_toggled(env):
    app, page = env["app"], env["page"]
    h = app.loop.h
    page.get_by_role("tab", name="Autopilot").click()
    assert h.model.value.startswith(f"personal:{DRIVER}/")  # the new model is picked
    page.get_by_label("Record the drive").check()
    wait_until(lambda: h.record_auto.value, what="record checkbox")
    page.get_by_role("button", name="Start autopilot").click()
    wait_until(lambda: app.loop.recorder.source == "policy", what="the autopilot's take")
    path = app.loop.recorder.writer.path
    time.sleep(1.5)
    page.get_by_label("PB on").uncheck()
    wait_until(lambda: app.loop.autopilot.driver.pb_weight == 0.0, what="PB off")
    time.sleep(0.5)
    page.get_by_label("PB on").check()
    wait_until(lambda: app.loop.autopilot.driver.pb_weight == 1.0, what="PB on")
    time.sleep(0.3)
    page.get_by_role("button", name="Stop autopilot").click()
    wait_until(lambda: app.loop.mode is Mode.MANUAL, what="manual again")
    (s,) = [s for s in list_sessions(env["sessions"], DRIVER) if s.path == path]
    w = s.column("pb_weight")
    assert s.meta.source == "policy" and s.meta.complete
    assert w[0] == 1.0 and w.min() == 0.0 and w[-1] == 1.0  # the telemetry shows the switch
    assert np.any((w > 0) & (w < 1))


def test_ab_two_cars_and_both_plots(env):
    app, page = env["app"], env["page"]
    page.get_by_role("tab", name="A/B").click()
    field(page, "Distance m (0 = one lap)").fill("80")
    field(page, "Start speed m/s").fill("10")
    wait_until(lambda: app.loop.h.ab_distance.value == 80, what="distance")
    wait_until(lambda: app.loop.h.ab_start_speed.value == 10, what="start speed")
    page.get_by_role("button", name="Start A/B").click()
    wait_until(lambda: app.loop.mode is Mode.AB, what="A/B")
    wait_until(
        lambda: app.loop.ab is not None and min(o.progress_m for o in app.loop.obs) > 20.0,
        what="both cars moving",
    )
    page.wait_for_function(
        "() => { const s = window.__viserSceneTree.getState(); "
        "return Object.keys(s).some(k => k.startsWith('/cars/1')); }"
    )
    counts_js = """() => {
      const reg = (window.__viserTestpoints || {}).uplots || {};
      const out = {};
      for (const k of Object.keys(reg)) {
        const c = reg[k].chart;
        const labels = c.series.map(s => s.label);
        if (!labels.includes("A baseline")) continue;
        const finite = (i) => Array.from(c.data[i] || []).filter(Number.isFinite).length;
        out[c.root.querySelector('.u-title').textContent] = [finite(1), finite(2)];
      }
      return out;
    }"""

    def both_plots_have_both_traces():
        counts = page.evaluate(counts_js)
        return len(counts) == 2 and all(a > 0 and b > 0 for a, b in counts.values())

    wait_until(both_plots_have_both_traces, what="A and B in both plots")
    wait_until(lambda: app.loop.ab.done, timeout_s=90.0, what="the end of the A/B drive")
    page.get_by_text("A/B finished").first.wait_for()
    # The verdict line: a car closer to you, or no clear difference (untrained models here);
    # never a car that left the road or did not finish (analysis/verdict.py).
    page.get_by_text(
        re.compile("Closer to you|No clear difference|Neither|Not enough")
    ).first.wait_for()
    verdict = app.loop.ab.result["verdict"]
    if verdict is not None and verdict.closer is not None:
        ab = app.loop.ab
        outcome = {
            o.label: o for o in (ab.outcome(i, ab.result[k]) for i, k in ((1, "a"), (0, "b")))
        }
        closer = outcome[verdict.closer]
        assert closer.completed and not closer.off_road_events
    page.get_by_role("button", name="Stop A/B").click()
    wait_until(lambda: app.loop.mode is Mode.MANUAL, what="manual again")


def test_control_passes_between_tabs_and_a_closed_tab_brakes(env):
    app, page, browser = env["app"], env["page"], env["browser"]
    first = app.hub.controller
    other = open_page(browser, app.url, 1000, 700)
    other.get_by_text("Watching").first.wait_for()
    other.keyboard.down("KeyW")  # a watcher's keys do nothing
    time.sleep(0.8)
    other.keyboard.up("KeyW")
    assert app.hub.controller == first
    other.get_by_role("button", name="Take control").click()
    wait_until(lambda: app.hub.controller not in (None, first), what="control to pass")
    page.get_by_text("Watching").first.wait_for()
    other.get_by_role("button", name="Release control").wait_for()
    other.keyboard.down("KeyW")
    wait_until(lambda: app.loop.obs[0].speed_mps > 4.0, what="the new driver to accelerate")
    other.close()  # the driving tab goes away with the key held
    wait_until(lambda: app.loop.human_driver.silent, what="silence")
    v = app.loop.obs[0].speed_mps
    wait_until(lambda: app.loop.obs[0].speed_mps < v - 1.0, what="the dead-man brake")
    page.get_by_role("button", name="Take control").click()
    wait_until(lambda: app.hub.controller == first, what="control back")
