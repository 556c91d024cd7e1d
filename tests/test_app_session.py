"""The app's loop without a browser: sessions recorded, paused, discarded; jobs; drive modes.

The real viser server runs on a free port, but nobody connects: key states go straight into
the input hub (as the injected script would send them) and the loop is stepped by hand, one
control step per tick(), so nothing here depends on how fast the machine is.
"""

import contextlib
import json
import time

import numpy as np
import pytest
from conftest import headless_app, untrained_baseline

from ndst_app.app import state as st
from ndst_app.app.bench import record_scripted
from ndst_app.app.server import App
from ndst_app.app.settings import AppConfig
from ndst_app.app.state import Mode
from ndst_app.data.session import list_sessions
from ndst_app.personalize import PersonalizeConfig, personalize

CID = 7  # the pretend tab


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("app")
    models, sessions = root / "models", root / "sessions"
    untrained_baseline(models)
    record_scripted(sessions, "carol", 12.0, seed=1)
    personalize(
        "carol",
        sessions,
        models,
        PersonalizeConfig(epochs=1, patience_epochs=1, chunk_s=4.0),
        log=lambda m: None,
    )
    return root


@pytest.fixture
def make_app(dirs, tmp_path):
    with contextlib.ExitStack() as apps:

        def make(**kw):
            sessions = kw.pop("sessions_dir", dirs / "sessions")
            # These tests step the loop by hand, one tab message per tick: on a loaded machine
            # a tick can outlast the dead-man timeout, which would read as silence. Silence
            # here is made explicit (a hidden tab, a closed socket); the timeout has its own
            # tests (tests/test_app_input.py).
            kw.setdefault("input_timeout_s", 30.0)
            kw.setdefault(
                "personalize", PersonalizeConfig.app(epochs=1, patience_epochs=1, chunk_s=1.0)
            )
            return apps.enter_context(headless_app(sessions, dirs / "models", CID, **kw))

        yield make


class Tab:
    """What the injected script would send for one tab."""

    def __init__(self, app):
        self.app, self.seq, self.ev = app, 0, 0
        self.keys = ()

    def send(self, keys=(), hidden=False):
        self.seq += 1
        if tuple(keys) != self.keys:
            self.ev += 1
            self.keys = tuple(keys)
        msg = {
            "seq": self.seq,
            "keys": list(keys),
            "hidden": hidden,
            "ev_seq": self.ev,
            "ev_ms": time.time() * 1000.0,
            "ms": time.time() * 1000.0,
        }
        self.app.hub.update(CID, json.dumps(msg))


def drive(app, tab, n, keys=(), hidden=False):
    for i in range(n):
        tab.send(keys(i) if callable(keys) else keys, hidden)
        app.loop.tick()


def settle(app, ticks=2):
    """Let background work (session lists, model loading) land in the loop."""
    app.loop.io.submit(lambda: None).result(timeout=60)
    for _ in range(ticks):
        app.loop.tick()


def wait_for(app, pred, timeout_s=120.0):
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        app.loop.tick()
        time.sleep(0.02)


def sessions_of(app, driver):
    return list_sessions(app.cfg.sessions_dir, driver)


def test_a_take_is_recorded_live_and_closed_complete(make_app):
    app = make_app(driver="dana")
    tab = Tab(app)
    app.commands.put(st.Record(CID))
    drive(app, tab, 60, lambda i: ["KeyW", "KeyA"] if 30 <= i < 40 else ["KeyW"])
    live = sessions_of(app, "dana")
    assert len(live) == 1 and not live[0].meta.complete  # on disk while driving
    assert len(live[0]) >= 40  # fsync'ed every second
    app.commands.put(st.StopRecording(CID))
    drive(app, tab, 1)
    (s,) = sessions_of(app, "dana")
    assert s.meta.complete and s.meta.source == "human" and len(s) == 60
    assert s.has_images() and s.image(59).shape == (160, 320, 3)
    speed, steer = s.column("speed_mps"), s.column("steering")
    assert speed[-1] > 3.0 and np.all(np.diff(speed[:30]) >= -1e-6)
    # Ramped: the steering passes through many values, not just 0 and full lock.
    assert len(np.unique(np.round(steer[steer > 0], 5))) >= 5
    settle(app)
    assert s.meta.session_id in app.loop.h.sessions.content


