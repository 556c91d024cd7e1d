"""The keyboard persona: key states like a person's, through the app's own ramps.

Physics only (no rendering, no torch). Figures asserted here were measured first and are
asserted with a margin; the docs (docs/personas.md) give the measuring commands.
"""

from dataclasses import dataclass

import numpy as np
import pytest

from ndst_app.app.input import HumanInput, InputHub
from ndst_app.app.persona_input import PersonaInput
from ndst_app.config import WorldConfig
from ndst_app.drivers.autodrive import autodrive_label, make_autodriver, validate_autodrive
from ndst_app.drivers.keyboard import KeyRamp, Keys, codes_of, keys_from_codes
from ndst_app.drivers.persona import (
    PERSONAS,
    PersonaDriver,
    PersonaKeys,
    curve_limited_speed,
    parse_persona,
)
from ndst_app.policies import parse_policy
from ndst_app.sim.targets import ConstantTarget
from ndst_app.sim.track import load_track
from ndst_app.sim.world import World

CFG = WorldConfig(render=False)
DT = CFG.dt_s


@dataclass
class Run:
    t: np.ndarray
    speed: np.ndarray
    target: np.ndarray
    curvature: np.ndarray
    progress_m: float
    off_road_events: int
    keys: list


def drive(track_name, spec, profile, duration_s=None, laps=None, seed=0, stop_at_mps=None):
    track = load_track(track_name)
    driver = PersonaDriver(track, parse_persona(spec), CFG.vehicle, DT, seed)
    rows, keys, off, was_off = [], [], 0, False
    with World(track, CFG, profiles=[profile]) as world:
        driver.reset()
        obs = world.observe(0)
        while not world.at_end():
            if duration_s is not None and obs.t_s >= duration_s:
                break
            if laps is not None and obs.lap >= laps:
                break
            if stop_at_mps is not None and obs.speed_mps >= stop_at_mps:
                break
            rows.append((obs.t_s, obs.speed_mps, obs.target_speed_mps, obs.station_m))
            obs = world.step([driver.act(obs)])[0]
            keys.append(driver.last_keys)
            off += obs.off_road and not was_off
            was_off = obs.off_road
    t, v, target, station = np.array(rows).T
    return Run(t, v, target, track.curvature_at(station), obs.progress_m, off, keys)


@pytest.fixture(scope="module")
def laps():
    """One lap of the test circuit per persona at a 20 m/s target (about 4 s each)."""
    return {
        n: drive("circuit-test", f"persona:{n}", ConstantTarget(20.0), laps=1) for n in PERSONAS
    }


# -- the keyboard path ---------------------------------------------------------------------------
def test_keys_through_the_hub_give_the_commands_of_the_driver():
    """PersonaDriver's KeyRamp and the app's HumanInput (fed by the adapter) agree exactly."""
    track = load_track("circuit-test")
    persona = parse_persona("persona:sporty")
    driver = PersonaDriver(track, persona, CFG.vehicle, DT, seed=3)
    hub = InputHub(timeout_s=1.0, clock=lambda: 0.0)
    hub.set_controller(5)
    adapter = PersonaInput(hub, PersonaKeys(track, persona, CFG.vehicle, None, DT, seed=3))
    human = HumanInput(hub, DT, vehicle=CFG.vehicle)
    pressed = set()
    with World(track, CFG, profiles=[ConstantTarget(20.0)]) as world:
        obs = world.observe(0)
        for _ in range(600):
            keys = adapter.send(obs)
            from_app = human.command(obs.speed_mps)
            from_driver = driver.act(obs)
            assert keys == driver.last_keys
            assert from_app == from_driver
            pressed |= {k for k in ("throttle", "brake", "left", "right") if getattr(keys, k)}
            obs = world.step([from_driver])[0]
    assert pressed == {"throttle", "brake", "left", "right"}  # every key was exercised
    assert hub.rejected == 0


def test_codes_round_trip():
    for keys in (Keys(), Keys(throttle=True, left=True), Keys(brake=True, right=True)):
        assert keys_from_codes(codes_of(keys)) == keys


