"""The product's promise in the app, without a browser: a keyboard persona records a guided
take through the app's human-input path, Personalize trains with the app's defaults, and the
autopilot with PB on launches from standstill and laps a circuit the PB never saw; an A/B
from standstill finishes and its verdict follows the rules.

The real viser server on a free port nobody connects to, the shipped baseline (an untrained
one cannot drive a lap), the loop stepped by hand. Slow: about ten minutes on 2 cores.
"""

import shutil
import time
from pathlib import Path

import pytest
from conftest import headless_app

from ndst_app.app import modes
from ndst_app.app import state as st
from ndst_app.app.persona_input import PersonaInput
from ndst_app.app.state import Mode
from ndst_app.data.session import list_sessions
from ndst_app.drivers.persona import PERSONAS, PersonaKeys
from ndst_app.nn.checkpoint import load_pb

# About ten minutes on 2 idle cores, more on a loaded machine: past the default 600 s.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "baseline"
CID = 21
DRIVER = "pat"


def wait_until(app, pred, timeout_s, what, sleep_s=0.0):
    """Tick the loop until pred() holds; fail naming what did not happen."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out waiting for {what}")
        app.loop.tick()
        if sleep_s:
            time.sleep(sleep_s)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    shutil.copytree(SHIPPED, root / "models" / "baseline")
    with headless_app(root / "sessions", root / "models", CID, driver=DRIVER) as app:
        yield app


def drive_persona(app, seconds: float, seed: int) -> None:
    loop = app.loop
    keys = PersonaKeys(loop.track, PERSONAS["sporty"], loop.vehicle, app.cfg.ramps, loop.dt_s, seed)
    adapter = PersonaInput(app.hub, keys)
    for _ in range(int(seconds / loop.dt_s)):
        adapter.send(loop.obs[0])
        loop.tick()


def test_a_guided_take_personalized_with_the_defaults_launches_laps_and_compares(app):
    loop = app.loop
    assert loop.target.guided  # the guided take is the default way to record
    app.commands.put(st.Record(CID))
    drive_persona(app, 150.0, seed=0)
    app.commands.put(st.StopRecording(CID))
    loop.tick()
    (take,) = list_sessions(app.cfg.sessions_dir, DRIVER)
    assert take.meta.complete and take.meta.source == "human"
    assert take.meta.extra["target_profile"].startswith("guided")
    assert (take.column("target_speed_mps") == 0).any()  # the programme's stop

    app.commands.put(st.StartPersonalize(CID, epochs=app.cfg.personalize.epochs))
    loop.tick()
    wait_until(app, lambda: not loop.training.busy, 1200.0, "Personalize", sleep_s=0.02)
    state = loop.training.job.state
    assert state.error is None and not state.cancelled, state.error
    model_dir = Path(state.result["model_dir"])
    _, card = load_pb(model_dir)
    cfg = card["personalize_config"]  # the app's defaults are the default recipe
    assert cfg["lookahead"] and cfg["retrain_all_rows"] and card["envelope"] is not None
    model = f"personal:{DRIVER}/{model_dir.name}"

    # A circuit the PB has not seen, at a set speed, from standstill at the start line.
    app.commands.put(st.SetTrack(CID, "circuit-test"))
    app.commands.put(st.SetTarget(CID, False, 18.0, guided=False))
    app.commands.put(st.ResetCar(CID))
    loop.tick()
    assert loop.track.name == "circuit-test" and loop.obs[0].speed_mps == 0.0
    app.commands.put(st.StartAutopilot(CID, model=model, pb_on=True))
    wait_until(app, lambda: loop.mode is Mode.AUTOPILOT, 120.0, "the autopilot", 0.01)
    assert loop.autopilot.driver.pb_enabled and loop.autopilot.driver.envelope is not None
    for _ in range(int(30.0 / loop.dt_s)):  # 30 s of simulated time to get going
        loop.tick()
        if loop.obs[0].speed_mps > 5.0:
            break
    assert loop.obs[0].speed_mps > 5.0, "PB on did not launch from standstill"
    wait_until(
        app,
        lambda: loop.obs[0].lap >= 1 or loop.mode is not Mode.AUTOPILOT,
        3600.0,
        "a lap of circuit-test",
    )
    assert loop.mode is Mode.AUTOPILOT, "the autopilot stopped before the lap: it left the road"
    assert loop.obs[0].lap >= 1
    counts = loop.autopilot.driver.rule_counts
    loop.views.hud(loop.snapshot())
    if any(counts.values()):
        assert "Guard" in loop.h.hud.content
    app.commands.put(st.StopDrive(CID))
    loop.tick()

    # The person's own drive here is the A/B's reference (recorded after training).
    app.commands.put(st.ResetCar(CID))
    app.commands.put(st.Record(CID))
    loop.tick()
    drive_persona(app, 60.0, seed=1)
    app.commands.put(st.StopRecording(CID))
    loop.tick()
    wait_until(app, lambda: modes.reference_session(loop) is not None, 60.0, "the reference", 0.01)

    app.commands.put(st.StartAB(CID, model=model, distance_m=600.0, start_speed_mps=0.0))
    wait_until(app, lambda: loop.mode is Mode.AB, 120.0, "the A/B drive", 0.01)
    ab = loop.ab
    wait_until(app, lambda: ab.done, 3600.0, "the A/B to finish")
    assert all(ab.finished)
    verdict = ab.result["verdict"]
    assert verdict is not None
    text = loop.h.ab_result.content
    assert "A/B finished" in text
    outcomes = [ab.outcome(i, ab.result[k]) for i, k in ((1, "a"), (0, "b"))]
    failed = [o.label for o in outcomes if o.off_road_events or not o.completed]
    # A car that left the road or did not finish is never the closer one.
    assert verdict.closer not in failed
    if verdict.closer is None:
        assert "Closer to you" not in text
    else:
        assert f"Closer to you: {verdict.closer}" in text
    assert outcomes[1].completed, "B (PB on, from standstill) did not finish its 600 m"