def test_silent_input_brakes_and_pauses_without_frozen_rows(make_app):
    app = make_app(driver="erin")
    tab = Tab(app)
    app.commands.put(st.Record(CID))
    drive(app, tab, 40, ["KeyW"])
    moving = app.loop.obs[0].speed_mps
    drive(app, tab, 30, ["KeyW"], hidden=True)  # the tab was hidden: silence
    assert app.loop.recorder.paused and app.loop.human_driver.silent
    assert app.loop.obs[0].speed_mps < moving - 2.0  # it brakes
    app.loop.views.hud(
        app.loop.snapshot()
    )  # refreshed at its own rate in the loop; now, for the check
    assert "PAUSED" in app.loop.h.hud.content
    app.hub.forget(CID)  # ...and then closed
    app.loop.tick()
    app.hub.set_controller(CID)
    drive(app, tab, 20, ["KeyW"])
    app.commands.put(st.StopRecording(CID))
    drive(app, tab, 1)
    (s,) = sessions_of(app, "erin")
    assert len(s) == 60  # 40 + 20: nothing written while silent
    t = s.column("t_s")
    assert np.all(np.diff(t) > 0)  # no repeated (frozen) rows
    assert np.max(np.diff(t)) > 1.5  # the pause is a gap in time
    assert np.all(s.column("brake")[:40] == 0.0)


def discard(app, tab):
    """Discard take, then the confirmation it shows (the take it names)."""
    app.commands.put(st.AskDiscard(CID))
    drive(app, tab, 1)
    assert app.loop.h.discard_confirm.visible
    app.commands.put(st.DiscardTake(CID, app.loop.panels.discard_offer))
    drive(app, tab, 1)
    assert not app.loop.h.discard_confirm.visible


def test_discard_deletes_the_take_during_and_after(make_app):
    app = make_app(driver="finn")
    tab = Tab(app)
    app.commands.put(st.Record(CID))
    drive(app, tab, 25, ["KeyW"])
    path = app.loop.recorder.writer.path
    assert path.is_dir()
    discard(app, tab)
    assert not path.exists() and app.loop.recorder.writer is None
    app.commands.put(st.Record(CID))
    drive(app, tab, 25, ["KeyW"])
    app.commands.put(st.StopRecording(CID))
    drive(app, tab, 1)
    (s,) = sessions_of(app, "finn")
    discard(app, tab)
    assert not s.path.exists() and sessions_of(app, "finn") == []


def test_discard_asks_naming_the_take_and_refuses_another_driver_s(make_app):
    app = make_app(driver="kurt")
    tab = Tab(app)
    h = app.loop.h
    app.commands.put(st.Record(CID))
    drive(app, tab, 10, ["KeyW"])
    app.commands.put(st.StopRecording(CID))
    drive(app, tab, 1)
    (s,) = sessions_of(app, "kurt")
    name = f"kurt/{s.meta.session_id}"
    app.commands.put(st.AskDiscard(CID))
    drive(app, tab, 1)
    # The confirmation names the take; nothing is deleted by the first click.
    assert h.discard_confirm.visible and h.discard_confirm.label == f"Confirm discard {name}"
    assert name in h.drive_status.content and s.path.exists()
    # Another driver is shown: the offer is withdrawn, and kurt's take is not theirs to delete.
    h.driver.value = "lena"  # as typing would: the callback queues SetDriver
    drive(app, tab, 1)
    assert not h.discard_confirm.visible and h.discard.disabled
    app.commands.put(st.DiscardTake(CID, name))
    app.commands.put(st.AskDiscard(CID))
    drive(app, tab, 1)
    assert s.path.exists() and not h.discard_confirm.visible
    assert "No take of **lena**" in h.drive_status.content
    # Back to kurt: a confirmation naming another take than the one offered deletes nothing.
    h.driver.value = "kurt"
    app.commands.put(st.AskDiscard(CID))
    drive(app, tab, 1)
    app.commands.put(st.DiscardTake(CID, "kurt/20000101-000000"))
    drive(app, tab, 1)
    assert s.path.exists() and "Not discarded" in h.drive_status.content


