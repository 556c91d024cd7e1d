"""The actions that delete or stop something, end to end in headless Chromium.

One app and one page, as in test_browser_app.py: *Discard take* asks first and names the take,
and *Cancel* while the baseline's features are cached ends the job at once (the trainer polls
the stop per batch; the bound here is generous for a loaded 2-core machine).
"""

import json
import shutil
import time

import pytest
from browser_support import browser_app, open_page, wait_until
from conftest import untrained_baseline

from ndst_app.app.bench import record_scripted
from ndst_app.app.settings import AppConfig
from ndst_app.data.session import list_sessions
from ndst_app.personalize_config import PersonalizeConfig

pytestmark = pytest.mark.browser
DRIVER = "act-driver"
COPIES = 5  # of one 40 s take: 4,800 frames, so that feature caching lasts a while


def copy_take(sessions, n):
    """n copies of the driver's take under new session ids (the same frames again)."""
    (s,) = list_sessions(sessions, DRIVER)
    for k in range(n):
        sid = f"20200101-000000-{k:04x}"
        shutil.copytree(s.path, s.path.parent / sid)
        meta = s.path.parent / sid / "meta.json"
        meta.write_text(json.dumps(json.loads(meta.read_text()) | {"session_id": sid}))


@pytest.fixture(scope="module")
def env(tmp_path_factory, chromium):
    root = tmp_path_factory.mktemp("browser-actions")
    models, sessions = root / "models", root / "sessions"
    untrained_baseline(models)
    record_scripted(sessions, DRIVER, 40.0, seed=3)
    copy_take(sessions, COPIES)
    cfg = AppConfig(
        sessions_dir=sessions,
        models_dir=models,
        port=0,
        open_browser=False,
        driver=DRIVER,
        input_timeout_s=1.0,  # see test_browser_app.py: software WebGL on a loaded machine
        scene_hz=10.0,
        personalize=PersonalizeConfig.app(epochs=1, patience_epochs=1, chunk_s=2.0),
    )
    with browser_app(cfg, chromium) as (app, browser):
        page = open_page(browser, app.url, 1280, 800)
        yield {"app": app, "page": page, "sessions": sessions, "models": models}


def test_discard_asks_and_names_the_take(env):
    app, page = env["app"], env["page"]
    page.get_by_role("button", name="Record", exact=True).click()
    wait_until(lambda: app.loop.recorder.writer is not None, what="recording")
    page.keyboard.down("KeyW")
    time.sleep(1.5)
    page.keyboard.up("KeyW")
    path = app.loop.recorder.writer.path
    page.get_by_role("button", name="Stop recording").click()
    wait_until(lambda: app.loop.recorder.writer is None, what="the take to close")
    name = f"{DRIVER}/{path.name}"
    page.get_by_role("button", name="Discard take").click()
    confirm = page.get_by_role("button", name=f"Confirm discard {name}")
    confirm.wait_for(timeout=30000)  # it asks, naming the take...
    page.get_by_text(f"Discard {name}").first.wait_for()
    assert path.is_dir()  # ...and the first click deleted nothing
    confirm.click()
    wait_until(lambda: not path.exists(), what="the take deleted")
    page.get_by_text(f"Discarded {name}").first.wait_for()
    assert not confirm.is_visible()
    assert len(list_sessions(env["sessions"], DRIVER)) == COPIES + 1  # the others are kept


def test_cancel_while_caching_features_ends_the_job_at_once(env):
    app, page = env["app"], env["page"]
    training = app.loop.training
    page.get_by_role("tab", name="Personalize").click()
    page.get_by_role("button", name="Personalize", exact=True).click()
    wait_until(lambda: training.job is not None, what="the job")
    job = training.job
    wait_until(
        lambda: job.state.stage == "features" or job.state.finished,
        timeout_s=300.0,
        what="feature caching",
        every_s=0.02,
    )
    assert job.state.stage == "features", job.state.error
    t0 = time.monotonic()
    page.get_by_role("button", name="Cancel training").click()
    # "Cancelling..." may be replaced before the page is looked at again (an idle machine ends
    # the job within a batch); tests/test_app_actions.py checks that it stays until the end.
    wait_until(lambda: job.state.finished, timeout_s=30.0, what="the job's end", every_s=0.02)
    ended_s = time.monotonic() - t0
    assert job.state.cancelled and job.state.error is None
    # Per-batch polling ends it within a batch (about 0.5 s when idle); this bound allows for
    # a loaded machine and the page's click reaching the server.
    assert ended_s < 3.0, f"the job ended {ended_s:.1f} s after Cancel"
    page.get_by_text("Cancelled: no model saved.").first.wait_for()
    assert not (env["models"] / "personal" / DRIVER).exists()  # no empty folder left
