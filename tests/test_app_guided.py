"""A guided take in the app, without a browser: the programme restarts with the take, the HUD
says the next change, the plot shows the targets ahead, the session records its stop.

The person is a scripted driver read as the app's input device (HumanDriver), so the take
follows the programme the way someone watching the HUD would; the loop is stepped by hand.
"""

import numpy as np
import pytest
from conftest import headless_app

from ndst_app.app import state as st
from ndst_app.app.handles import TARGET_FREE, TARGET_GUIDED
from ndst_app.data.session import list_sessions
from ndst_app.drivers.human import HumanDriver
from ndst_app.drivers.scripted import PRESETS, ScriptedDriver

pytestmark = pytest.mark.slow  # records a rendered take through the app's loop

CID = 3


@pytest.fixture
def app(tmp_path):
    # No baseline in models: the app still drives and records.
    # circuit-train: the stretches below are this track's.
    with headless_app(
        tmp_path / "sessions", tmp_path / "models", CID, driver="gina", track="circuit-train"
    ) as app:
        person = ScriptedDriver(app.loop.track, PRESETS["style-b"])
        app.loop.human_driver = HumanDriver(person.act)
        yield app


def tick(app, n=1):
    for _ in range(n):
        app.loop.tick()


def test_guided_take_is_the_default_and_records_its_stop(app):
    loop, h = app.loop, app.loop.h
    assert h.target_mode.value == TARGET_GUIDED and loop.target.guided
    # circuit-train is short for a gentle driver: the note names the track made for a take.
    assert "personal-train" in h.guided_note.content
    # Drive freely at 20 m/s to the end of the first straight, then record a guided take
    # there: its programme starts where the car is.
    app.loop.commands.put(st.SetTarget(CID, False, 20.0, guided=False))
    tick(app)
    assert not loop.target.guided and "Free driving" in h.guided_note.content
    while loop.obs[0].station_m < 560.0:
        tick(app)
    app.loop.commands.put(st.SetTarget(CID, False, 20.0, guided=True, seed=5))
    app.loop.commands.put(st.Record(CID))
    tick(app)
    assert loop.recorder.recording and h.target_mode.disabled
    start_m = loop.obs[0].progress_m
    guidance = loop.target.upcoming(loop.obs[0].progress_m)
    assert guidance is not None and guidance.next_mps is not None and guidance.in_m > 0
    # The HUD says it, and the speed plot has targets ahead of now.
    loop.views.hud(loop.snapshot())
    assert f"next: {guidance.next_mps:.0f} m/s in" in h.hud.content
    loop.views.plots(loop.snapshot())
    t, _, _, ahead, *_ = (np.asarray(a) for a in h.plots.live_speed.handle.data)
    assert np.isfinite(ahead[t > loop.obs[0].t_s]).any()
    saw_stop_hud = False
    stood_s = launched = 0.0
    for _ in range(20 * 120):
        tick(app)
        o = loop.obs[0]
        if loop.target.upcoming(o.progress_m).stopping and not saw_stop_hud:
            loop.views.hud(loop.snapshot())
            saw_stop_hud = "STOP: stand still" in h.hud.content
        if o.speed_mps < 0.1 and o.target_speed_mps == 0.0:
            stood_s += loop.dt_s
        if stood_s > 0 and o.speed_mps > 3.0:
            launched = o.progress_m - start_m
            break
    assert saw_stop_hud and stood_s >= 3.0 - 1e-6 and launched > 0
    app.loop.commands.put(st.StopRecording(CID))
    tick(app)
    (s,) = list_sessions(app.cfg.sessions_dir, "gina")
    assert s.meta.extra["target_profile"] == "guided:5"
    v, target = s.column("speed_mps"), s.column("target_speed_mps")
    # The recorded stop: target 0 while the car stood, then the launch's target (a crawl below
    # 8 m/s, or every other stop a zone's 12-25 m/s).
    still = (v < 0.1) & (target == 0.0)
    assert still.sum() >= 59  # the 3 s hold at 20 Hz (its first row is the one that stops)
    after = target[np.flatnonzero(still)[-1] + 1 :]
    assert 0 < after[0] < 8.0 or 12.0 <= after[0] <= 25.0
    # Free driving again: the HUD has no guidance line.
    app.loop.commands.put(st.SetTarget(CID, True, 20.0, guided=False))
    tick(app)
    loop.views.hud(loop.snapshot())
    assert "next:" not in h.hud.content and not h.zones.disabled
    assert TARGET_FREE in h.target_mode.options