def test_an_unsafe_driver_name_writes_nothing(make_app, tmp_path):
    app = make_app(sessions_dir=tmp_path / "sessions")
    tab = Tab(app)
    for bad in ("../evil", "a b", ".hidden", ""):
        app.loop.h.driver.value = bad
        app.commands.put(st.SetDriver(CID, bad))
        app.commands.put(st.Record(CID))
        drive(app, tab, 3, ["KeyW"])
        assert app.loop.recorder.writer is None
        assert "Cannot record" in app.loop.h.drive_status.content
    assert not (tmp_path / "sessions").exists() or not any((tmp_path / "sessions").rglob("*"))


def test_reset_ends_the_take_and_back_on_road_keeps_it(make_app):
    app = make_app(driver="gina")
    tab = Tab(app)
    app.commands.put(st.Record(CID))
    drive(app, tab, 20, ["KeyW"])
    app.commands.put(st.BackOnRoad(CID))
    drive(app, tab, 10, ["KeyW"])
    assert app.loop.recorder.writer is not None  # the clock runs on, the take too
    app.commands.put(st.ResetCar(CID))
    drive(app, tab, 1)
    assert app.loop.recorder.writer is None
    (s,) = sessions_of(app, "gina")
    assert s.meta.complete and len(s) == 30


@pytest.mark.slow
def test_personalize_error_is_shown_and_the_loop_goes_on(make_app):
    app = make_app(driver="nobody-here")
    app.commands.put(st.StartPersonalize(CID, 1))
    wait_for(app, lambda: app.loop.training.job is not None and app.loop.training.job.reported)
    assert "Personalize failed" in app.loop.h.job_status.content
    assert "no usable session" in app.loop.h.job_status.content
    ticks = app.loop.ticks
    app.loop.tick()
    assert app.loop.ticks == ticks + 1 and app.loop.errors == 0


@pytest.mark.slow
def test_personalize_job_trains_and_lists_the_model(make_app):
    app = make_app(driver="carol")
    settle(app)
    before = set(app.loop.driver_data.models)
    app.commands.put(st.StartPersonalize(CID, 1))
    wait_for(app, lambda: app.loop.training.job is not None and app.loop.training.job.reported)
    assert app.loop.training.job.state.error is None, app.loop.training.job.state.error
    assert app.loop.h.progress.value == 100.0
    assert "**Done**" in app.loop.h.job_status.content
    assert "It drives at most" in app.loop.h.job_status.content  # the envelope's limits
    settle(app)
    new = set(app.loop.driver_data.models) - before
    assert len(new) == 1
    (key,) = new
    assert app.loop.h.model.value == key and key in app.loop.h.model.options
    assert key.split("/")[-1] in app.loop.h.models.content


@pytest.mark.slow
def test_a_lookahead_pb_trained_again_on_all_rows_is_driven_by_the_app(make_app):
    app = make_app(driver="carol", autopilot_off_road_s=1e9)
    tab = Tab(app)
    settle(app)
    before = set(app.loop.driver_data.models)
    app.commands.put(st.StartPersonalize(CID, 1, lookahead=True, retrain_all_rows=True))
    wait_for(app, lambda: app.loop.training.job is not None and app.loop.training.job.reported)
    assert app.loop.training.job.state.error is None, app.loop.training.job.state.error
    settle(app)
    (key,) = set(app.loop.driver_data.models) - before
    card = json.loads((app.loop.training.job.out_dir / "card.json").read_text())
    assert card["lookahead_size"] == 8 and card["personalize_config"]["lookahead"] is True
    assert card["personalize_config"]["retrain_all_rows"] is True
    assert card["training_data"]["split"] == "chunks, then all rows"
    # The autopilot gives it the road ahead of the car on the app's track.
    app.commands.put(st.StartAutopilot(CID, key, True, False))
    wait_for(app, lambda: app.loop.mode is Mode.AUTOPILOT)
    drive(app, tab, 10)
    assert app.loop.autopilot.driver.track is app.loop.track
    assert app.loop.errors == 0
    app.commands.put(st.StopDrive(CID))
    drive(app, tab, 1)
    assert app.loop.mode is Mode.MANUAL


