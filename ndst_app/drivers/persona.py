"""A keyboard persona: a scripted stand-in for a person driving with W, A, S and D.

Tests and benchmarks of the human path need a "person" that is repeatable. A persona decides
key states (never analog commands) at the control rate, and those keys go through the same
`KeyRamp` as a browser's keys, so everything downstream (ramps, speed-scaled steering, the
recorder) is exercised as it is for a person.

What makes it person-like and not a controller:
- it reacts to what it saw 150-300 ms ago (drawn per decision), but knows what its own
  fingers do: it tracks the ramp's steering and pedals through its own mirror of the ramp;
- throttle and brake are on/off; it holds its own speed (an offset from the target) within a
  hysteresis band, reading the speedometer's trend a little ahead (`anticipation_s`);
- a gentle persona taps W in pulses, a brisk one holds it; brakes are feathered to its own
  deceleration preference; curves are slowed for as the scripted expert does (see
  `ScriptedDriver.curve_limited_speed`), from its own lateral-acceleration preference;
- at a stop it holds S for a drawn 2-5 s (longer while the target stays 0), then launches;
- it keeps its lane by pure pursuit, pressing A or D when the ramp's steering is off from the
  wanted steering by more than a dead band.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ndst_app.config import VehicleConfig
from ndst_app.drivers import curves
from ndst_app.drivers.keyboard import KeyRamp, Keys, RampConfig, steer_limit
from ndst_app.drivers.specs import parse_params
from ndst_app.sim.track import Track
from ndst_app.sim.vehicle import throttle_brake_for_accel
from ndst_app.types import Control, Observation

SPEC_PREFIX = "persona:"
_STOPPED_MPS = 0.1  # below this the car stands still
_CREEP_MPS = 0.5  # at a stop, below this it holds S down (feathered until then: no jolt)


@dataclass(frozen=True)
class Persona:
    """How one keyboard driver reacts, holds speed, brakes, takes curves and steers."""

    name: str = "custom"  # preset name, for metadata
    reaction_min_s: float = 0.15  # shortest delay between seeing and pressing
    reaction_max_s: float = 0.30  # longest; each decision draws uniformly in between
    target_offset_mps: float = 0.0  # own speed relative to the target (negative: under it)
    hysteresis_mps: float = 0.6  # W again only this far below its own speed
    anticipation_s: float = 0.8  # lifts W when the speed, extrapolated this far, reaches its own
    throttle_duty: float = 1.0  # fraction of each tap period W is held while speeding up
    tap_period_s: float = 0.8  # period of the W taps (irrelevant at duty 1)
    brake_decel_mps2: float = 2.0  # deceleration it feathers S to, for speed and for curves
    curve_ay_mps2: float = 2.5  # lateral acceleration it accepts in curves
    curve_speed_ratio: float = 0.8  # at most this fraction of the target in curves
    stop_hold_min_s: float = 2.0  # shortest brake hold at a standstill
    stop_hold_max_s: float = 5.0  # longest; drawn per stop
    lookahead_s: float = 0.6  # pure-pursuit look-ahead time
    lookahead_min_m: float = 6.0  # shortest pure-pursuit look-ahead distance
    offset_gain_radpm: float = 0.02  # extra road-wheel angle per m of lane offset
    steer_deadband: float = 0.04  # ramp steering error (fraction of key lock) left alone


PERSONAS: dict[str, Persona] = {
    # Unhurried: under the target, taps W, brakes early and softly, slow in curves.
    "calm": Persona(
        name="calm",
        reaction_min_s=0.2,
        reaction_max_s=0.3,
        target_offset_mps=-1.0,
        hysteresis_mps=1.0,
        anticipation_s=0.5,
        throttle_duty=0.5,
        brake_decel_mps2=1.5,
        curve_ay_mps2=2.0,
        curve_speed_ratio=0.75,
    ),
    # Brisk but law-abiding: at the target, holds W, brakes late and firmly, quick in curves.
    "sporty": Persona(
        name="sporty",
        reaction_min_s=0.15,
        reaction_max_s=0.22,
        target_offset_mps=0.1,
        hysteresis_mps=0.5,
        anticipation_s=0.8,
        throttle_duty=1.0,
        brake_decel_mps2=3.0,
        curve_ay_mps2=3.5,
        curve_speed_ratio=0.85,
        stop_hold_min_s=2.0,
        stop_hold_max_s=3.0,
    ),
}

_SPEC_KEYS = {f.name for f in fields(Persona)} - {"name"}
_SIGNED_KEYS = {"target_offset_mps"}


def is_persona_spec(spec: str) -> bool:
    return spec.startswith(SPEC_PREFIX)


def parse_persona(spec: str) -> Persona:
    """`persona:NAME` or `persona:NAME:key=value,...`, e.g. `persona:calm:throttle_duty=0.3`."""
    if not is_persona_spec(spec):
        raise ValueError(f"a persona spec starts with '{SPEC_PREFIX}', got '{spec}'")
    name, _, rest = spec[len(SPEC_PREFIX) :].partition(":")
    if name not in PERSONAS:
        raise ValueError(f"unknown persona '{name}' (known: {', '.join(PERSONAS)})")
    changes = parse_params(rest, _SPEC_KEYS, "persona", _SIGNED_KEYS)
    persona = replace(PERSONAS[name], **changes)
    _check(persona)
    return persona


def _check(p: Persona) -> None:
    for key in ("brake_decel_mps2", "curve_ay_mps2", "curve_speed_ratio", "tap_period_s"):
        if getattr(p, key) <= 0:
            raise ValueError(f"persona parameter '{key}' must be > 0")
    if not 0 < p.throttle_duty <= 1:
        raise ValueError(
            f"persona parameter 'throttle_duty' must be in (0, 1], got {p.throttle_duty}"
        )
    if p.reaction_min_s > p.reaction_max_s:
        raise ValueError("persona parameter 'reaction_min_s' must not exceed 'reaction_max_s'")
    if p.stop_hold_min_s > p.stop_hold_max_s:
        raise ValueError("persona parameter 'stop_hold_min_s' must not exceed 'stop_hold_max_s'")


def curve_limited_speed(
    track: Track, persona: Persona, station_m: float, speed_mps: float, target_mps: float
) -> float:
    """Highest speed from which the persona can still slow for every curve ahead: the shared
    rule (drivers/curves.py) with the persona's preferences, planned below what it brakes at,
    since it reacts late."""
    return curves.curve_limited_speed(
        track,
        station_m,
        speed_mps,
        target_mps,
        0.7 * persona.brake_decel_mps2,
        persona.curve_speed_ratio,
        persona.curve_ay_mps2,
    )


class PersonaKeys:
    """Decides the held keys of one persona, once per control step."""

    def __init__(
        self,
        track: Track,
        persona: Persona,
        vehicle: VehicleConfig | None = None,
        ramps: RampConfig | None = None,
        dt_s: float = 0.05,
        seed: int = 0,
    ) -> None:
        self.track = track
        self.persona = persona
        self.vehicle = vehicle or VehicleConfig()
        self.dt_s = dt_s
        self.seed = seed
        # What its fingers have done: the same ramp the keys are fed into.
        self.mirror = KeyRamp(ramps, self.vehicle)
        self._history: deque[Observation] = deque(
            maxlen=int(math.ceil(persona.reaction_max_s / dt_s)) + 1
        )
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self.mirror.reset()
        self._history.clear()
        self._mode = "coast"  # "accel", "coast" or "brake"
        self._accel_since_s = 0.0
        self._now_s = 0.0  # its own clock, one step per decision
        self._stopping = False  # braking for a zero target
        self._stopped_at_s: float | None = None
        self._hold_s = 0.0
        self.delay_s = 0.0  # reaction delay of the last decision, for tests and plots

    def describe(self) -> dict:
        return {"kind": "persona", "persona": asdict(self.persona), "seed": self.seed}

    def decide(self, obs: Observation) -> Keys:
        """The keys to hold for the next step, from what it saw a reaction time ago."""
        p = self.persona
        self._history.append(obs)
        delay = self._rng.uniform(p.reaction_min_s, p.reaction_max_s)
        steps = min(int(round(delay / self.dt_s)), len(self._history) - 1)
        seen = self._history[-1 - steps]
        self.delay_s = steps * self.dt_s
        throttle, brake = self._pedals(seen)
        left, right = self._steer(seen, self.delay_s)
        keys = Keys(throttle=throttle, brake=brake, left=left, right=right)
        self.mirror.update(keys, self.dt_s, obs.speed_mps)
        self._now_s += self.dt_s
        return keys

    # -- longitudinal -------------------------------------------------------------------------
    def _pedals(self, seen: Observation) -> tuple[bool, bool]:
        # Taps and holds are timed by its own clock: fingers act now, whatever the eyes lag.
        p, v, t = self.persona, seen.speed_mps, self._now_s
        if seen.target_speed_mps < 0.5:
            return False, self._stop(seen)
        if self._stopping:
            self._stopping = False
            # The target rose as the car came to rest: still a stop, and held as one.
            if self._stopped_at_s is None and v < _CREEP_MPS:
                self._start_hold(t)
        if self._stopped_at_s is not None:
            if t - self._stopped_at_s < self._hold_s:
                return False, True
            self._stopped_at_s = None
        # The needle's trend: a person lifts before the speed is reached, not after.
        v_ahead = v + max(0.0, seen.ax_mps2) * p.anticipation_s
        goal = max(0.0, seen.target_speed_mps + p.target_offset_mps)
        # A curve is braked for without slack: its speed is already a braking profile.
        curve = curve_limited_speed(self.track, p, seen.station_m, v, seen.target_speed_mps)
        too_fast = v > goal + p.hysteresis_mps or v > curve
        goal = min(goal, curve)
        if self._mode == "brake":
            if v <= goal:
                self._mode = "coast"
        elif too_fast:
            self._mode = "brake"
        elif self._mode == "accel" and v_ahead >= goal:
            self._mode = "coast"
        elif self._mode == "coast" and v_ahead < goal - p.hysteresis_mps:
            self._mode = "accel"
            self._accel_since_s = t
        if self._mode == "brake":
            return False, self._feather_brake(v)
        if self._mode == "accel":
            phase = ((t - self._accel_since_s) / p.tap_period_s) % 1.0
            return phase < p.throttle_duty, False
        return False, False

    def _feather_brake(self, speed_mps: float) -> bool:
        """S pressed or released so the pedal (as its foot feels it) stays near its wish."""
        _, wish = throttle_brake_for_accel(self.vehicle, speed_mps, -self.persona.brake_decel_mps2)
        ramp, dt = self.mirror.cfg, self.dt_s
        pressed = min(1.0, self.mirror.brake + ramp.brake_rise_per_s * dt)
        released = max(0.0, self.mirror.brake - ramp.brake_fall_per_s * dt)
        return abs(pressed - wish) < abs(released - wish)

    def _stop(self, seen: Observation) -> bool:
        self._mode = "coast"
        self._stopping = True
        if seen.speed_mps < _STOPPED_MPS and self._stopped_at_s is None:
            self._start_hold(self._now_s)
        if seen.speed_mps < _CREEP_MPS:
            return True
        return self._feather_brake(seen.speed_mps)

    def _start_hold(self, t_s: float) -> None:
        p = self.persona
        self._stopped_at_s = t_s
        self._hold_s = self._rng.uniform(p.stop_hold_min_s, p.stop_hold_max_s)

    # -- lateral ------------------------------------------------------------------------------
    def wanted_steering(self, seen: Observation, delay_s: float) -> float:
        """Pure pursuit (normalised steering) from where the car is now by its own reckoning."""
        p, cfg = self.persona, self.vehicle
        v = seen.speed_mps
        # Dead reckoning over the reaction time: the road ahead is judged from the car's
        # present place, or the late look makes it weave.
        yaw = seen.yaw_rad + seen.yaw_rate_rps * delay_s
        mid = 0.5 * (seen.yaw_rad + yaw)
        x = seen.x_m + v * delay_s * math.cos(mid)
        y = seen.y_m + v * delay_s * math.sin(mid)
        station = seen.station_m + v * delay_s
        lookahead = max(p.lookahead_min_m, p.lookahead_s * v)
        rx = x - cfg.cg_to_rear_m * math.cos(yaw)
        ry = y - cfg.cg_to_rear_m * math.sin(yaw)
        tx, ty, _ = self.track.pose_at(station + lookahead, self.track.lane_offset_m)
        dx, dy = float(tx) - rx, float(ty) - ry
        alpha = math.atan2(dy, dx) - yaw
        delta = math.atan2(2.0 * cfg.wheelbase_m * math.sin(alpha), math.hypot(dx, dy))
        delta -= p.offset_gain_radpm * seen.lateral_offset_m
        return delta / cfg.max_steer_rad

    def _steer(self, seen: Observation, delay_s: float) -> tuple[bool, bool]:
        limit = steer_limit(seen.speed_mps, self.mirror.cfg, self.vehicle)
        goal = max(-1.0, min(1.0, self.wanted_steering(seen, delay_s) / limit))
        options = []
        for keys in (Keys(left=True), Keys(), Keys(right=True)):
            trial = copy.copy(self.mirror)
            trial.update(keys, self.dt_s, seen.speed_mps)
            options.append((trial.steer_norm, keys))
        released = options[1][0]
        if abs(released - goal) <= self.persona.steer_deadband:
            return False, False
        best = min(options, key=lambda o: abs(o[0] - goal))[1]
        return best.left, best.right


class PersonaDriver:
    """A Driver: the persona's keys through the app's `KeyRamp` into commands."""

    def __init__(
        self,
        track: Track,
        persona: Persona,
        vehicle: VehicleConfig | None = None,
        dt_s: float = 0.05,
        seed: int = 0,
        ramps: RampConfig | None = None,
    ) -> None:
        self.keys = PersonaKeys(track, persona, vehicle, ramps, dt_s, seed)
        self.ramp = KeyRamp(ramps, vehicle)
        self.dt_s = dt_s
        self.last_keys = Keys()

    def reset(self) -> None:
        self.keys.reset()
        self.ramp.reset()
        self.last_keys = Keys()

    def describe(self) -> dict:
        return self.keys.describe()

    def act(self, obs: Observation) -> Control:
        self.last_keys = self.keys.decide(obs)
        return self.ramp.update(self.last_keys, self.dt_s, obs.speed_mps)
