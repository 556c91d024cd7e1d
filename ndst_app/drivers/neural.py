"""The neural driver: the BDM alone, or BDM + PB, with post-processing and a safety guard.

Order of operations each step:
1. both networks predict from the camera frame, the speed and the target speed (for the PB,
   the target within the range its take taught it, `DriverEnvelope.pb_target_mps`); the frame
   first goes through the sessions' JPEG round trip (`data.session.as_stored`), so the networks
   see it as they saw their training frames;
2. the guard bounds the PB's output against the BDM's (below);
3. the PB weight moves toward 1 (PB on) or 0 (off) at a limited rate, and the command is the
   blend, so switching the PB mid-drive never jerks the car;
4. the authors' run-loop post-processing: clip, then the brake thresholds.

The guard keeps the BDM's safety-critical actions, the property the paper builds NDST on
("any safety-related decisions made by the BDM will be reflected in the final output"):
- a BDM brake above `keep_brake_above` is never weakened, and then the PB may not add throttle;
- the PB may not steer further from the BDM than `max_steer_correction`;
- the PB may not push the lateral acceleration beyond `max_ay_mps2`: where the car already
  corners harder than that, it may not add throttle beyond the BDM's nor brake less;
  and its steering is clipped to the envelope unless the BDM itself asks for more.
With a PB that carries its driver's envelope (drivers/envelope.py), more rules keep the
car inside what its driver or the BDM would do:
- above the envelope (the driver's top speed, the target plus their overshoot or their own
  level under it, the speed from which their braking meets the curves ahead) the PB may not
  add throttle beyond the BDM's nor brake less; `coast_above_mps` past it the throttle is
  cut (past a curve's bound at once, `curve_coast_above_mps`), and further past it the car
  brakes in proportion;
- launch: below `launch_below_mps` with a target above zero, a PB that has not asked to go
  for `launch_after_s` may not hold the car where the BDM would move off, until the car is
  past that speed (a take that taught "brake" or a creep there never strands the car; a PB
  that launches gently is left alone). With an envelope the same holds below `launch_share`
  of the lower of the target and the envelope's bound: a PB once braked to 1.5 m/s and crept
  on for 700 m of an open road under a 20 m/s target, the rule lifting it past 2 m/s each
  time; no driver showed it that, and the bound already says where a curve asks for less;
- progress: far below the target on a clear road, the PB's pedal is at least the one its
  driver kept there (`DriverEnvelope.progress_floor`), unless the BDM brakes firmly or the
  car corners past `max_ay_mps2`; and for a driver whose fastest stretch was cut short
  while accelerating, from the speeds of its last seconds up to `aim_margin_mps` under the
  level they were heading for, the pedal for the acceleration they still had. It only ever
  acts below the envelope's bounds, so it takes the car nowhere faster than the driver
  went or was going. And on an approach (from where the speed fell under the band the
  driver held a speed in, until `approach_release_mps` under their level), from
  `progress_gap_mps` under that level, the pedal for the acceleration the driver had there:
  a PB that eases off early levels inside the last metres per second, short of where its
  driver, pressing until their level, let go.
Every step where a rule changed the PB's output counts as one intervention, and each rule's
steps are counted by name (`GUARD_RULES`); the per-step `guard` value is the bit mask of the
rules that acted (bit i = GUARD_RULES[i]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ndst_app.config import VehicleConfig
from ndst_app.data.session import as_stored
from ndst_app.drivers.envelope import DriverEnvelope
from ndst_app.drivers.guard_rules import BIT, GUARD_RULES, rules_of
from ndst_app.nn.pb import NDST
from ndst_app.nn.preprocess import ACTION_HIGH, ACTION_LOW
from ndst_app.sim.lookahead import LookaheadConfig, curvature_lookahead
from ndst_app.sim.track import Track
from ndst_app.sim.vehicle import throttle_brake_for_accel
from ndst_app.types import Control, Observation


class PolicyError(ValueError):
    """The networks cannot drive (their output is not finite); the drive must end."""


@dataclass(frozen=True)
class PostProcess:
    """The authors' run loop (as in the NDST paper), thresholds in this simulator's brake units.

    The authors zeroed brake below 0.2 with a brake whose full travel gave about 5 m/s^2.
    Here brake 0.2 already gives about 1.9 m/s^2, so that threshold would erase every gentle
    stop of a gentle style; the dead band is kept, smaller, and the steering factors are theirs.
    """

    hard_brake: float = 0.5  # above: throttle 0, steering x hard_steer_factor
    hard_steer_factor: float = 0.8  # the authors' value
    firm_brake: float = 0.2  # above: throttle 0, steering x firm_steer_factor
    firm_steer_factor: float = 0.9  # the authors' value
    brake_deadband: float = 0.02  # below: brake 0 (the authors: 0.2, see above)

    def cancels_throttle(self, brake: float) -> bool:
        """Whether `apply` drops the throttle for this brake whatever the throttle."""
        return brake > min(self.hard_brake, self.firm_brake)

    def apply(self, steering: float, throttle: float, brake: float) -> Control:
        steering = min(1.0, max(-1.0, steering))
        throttle = min(1.0, max(0.0, throttle))
        brake = min(1.0, max(0.0, brake))
        if self.cancels_throttle(brake):
            hard = brake > self.hard_brake
            factor = self.hard_steer_factor if hard else self.firm_steer_factor
            return Control(steering * factor, 0.0, brake)
        if brake < self.brake_deadband:
            return Control(steering, throttle, 0.0)
        # Gentle braking: the pedals are exclusive, the larger one wins.
        return (
            Control(steering, 0.0, brake) if brake >= throttle else Control(steering, throttle, 0.0)
        )


@dataclass(frozen=True)
class GuardConfig:
    """Bounds on what the PB may change (see the module docstring)."""

    keep_brake_above: float = 0.15  # a BDM brake above this is kept (about 1.4 m/s^2)
    max_steer_correction: float = 0.05  # |PB steering - BDM steering|, fraction of full lock
    max_ay_mps2: float = 5.0  # lateral-acceleration envelope
    pb_switch_per_s: float = 2.0  # PB weight change rate: off -> on in 0.5 s
    use_envelope: bool = True  # apply the driver's envelope when the PB's card has one
    approach_band_mps: float = 0.5  # below the envelope by less: no more throttle than the BDM
    coast_above_mps: float = 0.5  # above the envelope by more: no throttle at all
    # The same for the curve bound: it is already a high quantile of the driver's own curve
    # speeds plus a margin, and the BDM, seeing the straight after a curve, opens the throttle
    # before the curve ends: let through, it took the car out of the curves faster than the
    # driver left them.
    curve_coast_above_mps: float = 0.0
    brake_above_mps: float = 1.5  # above the envelope by more: brake, per m/s beyond it
    brake_per_mps: float = 0.08  # brake command per m/s past brake_above_mps (up to 0.4)
    launch_after_s: float = 1.0  # not launching this long with a target > 0: the rule acts
    launch_min_target_mps: float = 1.0  # targets below this are a stop: the car may stand
    launch_below_mps: float = 2.0  # slower than this the car has not launched yet
    launch_pedal: float = 0.05  # a PB asking less throttle - brake than this is not launching
    launch_still_s: float = 3.0  # under 0.3 m/s this long with a target > 0: not launching
    # With an envelope: slower than this share of min(target, envelope bound) is not launched
    # either (0: only `launch_below_mps`).
    launch_share: float = 0.5


class NeuralDriver:
    """Drives from the camera. `pb_enabled` may be flipped at any step.

    A PB trained with the look-ahead option also reads the road's curvature ahead of the
    car: `lookahead` is its config (from the PB's card) and `track` the road being driven
    (an attribute, so the app can change it between drives).
    """

    def __init__(
        self,
        policy: NDST,
        vehicle: VehicleConfig | None = None,
        dt_s: float = 0.05,
        pb_enabled: bool = True,
        guard: GuardConfig | None = None,
        post: PostProcess | None = None,
        lookahead: LookaheadConfig | None = None,
        track: Track | None = None,
        envelope: DriverEnvelope | None = None,
    ) -> None:
        need = policy.lookahead_size
        if need and (lookahead is None or lookahead.size != need):
            have = "none" if lookahead is None else f"{lookahead.size} values"
            raise ValueError(f"this PB reads {need} look-ahead values, its config gives {have}")
        self.policy = policy
        self.lookahead = lookahead if need else None
        self.track = track
        self.vehicle = vehicle or VehicleConfig()
        self.dt_s = dt_s
        self.guard = guard or GuardConfig()
        self.post = post or PostProcess()
        self.envelope = envelope if self.guard.use_envelope else None
        self.pb_enabled = pb_enabled and policy.pb is not None
        self.reset()

    @property
    def has_pb(self) -> bool:
        return self.policy.pb is not None

    def set_pb(self, enabled: bool) -> None:
        self.pb_enabled = bool(enabled) and self.has_pb

    def reset(self) -> None:
        self.pb_weight = 1.0 if self.pb_enabled else 0.0
        self.interventions = 0
        self.rule_counts = dict.fromkeys(GUARD_RULES, 0)
        self._stuck_s = 0.0
        self._still_s = 0.0
        self._approaching = False
        self.last: dict[str, float] = {}

    def envelope_speed(self, obs: Observation) -> tuple[float, str]:
        """The envelope's speed bound here and the rule that sets it (inf, "" without one)."""
        env = self.envelope
        if env is None:
            return math.inf, ""
        bounds = [
            (env.top_speed_mps(), "top_speed"),
            (env.target_speed_mps(obs.target_speed_mps), "target_speed"),
        ]
        if self.track is not None:
            bounds.append(
                (
                    env.curves_ahead_mps(
                        self.track, obs.station_m, obs.speed_mps, obs.target_speed_mps
                    ),
                    "curve_speed",
                )
            )
        return min(bounds)

    def follow_approach(self, obs: Observation) -> None:
        """Keep the approach state: on from where the speed falls under the band the driver
        held a speed in (where they would press again) until the speed reaches where their
        approach ends, as a keyboard driver presses at the bottom of their saw-tooth and lets
        go at its top (drivers/envelope.py)."""
        env = self.envelope
        if env is None:
            return
        v, target = obs.speed_mps, obs.target_speed_mps
        if env.approach_done(v, target):
            self._approaching = False
        elif env.below_hold_band(v, target):
            self._approaching = True

    def _approach_accel(self, v: float, target: float, clear: float) -> float:
        env = self.envelope
        if env is None or not self._approaching:
            return 0.0
        return env.approach_accel_mps2_at(v, target, clear)

    def progress_floor(self, obs: Observation) -> float:
        """The least pedal the driver kept in this state: far below the target on a clear road;
        on the way from a cut-short fastest stretch to the level they were heading for, the
        pedal for the acceleration they still had; on an approach to their level, the pedal
        for the acceleration they had there (drivers/envelope.py). 0 when none applies or the
        road ahead is unknown."""
        env = self.envelope
        if env is None or self.track is None:
            return 0.0
        v, target = obs.speed_mps, obs.target_speed_mps
        # The road-ahead scan only where a floor could bind: near the target (most steps)
        # the rule cannot act whatever the road holds.
        could = env.progress_floor(v, target, math.inf) > 0.0
        could = could or env.progress_accel_mps2(v, target, math.inf) > 0.0
        if not could and self._approach_accel(v, target, math.inf) <= 0.0:
            return 0.0
        clear = env.clear_road_mps(self.track, obs.station_m, v, target)
        floor = env.progress_floor(v, target, clear)
        accel = max(
            env.progress_accel_mps2(v, target, clear), self._approach_accel(v, target, clear)
        )
        if accel > 0.0:
            floor = max(floor, throttle_brake_for_accel(self.vehicle, v, accel)[0])
        return floor

    def guarded(
        self,
        bdm: np.ndarray,
        pb: np.ndarray,
        obs: Observation,
        envelope_bound: tuple[float, str] | None = None,
        progress_floor: float | None = None,
    ) -> tuple[np.ndarray, int]:
        """The PB's action bounded by the guard, and the bit mask of the rules that changed it
        (`envelope_bound`, `progress_floor`: `envelope_speed(obs)`, `progress_floor(obs)`
        when the caller has them already)."""
        if progress_floor is None:
            progress_floor = self.progress_floor(obs)
        g = self.guard
        out = pb.astype(float).copy()
        mask = 0

        def note(rule: str, before: np.ndarray) -> None:
            nonlocal mask
            if np.any(np.abs(out - before) > 1e-9):
                mask |= BIT[rule]

        before = out.copy()
        s_lo, s_hi = bdm[0] - g.max_steer_correction, bdm[0] + g.max_steer_correction
        out[0] = min(s_hi, max(s_lo, out[0]))
        # Steering envelope: |ay| ~ v^2 tan(delta) / L, unless the BDM itself steers harder.
        v2 = max(obs.speed_mps, 1.0) ** 2
        limit = (
            math.atan(g.max_ay_mps2 * self.vehicle.wheelbase_m / v2) / self.vehicle.max_steer_rad
        )
        limit = max(limit, abs(float(bdm[0])))
        out[0] = min(limit, max(-limit, out[0]))
        note("steering", before)
        if bdm[2] > g.keep_brake_above:
            before = out.copy()
            out[2] = max(out[2], bdm[2])
            out[1] = min(out[1], bdm[1])
            note("bdm_brake", before)
        if abs(obs.ay_mps2) > g.max_ay_mps2:
            before = out.copy()
            out[1] = min(out[1], bdm[1])
            out[2] = max(out[2], bdm[2])
            note("lateral_accel", before)
        bound, rule = envelope_bound if envelope_bound is not None else self.envelope_speed(obs)
        excess = obs.speed_mps - bound
        if excess > -g.approach_band_mps:
            before = out.copy()
            out[1] = min(out[1], bdm[1])
            out[2] = max(out[2], bdm[2])
            coast = g.curve_coast_above_mps if rule == "curve_speed" else g.coast_above_mps
            if excess > coast:
                out[1] = 0.0
            if excess > g.brake_above_mps:
                push = min(0.4, g.brake_per_mps * (excess - g.brake_above_mps) + 0.02)
                out[2] = max(out[2], push)
            note(rule, before)
        if (
            progress_floor > 0.0
            and bdm[2] <= g.keep_brake_above
            and abs(obs.ay_mps2) <= g.max_ay_mps2
            and max(out[1], 0.0) - max(out[2], 0.0) < progress_floor
        ):
            before = out.copy()
            out[1] = max(out[1], progress_floor)
            out[2] = 0.0
            note("progress", before)
        if self._stuck_s >= g.launch_after_s and bdm[1] > bdm[2] and bdm[2] <= g.keep_brake_above:
            before = out.copy()
            out[1] = max(out[1], bdm[1])
            out[2] = min(out[2], bdm[2])
            note("launch", before)
        return out, mask

    def network_inputs(self, obs: Observation) -> tuple[np.ndarray, np.ndarray | None]:
        """The frame as the networks read it (stored: the JPEG round trip) and the look-ahead
        input (None without one)."""
        if obs.image is None:
            raise ValueError("the neural driver needs camera images (world rendering is off)")
        ahead = None
        if self.lookahead is not None:
            if self.track is None:
                raise ValueError("this PB reads the road ahead: the driver needs the track")
            ahead = curvature_lookahead(self.track, obs.station_m, self.lookahead, obs.speed_mps)[0]
        return as_stored(obs.image), ahead

    def pb_target_mps(self, obs: Observation) -> float:
        """The target the PB reads: within what its take taught it (drivers/envelope.py), so a
        target it never saw reads as the nearest it did. The guard keeps the real one."""
        if self.envelope is None:
            return obs.target_speed_mps
        return self.envelope.pb_target_mps(obs.speed_mps, obs.target_speed_mps)

    def act(self, obs: Observation) -> Control:
        image, ahead = self.network_inputs(obs)
        bdm, pb = self.policy.predict_frame(image, obs.speed_mps, self.pb_target_mps(obs), ahead)
        return self.decide(obs, bdm, pb)

    def _launch_pedal(self, pb: np.ndarray) -> float:
        throttle, brake = max(float(pb[1]), 0.0), max(float(pb[2]), 0.0)
        return -brake if self.post.cancels_throttle(brake) else throttle - brake

    def decide(self, obs: Observation, bdm: np.ndarray, pb: np.ndarray | None) -> Control:
        """The command from the networks' raw outputs for obs: guard, PB blend, post-process."""
        if not np.all(np.isfinite(bdm)) or (pb is not None and not np.all(np.isfinite(pb))):
            # NaN weights (a damaged model file) would otherwise drive as "no command".
            which = "BDM" if not np.all(np.isfinite(bdm)) else "PB"
            raise PolicyError(f"the {which}'s output is not a number: its model is damaged")
        if pb is not None:
            # A saturation-aware PB may ask past what the car applies (throttle 1.3 is full
            # throttle, nn/fit.py); the guard and the blend work on applied commands.
            pb = np.clip(pb, ACTION_LOW, ACTION_HIGH)
        step = self.guard.pb_switch_per_s * self.dt_s
        goal = 1.0 if self.pb_enabled else 0.0
        self.pb_weight += min(step, max(-step, goal - self.pb_weight))
        mask = 0
        action = bdm
        g = self.guard
        # With the PB off and faded out no rule can act: the envelope is not read (one
        # curves-ahead scan a step), and the launch clock restarts when it is switched on.
        active = pb is not None and (self.pb_enabled or self.pb_weight > 0.0)
        envelope_bound = self.envelope_speed(obs) if active else (math.inf, "")
        launched_mps = g.launch_below_mps
        if math.isfinite(envelope_bound[0]):
            allowed = min(envelope_bound[0], obs.target_speed_mps)
            launched_mps = max(launched_mps, g.launch_share * allowed)
        waiting = (
            active
            and obs.speed_mps < launched_mps
            and obs.target_speed_mps >= g.launch_min_target_mps
        )
        self._still_s = self._still_s + self.dt_s if waiting and obs.speed_mps < 0.3 else 0.0
        # The pedals as applied: a negative brake is no brake (a PB once asked throttle 0.026
        # and brake -0.027, "0.053 of pedal", and the car stood for 60 s), and a firm brake
        # cancels the throttle in the post-process (a PB asking throttle 0.63 and brake 0.46
        # in a hairpin read as launching, +0.17, and stood, rolling 0.3 m/s every 4 s when the
        # still clause let it go). A car that has not rolled for `launch_still_s` is not
        # launching, whatever its PB asks.
        pedal = self._launch_pedal(pb) if pb is not None else 0.0
        stuck = waiting and (pedal < g.launch_pedal or self._still_s >= g.launch_still_s)
        self._stuck_s = self._stuck_s + self.dt_s if stuck else 0.0
        self.follow_approach(obs)
        if pb is not None and self.pb_weight > 0.0:
            safe_pb, mask = self.guarded(bdm, pb, obs, envelope_bound, self.progress_floor(obs))
            action = (1.0 - self.pb_weight) * bdm + self.pb_weight * safe_pb
            self.interventions += int(mask != 0)
            for rule in rules_of(mask):
                self.rule_counts[rule] += 1
        nan = float("nan")
        self.last = {
            "bdm_steering": float(bdm[0]),
            "bdm_throttle": float(bdm[1]),
            "bdm_brake": float(bdm[2]),
            "pb_steering": float(pb[0]) if pb is not None else nan,
            "pb_throttle": float(pb[1]) if pb is not None else nan,
            "pb_brake": float(pb[2]) if pb is not None else nan,
            "pb_weight": self.pb_weight,
            "guard": float(mask),
        }
        return self.post.apply(float(action[0]), float(action[1]), float(action[2]))


def shares_bdm(b: NeuralDriver, a: NeuralDriver) -> bool:
    """Whether A, the BDM alone, can ride on B's forward pass: the same BDM weights and scale
    (A/B's baseline against a PB trained on it)."""
    if a.has_pb or a.policy.bdm_scale != b.policy.bdm_scale:
        return False
    wa, wb = a.policy.bdm.state_dict(), b.policy.bdm.state_dict()
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def act_pair(
    b: NeuralDriver, a: NeuralDriver, obs_b: Observation, obs_a: Observation
) -> tuple[Control, Control]:
    """B's and A's commands from one forward pass of their shared BDM (`shares_bdm`): both
    frames go through it as a batch of two, then each driver applies its own rules."""
    image_b, ahead_b = b.network_inputs(obs_b)
    image_a, _ = a.network_inputs(obs_a)
    # B's PB runs on both rows; A's row of it is never used, so its look-ahead is zeros.
    ahead = None if ahead_b is None else np.stack([ahead_b, np.zeros_like(ahead_b)])
    bdm, pb = b.policy.predict_frames(
        np.stack([image_b, image_a]),
        [obs_b.speed_mps, obs_a.speed_mps],
        [b.pb_target_mps(obs_b), obs_a.target_speed_mps],
        ahead,
    )
    return b.decide(obs_b, bdm[0], None if pb is None else pb[0]), a.decide(obs_a, bdm[1], None)