@pytest.mark.slow
def test_personalize_can_be_cancelled(make_app):
    app = make_app(
        driver="carol",
        personalize=PersonalizeConfig.app(epochs=200, patience_epochs=200, chunk_s=1.0),
    )
    settle(app)
    before = set(app.loop.driver_data.models)
    app.commands.put(st.StartPersonalize(CID, 200))
    training = app.loop.training
    wait_for(app, lambda: training.job is not None and training.job.state.stage == "train")
    app.commands.put(st.CancelPersonalize(CID))
    wait_for(app, lambda: app.loop.training.job.reported)
    assert app.loop.training.job.state.cancelled
    assert "Cancelled" in app.loop.h.job_status.content
    assert not app.loop.training.job.out_dir.exists()
    settle(app)
    assert set(app.loop.driver_data.models) == before


def _personal_model(app):
    settle(app)
    return app.loop.driver_data.models[-1]


def test_autopilot_records_the_pb_switch(make_app):
    app = make_app(driver="carol", autopilot_off_road_s=1e9)
    tab = Tab(app)
    key = _personal_model(app)
    app.commands.put(st.StartAutopilot(CID, key, True, True))
    wait_for(app, lambda: app.loop.mode is Mode.AUTOPILOT)
    drive(app, tab, 20)
    app.commands.put(st.SetPB(CID, False))
    drive(app, tab, 30)
    app.commands.put(st.SetPB(CID, True))
    drive(app, tab, 30)
    app.commands.put(st.StopDrive(CID))
    drive(app, tab, 1)
    assert app.loop.mode is Mode.MANUAL
    (s,) = [s for s in sessions_of(app, "carol") if s.meta.source == "policy"]
    w = s.column("pb_weight")
    assert s.meta.complete and s.policy_columns and len(s) >= 80
    assert w[0] == 1.0 and w.min() == 0.0 and w[-1] == 1.0
    assert np.any((w > 0.0) & (w < 1.0))  # the switch is blended, not a jump
    assert s.meta.extra["policy"] == key


def test_a_drive_key_takes_over_and_a_button_hands_back(make_app):
    app = make_app(driver="carol", autopilot_off_road_s=1e9)
    tab = Tab(app)
    app.commands.put(st.StartAutopilot(CID, "baseline", False, False))
    wait_for(app, lambda: app.loop.mode is Mode.AUTOPILOT)
    drive(app, tab, 5)
    assert not app.loop.takeover
    drive(app, tab, 5, ["KeyS"])
    assert app.loop.takeover and app.loop.h.hand_back.visible
    assert app.loop.last_controls[0].brake > 0
    app.commands.put(st.HandBack(CID))
    drive(app, tab, 2)
    assert not app.loop.takeover and not app.loop.h.hand_back.visible


@pytest.mark.slow
def test_ab_drives_two_cars_and_ends_with_a_style_table(make_app):
    app = make_app(driver="carol", autopilot_off_road_s=1e9, render_ahead=True)
    tab = Tab(app)
    key = _personal_model(app)
    app.commands.put(st.StartAB(CID, key, 40.0, 10.0))
    wait_for(app, lambda: app.loop.mode is Mode.AB)
    assert app.loop.world.n_cars == 2
    assert app.loop.drive.frames.worker is not None  # car A renders in its own process
    assert app.loop.drive.shared_bdm  # B was trained on this baseline: one forward pass
    start = [o.x_m for o in app.loop.obs]
    drive(app, tab, 20)
    assert all(abs(o.x_m - x) > 5.0 for o, x in zip(app.loop.obs, start, strict=True))
    plots = app.loop.h.plots
    assert plots.ab_speed.updates > 0 and plots.ab_gg.updates > 0
    a, b = app.loop.ab.traces[1], app.loop.ab.traces[0]
    assert a.reached() > 2 and b.reached() > 2
    assert app.loop.ab.human is not None  # carol's scripted drive on this track
    wait_for(app, lambda: app.loop.ab.done, timeout_s=60.0)
    text = app.loop.h.ab_result.content
    assert "A/B finished" in text and "Closer to you" in text
    app.commands.put(st.StopDrive(CID))
    drive(app, tab, 1)
    assert app.loop.mode is Mode.MANUAL and app.loop.world.n_cars == 1