def test_the_mirror_knows_the_ramp():
    """Fed the same keys, the persona's own mirror is the ramp the app runs."""
    track = load_track("circuit-test")
    persona_keys = PersonaKeys(track, PERSONAS["calm"], CFG.vehicle, None, DT, seed=1)
    ramp = KeyRamp(vehicle=CFG.vehicle)
    with World(track, CFG, profiles=[ConstantTarget(15.0)]) as world:
        obs = world.observe(0)
        for _ in range(300):
            u = ramp.update(persona_keys.decide(obs), DT, obs.speed_mps)
            m = persona_keys.mirror
            assert (m.steer_norm, m.throttle, m.brake) == (
                ramp.steer_norm,
                ramp.throttle,
                ramp.brake,
            )
            obs = world.step([u])[0]


# -- longitudinal ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(PERSONAS))
def test_launches_from_standstill(name):
    run = drive("straight-10km", f"persona:{name}", ConstantTarget(20.0), duration_s=10.0)
    first_w = next(i for i, k in enumerate(run.keys) if k.throttle)
    assert first_w * DT <= 0.35  # a reaction time, not more
    assert run.speed[-1] > 3.0  # measured: calm 4.8 m/s (it taps W), sporty 20 m/s


def test_stop_holds_the_brake_2_to_5_s_then_launches():
    class StopOnce:
        """20 m/s, a stop at 150 m, 20 m/s again as soon as the car stands still."""

        def reset(self):
            self.stood = False

        def target(self, progress_m, station_m, t_s, speed_mps):
            if progress_m > 150.0 and speed_mps < 0.05:
                self.stood = True
            return 20.0 if progress_m < 150.0 or self.stood else 0.0

    holds = []
    for seed in range(4):
        run = drive("straight-10km", "persona:calm", StopOnce(), duration_s=60.0, seed=seed)
        still = np.flatnonzero((run.speed < 0.1) & (run.t > 1.0))
        assert still.size, "never stopped"
        first = still[0]
        launch = next(i for i in range(first, len(run.keys)) if run.keys[i].throttle)
        assert all(k.brake for k in run.keys[first:launch])
        holds.append((launch - first) * DT)
        assert run.speed[-1] > 5.0  # it went on
    # 2-5 s drawn per stop, seen after a reaction time of 0.2-0.3 s.
    assert min(holds) >= 2.0 and max(holds) <= 5.5
    assert max(holds) - min(holds) > 0.3  # drawn, not fixed


def test_keeps_holding_the_brake_while_the_target_stays_zero():
    class StopAt100:
        def reset(self):
            pass

        def target(self, progress_m, station_m, t_s, speed_mps):
            return 15.0 if progress_m < 100.0 else 0.0

    run = drive("straight-10km", "persona:sporty", StopAt100(), duration_s=30.0)
    after = run.t > 20.0
    assert np.all(run.speed[after] < 0.05)
    assert all(k.brake and not k.throttle for k, a in zip(run.keys, after, strict=True) if a)


@pytest.mark.parametrize("name", sorted(PERSONAS))
def test_tracks_a_constant_target_within_its_band(name):
    p = PERSONAS[name]
    goal = 20.0 + p.target_offset_mps
    run = drive("straight-10km", f"persona:{name}", ConstantTarget(20.0), duration_s=80.0)
    assert run.speed.max() <= 20.0 + 0.5  # respects the limit, even at the end of the launch
    reached = np.argmax(run.speed >= goal - p.hysteresis_mps)
    assert reached > 0 and run.t[-1] - run.t[reached] > 30.0
    settled = run.speed[reached:]
    # Measured (seed 0): calm 17.9-18.8 m/s, sporty 19.5-20.0 m/s.
    assert settled.min() >= goal - p.hysteresis_mps - 0.3
    assert settled.max() <= goal + 0.3


