"""A keyboard persona records a take through the app's real human path, without a browser.

As in test_app_session.py: the real viser server on a free port that nobody connects to, the
loop stepped by hand (one control step per tick). The persona's keys enter the input hub as
the injected script's messages, so parsing, the controller's reading, HumanInput's ramps and
the recorder's human take all run as for a person. No model is needed to record.
"""

import numpy as np
import pytest

from ndst_app.app import state as st
from ndst_app.app.persona_input import PersonaInput
from ndst_app.app.server import App
from ndst_app.app.settings import AppConfig
from ndst_app.data.session import list_sessions
from ndst_app.drivers.persona import PERSONAS, PersonaDriver, PersonaKeys
from ndst_app.sim.world import World

pytestmark = pytest.mark.slow  # records a rendered take through the app's loop

CID = 11  # the pretend tab


@pytest.fixture
def app(tmp_path):
    cfg = AppConfig(
        sessions_dir=tmp_path / "sessions",
        models_dir=tmp_path / "models",
        port=0,
        open_browser=False,
        warm_up_models=False,
        driver="pat",
        render_ahead=False,  # ticked back to back: no wait for a render process to fill
    )
    app = App(cfg)
    app.hub.set_controller(CID)
    yield app
    app.loop.shutdown()
    app.server.stop()


def test_a_persona_records_a_human_take_from_standstill(app):
    loop = app.loop
    assert loop.obs[0].speed_mps == 0.0
    persona = PersonaKeys(loop.track, PERSONAS["sporty"], loop.vehicle, app.cfg.ramps, loop.dt_s, 2)
    adapter = PersonaInput(app.hub, persona)
    assert adapter.client_id == CID
    app.commands.put(st.Record(CID))
    steps = 600  # 30 s of simulated driving: the start straight and the first curve
    for _ in range(steps):
        adapter.send(loop.obs[0])
        loop.tick()
    app.commands.put(st.StopRecording(CID))
    adapter.send(loop.obs[0])
    loop.tick()

    (s,) = list_sessions(app.cfg.sessions_dir, "pat")
    assert s.meta.complete and s.meta.source == "human" and len(s) == steps
    assert app.hub.rejected == 0 and not loop.recorder.paused
    speed, throttle = s.column("speed_mps"), s.column("throttle")
    assert speed[0] < 0.1 and speed[-1] > 15.0  # launched and got going
    # Keys through the ramps: throttle passes through intermediate values, not just 0 and 1.
    assert len(np.unique(np.round(throttle[(throttle > 0) & (throttle < 1)], 4))) >= 5
    assert np.abs(s.column("steering")).max() > 0.0  # it steered (the circuit curves)

    # The same persona headless (PersonaDriver's own KeyRamp) drives the same take.
    driver = PersonaDriver(loop.track, PERSONAS["sporty"], loop.vehicle, loop.dt_s, 2)
    with World(loop.track, loop.world_cfg, profiles=[loop.target]) as world:
        obs = world.observe(0)
        headless = []
        for _ in range(steps):
            u = driver.act(obs)
            headless.append((u.steering, u.throttle, u.brake))
            obs = world.step([u])[0]
    recorded = np.stack([s.column(c) for c in ("steering", "throttle", "brake")], axis=1)
    np.testing.assert_allclose(recorded, np.array(headless), atol=1e-5)