def test_a_watcher_cannot_change_the_drive(make_app):
    app = make_app(driver="hana")

    class Event:
        def __init__(self, cid):
            self.client_id, self.client = cid, None

    assert app.panels.allowed(Event(CID))
    assert not app.panels.allowed(Event(CID + 1))
    app.hub.set_controller(None)
    assert app.panels.allowed(Event(CID + 1))  # nobody drove: the first to act takes control
    assert app.hub.controller == CID + 1


def test_the_app_starts_and_says_so_without_a_baseline(dirs, tmp_path):
    cfg = AppConfig(
        sessions_dir=tmp_path / "sessions",
        models_dir=tmp_path / "no-models",
        port=0,
        open_browser=False,
        driver="ivan",
        render_ahead=False,  # a render process is a spawned process: not in the fast tier
    )
    app = App(cfg)
    try:
        h = app.loop.h
        assert not app.loop.baseline_ok
        assert "No baseline model" in h.auto_status.content
        assert "missing" in h.models.content
        assert h.start_auto.disabled and h.start_ab.disabled and h.personalize.disabled
        app.hub.set_controller(CID)
        app.commands.put(st.StartAutopilot(CID, "baseline", False, False))
        app.commands.put(st.StartPersonalize(CID, 1))
        tab = Tab(app)
        drive(app, tab, 20, ["KeyW"])  # driving works all the same
        assert app.loop.mode is Mode.MANUAL and app.loop.obs[0].speed_mps > 1.0
        assert app.loop.training.job is None and app.loop.errors == 0
    finally:
        app.loop.shutdown()
        app.server.stop()


def _rrd_rows(rrd):
    reader = pytest.importorskip("rerun.chunk").RrdReader
    rows = {}
    for chunk in reader(rrd).stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_log_to_rerun_logs_each_step_while_on(make_app, tmp_path):
    app = make_app(driver="ivan", rerun_target="save", rerun_dir=tmp_path / "rr")
    tab = Tab(app)
    app.loop.h.rerun.value = True  # as a click would: the callback queues SetRerun
    app.loop.tick()  # takes the command, opens the stream on the I/O thread
    settle(app)  # the stream lands: logged from that step on (2 steps here)
    assert app.loop.rerun.logging and ".rrd" in app.loop.h.rerun_status.content
    drive(app, tab, 20, ["KeyW"])
    app.loop.h.rerun.value = False
    drive(app, tab, 10, ["KeyW"])
    assert "paused" in app.loop.h.rerun_status.content
    app.loop.rerun.close()
    (rrd,) = (tmp_path / "rr").glob("live-*.rrd")
    rows = _rrd_rows(rrd)
    assert rows["/controls/throttle/applied"] == 22 and rows["/speed/actual"] == 22
    assert rows["/camera"] == 6  # every 4th step
    assert "/controls/throttle/bdm" not in rows  # a person drove: no policy outputs