def test_slows_for_curves(laps):
    for name, run in laps.items():
        p = PERSONAS[name]
        k = np.abs(run.curvature)
        sharp = k > 0.7 * k.max()
        assert run.speed[sharp].max() < 0.9 * run.speed[k == 0].max(), name
        # Lateral acceleration in the sharp curves stays near its own preference.
        assert np.max(run.speed[sharp] ** 2 * k[sharp]) < p.curve_ay_mps2 + 0.5, name


@pytest.mark.parametrize("name", sorted(PERSONAS))
def test_a_lap_of_the_test_circuit_stays_on_the_road(laps, name):
    run = laps[name]
    assert run.progress_m >= load_track("circuit-test").length_m
    assert run.off_road_events == 0


def test_calm_and_sporty_differ(laps):
    to_20 = {
        n: drive("straight-10km", f"persona:{n}", ConstantTarget(30.0), stop_at_mps=20.0)
        for n in PERSONAS
    }
    calm_m, sporty_m = to_20["calm"].progress_m, to_20["sporty"].progress_m
    assert calm_m > 1.5 * sporty_m  # calm taps W, sporty holds it
    assert laps["calm"].t[-1] > 1.1 * laps["sporty"].t[-1]  # and takes curves slower


# -- spec, seed, description ---------------------------------------------------------------------
def test_spec_overrides_and_describe():
    p = parse_persona("persona:calm:throttle_duty=0.3,target_offset_mps=-2")
    assert p.name == "calm" and p.throttle_duty == 0.3 and p.target_offset_mps == -2.0
    d = PersonaDriver(load_track("circuit-test"), p, seed=4).describe()
    assert d["kind"] == "persona" and d["seed"] == 4 and d["persona"]["throttle_duty"] == 0.3
    spec = parse_policy("scripted:persona:sporty:hysteresis_mps=0.8")
    assert spec.label == "scripted-persona-sporty" and autodrive_label("style-b") == "style-b"
    assert parse_policy("scripted:style-a").label == "scripted-style-a"


@pytest.mark.parametrize(
    "spec, message",
    [
        ("persona:grumpy", "unknown persona 'grumpy'"),
        ("persona:calm:speed=3", "bad persona parameter 'speed=3'"),
        ("persona:calm:hysteresis_mps", "bad persona parameter 'hysteresis_mps'"),
        ("persona:calm:hysteresis_mps=fast", "needs a number, got 'fast'"),
        ("persona:calm:hysteresis_mps=-1", "must be a finite number >= 0"),
        ("persona:calm:throttle_duty=1.5", "'throttle_duty' must be in (0, 1]"),
        ("persona:calm:reaction_min_s=0.5", "must not exceed 'reaction_max_s'"),
        ("persona:sporty:curve_ay_mps2=0", "'curve_ay_mps2' must be > 0"),
    ],
)
def test_bad_spec_is_one_line(spec, message):
    with pytest.raises(ValueError) as e:
        validate_autodrive(spec)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_seeded():
    def keys(seed):
        return drive("circuit-test", "persona:sporty", ConstantTarget(20.0), 40.0, seed=seed).keys

    assert keys(1) == keys(1)
    assert keys(1) != keys(2)


def test_make_autodriver_builds_either_kind():
    track = load_track("circuit-test")
    assert isinstance(make_autodriver("persona:calm", track, CFG.vehicle, DT), PersonaDriver)
    assert type(make_autodriver("style-b", track, CFG.vehicle, DT)).__name__ == "ScriptedDriver"


def test_curve_speed_is_the_slower_of_grip_and_ratio():
    track = load_track("circuit-test")
    p = PERSONAS["sporty"]
    stations = np.arange(0.0, track.length_m, 5.0)
    k_max = np.abs(track.curvature_at(stations)).max()
    speeds = [curve_limited_speed(track, p, s, 20.0, 25.0) for s in stations]
    expected = min(p.curve_speed_ratio * 25.0, np.sqrt(p.curve_ay_mps2 / k_max))
    assert min(speeds) == pytest.approx(expected, rel=1e-6)
    assert max(speeds) > expected + 5.0  # far from a curve it does not bind