def test_log_to_rerun_says_why_it_cannot(make_app, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    app = make_app(driver="ivan", rerun_target="spawn")
    app.loop.h.rerun.value = True
    app.loop.tick()
    settle(app)
    assert "Cannot log to Rerun" in app.loop.h.rerun_status.content
    assert "no display" in app.loop.h.rerun_status.content
    assert "--rerun web" in app.loop.h.rerun_status.content
    assert app.loop.h.rerun.value is False and not app.loop.rerun.logging
    drive(app, Tab(app), 3, ["KeyW"])  # the loop drives on


def test_the_session_list_excludes_without_deleting(make_app, tmp_path):
    sessions = tmp_path / "sessions"
    record_scripted(sessions, "jill", 6.0, seed=2)
    app = make_app(driver="jill", sessions_dir=sessions)
    settle(app)
    h = app.loop.h
    sid = h.clean_session.value
    assert sid == app.loop.driver_data.rows[0]["id"] and "| used |" in h.sessions.content

    def clean(action, a=0.0, b=0.0):
        app.commands.put(st.CleanSession(CID, sid, action, a, b))
        app.loop.tick()  # the command goes to the I/O thread
        settle(app)  # the mark is written...
        settle(app)  # ...and the session list reread

    clean("range", 1.0, 2.0)
    assert "21 of 120 rows left out" in h.clean_status.content
    assert "| 1 s excluded |" in h.sessions.content
    assert len(app.loop.driver_data.own_sessions) == 1  # still used, minus the range
    clean("session")
    assert "| excluded |" in h.sessions.content and app.loop.driver_data.own_sessions == []
    clean("range", 500.0, 600.0)
    assert "Not changed" in h.clean_status.content and "matches no row" in h.clean_status.content
    clean("clear")
    assert "no exclusions" in h.clean_status.content and "| used |" in h.sessions.content
    (s,) = sessions_of(app, "jill")
    assert len(s) == 120  # nothing was ever deleted


def test_a_driver_change_clears_the_previous_driver_s_results(make_app):
    from ndst_app.app.texts import AB_IDLE_TEXT, CLEAN_IDLE_TEXT, IDLE_TEXT

    app = make_app(driver="carol")
    settle(app)
    h = app.loop.h
    assert app.loop.driver_data.models  # carol's model is listed
    h.job_status.content = "**Done**: model `x`, best validation loss 0.1"
    h.progress.value = 100.0
    h.ab_result.content = "**A/B finished.** carol's table"
    h.clean_status.content = "carol/x: excluded 1.0-2.0 s"
    h.driver.value = "mona"  # as typing would: the callback queues SetDriver
    settle(app)  # the loop takes the command and starts loading mona's data...
    wait_for(app, lambda: app.loop.driver_data is not None)  # ...which lands in a later tick
    assert h.job_status.content == IDLE_TEXT and h.progress.value == 0.0
    assert h.ab_result.content == AB_IDLE_TEXT and h.clean_status.content == CLEAN_IDLE_TEXT
    assert app.loop.driver_data.models == [] and "carol" not in h.models.content
    assert h.clean_session.value == "(no session)"


def test_clean_a_session_picks_the_range_in_the_take_s_own_time(make_app, tmp_path):
    app = make_app(driver="nora", sessions_dir=tmp_path / "sessions")
    tab = Tab(app)
    h = app.loop.h
    drive(app, tab, 40, ["KeyW"])  # 2 s on the sim clock before the take starts
    app.commands.put(st.Record(CID))
    drive(app, tab, 60, ["KeyW"])
    app.commands.put(st.StopRecording(CID))
    drive(app, tab, 1)
    for _ in range(3):  # the session list, then the chosen session's timeline
        settle(app)
    (s,) = sessions_of(app, "nora")
    t0 = float(s.column("t_s")[0])
    assert t0 >= 1.9 and h.clean_session.value == s.meta.session_id
    t, speed, chosen, excluded = h.clean_plot.data
    assert t[0] == 0.0 and t[-1] == pytest.approx(59 * 0.05) and np.all(np.isfinite(speed))
    h.clean_from.value, h.clean_to.value = 0.0, 1.0
    drive(app, tab, 1)
    t, speed, chosen, excluded = h.clean_plot.data
    assert np.isfinite(chosen).sum() == 21  # the range is drawn on the take's own axis
    app.commands.put(st.CleanSession(CID, s.meta.session_id, "range", 0.0, 1.0))
    drive(app, tab, 1)
    for _ in range(3):
        settle(app)
    (s,) = sessions_of(app, "nora")
    ((a, b),) = s.meta.excluded
    assert a == pytest.approx(t0) and b == pytest.approx(t0 + 1.0)  # written on the sim clock
    assert "0.0-1.0 s (take time)" in h.clean_status.content
    assert np.isfinite(h.clean_plot.data[3]).sum() == 21  # and shown as excluded
