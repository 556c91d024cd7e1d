"""The driver's envelope: how fast this person drove, for the situation, and how near the target.

A PB answers states its training data never showed (above the target, above the driver's
top speed, a curve sharper than any they took) with whatever its weights extrapolate, and a
5-minute take leaves many such states. The envelope is measured once from the training rows
and stored in the PB's card; while driving, the guard (drivers/neural.py) lets the PB take
the car above it only as far as the BDM itself goes. So a PB never takes the car where
neither its driver nor the BDM would go.

Three bounds from above, the lowest applies:
- top speed: the highest speed the driver drove, plus `speed_margin_frac`; or, when the take
  ended their fastest stretch for them (at their fastest they were still accelerating, more
  than `aim_margin_mps` under their own level at the target), the level they were heading
  for (`aimed_speed_mps`). A gentle driver's fastest on circuit-train's 450 m straights was
  25 m/s while accelerating toward a 29 m/s target they held at 27.5; held to 25, their PB
  never drove a long straight as they would (docs/results.md);
- target: the target plus the driver's own overshoot (the 99th percentile of speed - target,
  away from the 10 s after a target drop) plus `target_margin_mps`: a driver who always kept
  to the target is held to it. A driver who kept *under* it is held to their own level: where
  they held a speed on a clear road under a steady target, the same quantile of speed -
  target, when that is below 0 (`own_offset_mps`). A persona keeping 2 m/s under every target
  once had a PB that drove up to 2.9 m/s above that level, past the target itself
  (docs/results.md);
- curves: for each band of road curvature, the lateral acceleration the driver accepted there
  (the `curve_quantile` of speed^2 x curvature over their rows in the band), as a speed bound
  for each curvature in the band (plus the margin); in a band they never drove, their highest
  lateral acceleration. And in any curve of radius under 1 km, their own curve ratio times the
  target: people slow for a curve as such, not only for grip (the paper's drivers took the
  550 m arcs at 15 of 20 m/s, at 0.4 m/s^2), so the share of the target a driver keeps in
  the curves where grip did not limit them is a property of the driver, measured where they
  drove and applied to curves a take did not show. Curves ahead count from where the
  driver's own braking, planned at `plan_decel_frac` of their firm deceleration, would have
  to start.

And one bound from below, the driver's **progress pedal**: far below the target on a clear road
(nothing the driver would brake for within gentle braking distance), a driver keeps going;
per band of speed, the `progress_quantile` of their own pedal (throttle - brake, the intended
command the PB trains on) in those rows. Bands the take hardly drove, and bands where the driver
sometimes lifted off there, give no bound (0). While driving, in the same situation, the guard
gives the PB at least that pedal: a PB once gave up halfway to the target on a clear
straight, holding less throttle than its driver ever held there (docs/results.md). Beyond
the take's fastest speed, for a driver whose fastest stretch was cut short, the take shows no
pedal, only that they were still on their way: from the speeds of their last seconds of
acceleration up to `aim_margin_mps` under the level they were heading for, the bound from below
is the acceleration they still had (`aim_accel_mps2`, `progress_accel_mps2`); the guard turns it
into a pedal with the car's model. And near their level: a keyboard driver holds a saw-tooth,
letting the speed fall to the bottom of a band (`hold_low_mps`) and pressing again up to its
top, their level. Coming back up from under that band on a clear road they accelerated at
`approach_accel_mps2`; the guard carries a PB on such an approach, from `progress_gap_mps`
under the level up to the level (`approach_accel_mps2_at`), where a PB that eased off early
would level inside the last metres per second, short of where its driver let go.

The envelope also keeps the range of targets the PB was taught (`taught_target_mps`) and of
target - speed (`taught_error_mps`): while driving, the PB reads a target beyond them as the
nearest one it was taught (`pb_target_mps`). A free take at a set speed of 20 m/s teaches
nothing about a target of 30; asked anyway, such a PB once crept along a straight at 7 m/s.

Only numpy and the track: measured from arrays, so personalize, tests and scripts share it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from ndst_app.row_windows import recent_max, rows_into_run, runs_of, window_mean
from ndst_app.sim.track import Track

# Edges of the curvature bands (1/m): radius > 2 km counts as straight; 1-2 km, 500 m-1 km
# (the paper's 550 m arcs), 250-500 m, 125-250 m, 60-125 m, tighter.
CURVATURE_EDGES_PER_M: tuple[float, ...] = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016)
# Edges of the speed bands of the progress pedal (m/s): 0-5 is a launch (the launch rule's).
PROGRESS_SPEED_EDGES_MPS: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)


@dataclass(frozen=True)
class EnvelopeConfig:
    """How the envelope is measured and how much room it leaves."""

    curvature_edges_per_m: tuple[float, ...] = CURVATURE_EDGES_PER_M  # band edges, increasing
    min_seconds_per_band: float = 4.0  # a band driven for less is not measured (lateral bound)
    control_hz: float = 20.0  # rows per second of the arrays it is measured from
    speed_margin_frac: float = 0.03  # room above the driver's top and curve speeds
    # Room above the target plus the driver's overshoot: the throttle is cut 0.5 m/s past the
    # bound (drivers/neural.py), so a driver who kept to the target is kept within 1 m/s of it.
    target_margin_mps: float = 0.25
    overshoot_quantile: float = 0.99  # the driver's overshoot: this quantile of speed - target
    # Rows this soon after the target dropped say how the driver slows, not how far above a
    # target they drive: everyone is above a target that just fell from 30 to 15.
    overshoot_settle_s: float = 10.0
    ay_quantile: float = 0.99  # the driver's lateral limit: this quantile of |ay|
    min_plan_decel_mps2: float = 1.0  # slowest braking assumed when planning for a curve
    plan_decel_frac: float = 0.7  # plans with this share of the driver's firm deceleration
    min_speed_mps: float = 3.0  # rows slower than this say nothing about curve speeds
    curve_quantile: float = 0.98  # the lateral acceleration accepted in a band: this quantile
    ratio_min_curvature_per_m: float = 0.001  # the curve ratio applies to radii under 1 km
    ratio_grip_share: float = 0.8  # rows under this share of the lateral limit measure the ratio
    # The driver's curve ratio: this quantile, over the curves they took, of the median speed /
    # target in each.
    ratio_quantile: float = 0.9
    min_ratio_target_mps: float = 5.0  # rows with a lower target say nothing about the ratio
    # A curve measures the ratio only after the target has been steady this long: a target that
    # just changed leaves the car at a speed chosen for the old one.
    ratio_settle_s: float = 5.0
    ratio_min_curve_s: float = 1.0  # a curve (steady, grip not binding) must last this long
    progress_speed_edges_mps: tuple[float, ...] = PROGRESS_SPEED_EDGES_MPS  # band edges, increasing
    # Far below: this much under the lower of the driver's own level and the top speed. The
    # speed just under it (their keyboard saw-tooth, a slow last approach) is theirs to keep.
    progress_gap_mps: float = 3.0
    # Clear road: every curve bound ahead can still be met braking this gently, so the rule
    # yields well before the point where the driver, braking as they do, starts slowing.
    progress_plan_decel_mps2: float = 1.0
    progress_quantile: float = 0.1  # the driver's least pedal there: this quantile
    # The driver's own level (`own_offset_mps`) counts rows where the speed is held: |ax|
    # averaged over this centred window under `own_offset_ax_mps2` (a window long enough to
    # span a keyboard driver's pulses), so a gentle driver still accelerating toward a target
    # they never reached does not read as one who keeps under it.
    own_offset_window_s: float = 10.0
    own_offset_ax_mps2: float = 0.1
    own_offset_min_s: float = 10.0  # held on a clear road for less: not measured
    # The fastest stretch was cut short (`aimed_speed_mps`) when, at the fastest row, the
    # speed was more than this under the driver's own level at that target ...
    aim_margin_mps: float = 1.0
    aim_window_s: float = 5.0  # ... and ax averaged over this long before it was above
    # `own_offset_ax_mps2`: the driver was still accelerating, not holding a speed they chose.
    # The bottom of the driver's held band (`hold_low_mps`): this quantile of speed - target
    # over the rows `own_offset_mps` counts. A keyboard driver holds a saw-tooth: they let the
    # speed fall to here, then press again until their level.
    hold_low_quantile: float = 0.05
    # The driver's approach (`approach_accel_mps2`): below their held band, up to
    # `progress_gap_mps` under their level, on a clear road under a steady target, this
    # quantile of ax; under `own_offset_ax_mps2` it is no approach (the driver let it roll).
    approach_quantile: float = 0.5
    # An approach ends this far under the lower of the driver's level and their fastest: the
    # level is the top of the band they held, where a keyboard driver lets go. The floor so
    # acts inside the target bound's approach band (no throttle beyond the BDM's from 0.25 m/s
    # under the level), but never past a speed the driver held, 0.75 m/s short of the cut.
    approach_release_mps: float = 0.0


@dataclass(frozen=True)
class DriverEnvelope:
    """What one driver did, as the guard reads it (stored as the card's `envelope`)."""

    max_speed_mps: float  # the highest speed in the training rows
    overshoot_mps: float  # the driver's overshoot above the target (>= 0)
    ay_max_mps2: float  # the driver's lateral limit
    decel_mps2: float  # the driver's firm deceleration (90th percentile while braking)
    curve_ay_mps2: tuple[float | None, ...]  # per curvature band, speed^2 x curvature accepted;
    # None = not driven (and always for the first band, straight road: the top speed bounds it)
    curve_ratio: float | None = None  # speed / target kept in curves; None = not measured
    config: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    # (lowest, highest) target and target - speed among the PB's training rows, m/s; None: not
    # measured (a card older than the field), the PB reads the target as it is.
    taught_target_mps: tuple[float, float] | None = None
    taught_error_mps: tuple[float, float] | None = None
    # Per speed band (`progress_speed_edges_mps`, the first band below the first edge), the
    # least pedal the driver kept far below the target on a clear road; 0 = no bound there.
    # None: not measured (a card older than the field, or no track to tell clear road).
    progress_pedal: tuple[float, ...] | None = None
    # The driver's own level against the target where they held a speed on a clear road (the
    # `overshoot_quantile` of speed - target), m/s, kept only when below 0: a driver who kept
    # under the target. None: they reached it, the take did not show it, or an older card.
    own_offset_mps: float | None = None
    # The speed the driver was heading for when their fastest stretch ended, still
    # accelerating: their own level at the target there (above `max_speed_mps`). None: they
    # chose their top speed (or an older card); the top-speed bound is then their fastest.
    aimed_speed_mps: float | None = None
    # With it: their mean acceleration over `aim_window_s` before that fastest row, m/s^2.
    aim_accel_mps2: float | None = None
    # The bottom of the band they held a speed in, as speed - target (m/s, any sign), and
    # their acceleration when below it on a clear road (m/s^2, > 0): an approach, which the
    # guard carries on from below that band to their level (`approach_accel_mps2_at`). None:
    # not measured (too few rows, the driver let it roll there, or an older card).
    hold_low_mps: float | None = None
    approach_accel_mps2: float | None = None

    # -- measuring ------------------------------------------------------------------------------
    @classmethod
    def measure(
        cls,
        speed_mps: np.ndarray,
        target_mps: np.ndarray,
        ax_mps2: np.ndarray,
        ay_mps2: np.ndarray,
        curvature_per_m: np.ndarray,
        cfg: EnvelopeConfig | None = None,
        taught_target_mps: np.ndarray | None = None,
        runs: np.ndarray | None = None,
    ) -> DriverEnvelope:
        """From row-aligned arrays of the training rows (|curvature| of the road at each row;
        `taught_target_mps`: the targets the PB trains on, when they differ from the recorded
        ones, e.g. the driver's own stops at target 0; `runs`: a run number per row,
        `row_windows.runs_of_picks`, so that no time window reaches across a seam; None: one
        unbroken drive)."""
        cfg = cfg or EnvelopeConfig()
        v = np.asarray(speed_mps, float)
        runs = runs_of(runs, len(v), "runs")
        ok = np.isfinite(v)
        if not ok.any():
            raise ValueError("the driver's envelope needs at least one row with a speed")
        taught = np.asarray(target_mps if taught_target_mps is None else taught_target_mps, float)
        fed = ok & np.isfinite(taught)
        target = np.asarray(target_mps, float)
        settle = int(cfg.overshoot_settle_s * cfg.control_hz)
        # A run's first `settle` rows have no history to tell: a target may just have dropped.
        seen = rows_into_run(runs) >= settle
        settled = seen & (target >= recent_max(target, runs, settle) - 0.5)
        moving = ok & np.isfinite(target) & (target >= 1.0) & (v >= 1.0) & settled
        over = v[moving] - target[moving]
        overshoot = float(np.quantile(over, cfg.overshoot_quantile)) if over.size else 0.0
        ay = np.abs(np.asarray(ay_mps2, float))
        ay = ay[np.isfinite(ay)]
        ay_max = float(np.quantile(ay, cfg.ay_quantile)) if ay.size else 0.0
        ax = np.asarray(ax_mps2, float)
        braking = -ax[np.isfinite(ax) & (ax < -0.3)]
        decel = float(np.quantile(braking, 0.9)) if braking.size else cfg.min_plan_decel_mps2
        k = np.abs(np.asarray(curvature_per_m, float))
        band = np.digitize(k, cfg.curvature_edges_per_m)
        fast = ok & np.isfinite(k) & (v >= cfg.min_speed_mps)
        # The first band is straight road: the top-speed bound covers it.
        accepted: list[float | None] = [None]
        for b in range(1, len(cfg.curvature_edges_per_m) + 1):
            sel = fast & (band == b)
            enough = np.count_nonzero(sel) >= cfg.min_seconds_per_band * cfg.control_hz
            road_ay = v[sel] ** 2 * k[sel]
            accepted.append(float(np.quantile(road_ay, cfg.curve_quantile)) if enough else None)
        ratio = _curve_ratio(v, target, ax, k, fast & np.isfinite(k), ay_max, cfg, runs)
        return cls(
            max_speed_mps=float(np.max(v[ok])),
            overshoot_mps=max(0.0, overshoot),
            ay_max_mps2=ay_max,
            decel_mps2=decel,
            curve_ay_mps2=tuple(accepted),
            curve_ratio=ratio,
            config=cfg,
            taught_target_mps=_span(taught[fed]),
            taught_error_mps=_span(taught[fed] - v[fed]),
        )

    def with_progress(
        self,
        speed_mps: np.ndarray,
        target_mps: np.ndarray,
        pedal: np.ndarray,
        clear_mps: np.ndarray,
    ) -> DriverEnvelope:
        """This envelope with its progress pedal measured from row-aligned arrays: the
        target the PB trains on, the intended pedal (throttle - brake) and each row's
        `clear_mps` (`clear_road_mps`: the curves ahead met braking gently)."""
        cfg = self.config
        v = np.asarray(speed_mps, float)
        far = self.far_below(v, np.asarray(target_mps, float), np.asarray(clear_mps, float))
        p = np.asarray(pedal, float)
        far &= np.isfinite(p)
        band = np.digitize(v, cfg.progress_speed_edges_mps)
        need = cfg.min_seconds_per_band * cfg.control_hz
        floors = []
        for b in range(len(cfg.progress_speed_edges_mps) + 1):
            sel = far & (band == b)
            # The first band is the launch: the launch rule's, not this one's.
            if b == 0 or np.count_nonzero(sel) < need:
                floors.append(0.0)
                continue
            floors.append(max(0.0, float(np.quantile(p[sel], cfg.progress_quantile))))
        return replace(self, progress_pedal=tuple(floors))

    def with_own_offset(
        self,
        speed_mps: np.ndarray,
        target_mps: np.ndarray,
        ax_mps2: np.ndarray,
        clear_mps: np.ndarray,
        runs: np.ndarray | None = None,
    ) -> DriverEnvelope:
        """This envelope with the driver's own level measured from row-aligned arrays (the
        recorded target, the applied ax, each row's `clear_mps`; `runs` as in `measure`):
        over rows where the target had been steady for `overshoot_settle_s`, nothing ahead
        asked for less than the target and the driver held their speed."""
        cfg = self.config
        v, target = np.asarray(speed_mps, float), np.asarray(target_mps, float)
        held = _held_rows(cfg, v, target, ax_mps2, clear_mps, runs)[1]
        hz = cfg.control_hz
        if np.count_nonzero(held) < cfg.own_offset_min_s * hz:
            return replace(self, own_offset_mps=None)
        level = float(np.quantile(v[held] - target[held], cfg.overshoot_quantile))
        return replace(self, own_offset_mps=level if level < 0.0 else None)

    def with_aim(
        self,
        speed_mps: np.ndarray,
        target_mps: np.ndarray,
        ax_mps2: np.ndarray,
        runs: np.ndarray | None = None,
    ) -> DriverEnvelope:
        """This envelope with `aimed_speed_mps` measured from row-aligned arrays (the
        recorded target, the applied ax; `runs` as in `measure`); after `with_own_offset`,
        since the level they were heading for is their own."""
        cfg = self.config
        v = np.asarray(speed_mps, float)
        runs = runs_of(runs, len(v), "runs")
        target = np.asarray(target_mps, float)
        ok = np.isfinite(v) & np.isfinite(target)
        cut_short, level, accel = False, 0.0, 0.0
        if ok.any():
            top = int(np.flatnonzero(ok)[np.argmax(v[ok])])
            level = float(self.own_level_mps(target[top]))
            window = int(round(cfg.aim_window_s * cfg.control_hz))
            first = top - min(window, int(rows_into_run(runs)[top]))
            ax = np.asarray(ax_mps2, float)[first:top]
            ax = ax[np.isfinite(ax)]
            accel = float(np.mean(ax)) if ax.size else 0.0
            cut_short = accel > cfg.own_offset_ax_mps2 and v[top] < level - cfg.aim_margin_mps
        return replace(
            self,
            aimed_speed_mps=level if cut_short else None,
            aim_accel_mps2=accel if cut_short else None,
        )

    def with_approach(
        self,
        speed_mps: np.ndarray,
        target_mps: np.ndarray,
        ax_mps2: np.ndarray,
        clear_mps: np.ndarray,
        runs: np.ndarray | None = None,
    ) -> DriverEnvelope:
        """This envelope with the driver's held band and approach measured from row-aligned
        arrays (as `with_own_offset`, after it and `with_aim`: the band counts from their
        own level): `hold_low_mps` over the rows where they held a speed, and
        `approach_accel_mps2` over the rows on a clear road, under a steady target, between
        `progress_gap_mps` under their level and the bottom of that band."""
        cfg = self.config
        hz = cfg.control_hz
        v, target = np.asarray(speed_mps, float), np.asarray(target_mps, float)
        ax = np.asarray(ax_mps2, float)
        road, held = _held_rows(cfg, v, target, ax, clear_mps, runs)
        none = replace(self, hold_low_mps=None, approach_accel_mps2=None)
        if np.count_nonzero(held) < cfg.own_offset_min_s * hz:
            return none
        low = float(np.quantile(v[held] - target[held], cfg.hold_low_quantile))
        level = self.approach_level_mps(target)
        with np.errstate(invalid="ignore"):
            below = (
                road & np.isfinite(ax) & (v >= level - cfg.progress_gap_mps) & (v < target + low)
            )
        if np.count_nonzero(below) < cfg.min_seconds_per_band * hz:
            return replace(none, hold_low_mps=low)
        accel = float(np.quantile(ax[below], cfg.approach_quantile))
        if accel <= cfg.own_offset_ax_mps2:
            return replace(none, hold_low_mps=low)
        return replace(self, hold_low_mps=low, approach_accel_mps2=accel)

    # -- reading --------------------------------------------------------------------------------
    def approach_level_mps(self, target_mps: Any) -> Any:
        """Where an approach is headed: the lower of the driver's own level at the target and
        the fastest they drove or were heading for."""
        return np.minimum(
            self.own_level_mps(target_mps), max(self.max_speed_mps, self.aimed_speed_mps or 0.0)
        )

    def below_hold_band(self, speed_mps: float, target_mps: float) -> bool:
        """Under the band the driver held a speed in: where they would have pressed again."""
        return self.hold_low_mps is not None and speed_mps < target_mps + self.hold_low_mps

    def approach_done(self, speed_mps: float, target_mps: float) -> bool:
        """At (or past) where the driver's approach ends: `approach_release_mps` under the
        level it is headed for."""
        level = float(self.approach_level_mps(target_mps))
        return speed_mps >= level - self.config.approach_release_mps

    def approach_accel_mps2_at(
        self, speed_mps: float, target_mps: float, clear_mps: float
    ) -> float:
        """On an approach (the caller keeps that state: from `below_hold_band` until
        `approach_done`), from `progress_gap_mps` under the driver's level until it ends, on
        a clear road: the acceleration the driver had below their held band (0: none)."""
        if not self.approach_accel_mps2 or self.hold_low_mps is None:
            return 0.0
        cfg = self.config
        level = float(self.approach_level_mps(target_mps))
        inside = level - cfg.progress_gap_mps <= speed_mps < level - cfg.approach_release_mps
        return self.approach_accel_mps2 if inside and clear_mps >= level else 0.0

    def far_below(
        self, speed_mps: np.ndarray, target_mps: np.ndarray, clear_mps: np.ndarray
    ) -> np.ndarray:
        """Where the car is far below the lower of the driver's own level (the target, for
        one who reached it) and the top speed on a clear road (`clear_mps`: the curves-ahead
        bound at `progress_plan_decel_mps2`)."""
        allowed = np.minimum(
            self.own_level_mps(np.asarray(target_mps, float)), self.top_speed_mps()
        )
        with np.errstate(invalid="ignore"):
            return (
                np.isfinite(speed_mps)
                & (allowed >= 1.0)
                & (allowed - speed_mps >= self.config.progress_gap_mps)
                & (clear_mps >= allowed)
            )

    def clear_road_mps(
        self, track: Track, station_m: float, speed_mps: float, target_mps: float
    ) -> float:
        """The curves-ahead bound for the progress pedal: met braking at the gentlest rate."""
        return self.curves_ahead_mps(
            track, station_m, speed_mps, target_mps, self.config.progress_plan_decel_mps2
        )

    def progress_floor(self, speed_mps: float, target_mps: float, clear_mps: float) -> float:
        """The least pedal the driver kept in this state (0: none binds)."""
        if self.progress_pedal is None:
            return 0.0
        if not bool(self.far_below(np.array([speed_mps]), target_mps, clear_mps)[0]):
            return 0.0
        band = int(np.digitize(speed_mps, self.config.progress_speed_edges_mps))
        return self.progress_pedal[min(band, len(self.progress_pedal) - 1)]

    def progress_accel_mps2(self, speed_mps: float, target_mps: float, clear_mps: float) -> float:
        """From the speeds a cut-short driver accelerated through in the last `aim_window_s`
        before their fastest (their fastest less that acceleration times the window) up to
        `aim_margin_mps` under the level they were heading for at this target, on a clear
        road: the acceleration they still had when the stretch was cut (0: none applies).
        Beyond their fastest the take shows no pedal, only that they were on their way."""
        if self.aimed_speed_mps is None or not self.aim_accel_mps2:
            return 0.0
        cfg = self.config
        level = min(self.aimed_speed_mps, float(self.own_level_mps(target_mps)))
        start = self.max_speed_mps - self.aim_accel_mps2 * cfg.aim_window_s
        on_the_way = start <= speed_mps < level - cfg.aim_margin_mps
        return self.aim_accel_mps2 if on_the_way and clear_mps >= level else 0.0

    def curve_speed_mps(self, curvature_per_m: np.ndarray, target_mps: float) -> np.ndarray:
        """The speed bound of each |curvature| at this target (inf on straight road)."""
        cfg = self.config
        k = np.abs(np.asarray(curvature_per_m, float))
        band = np.digitize(k, cfg.curvature_edges_per_m)
        # A band they never drove: their highest lateral acceleration.
        fallback = max(self.ay_max_mps2, 0.5)
        accepted = np.array([fallback if a is None else a for a in self.curve_ay_mps2])
        room = 1.0 + cfg.speed_margin_frac
        out = np.sqrt(accepted[band] / np.maximum(k, 1e-9)) * room
        out[band == 0] = math.inf
        if self.curve_ratio is not None and target_mps > 0:
            ratio_bound = self.curve_ratio * target_mps * room
            curve = k >= cfg.ratio_min_curvature_per_m
            out[curve] = np.minimum(out[curve], ratio_bound)
        return out

    def pb_target_mps(self, speed_mps: float, target_mps: float) -> float:
        """The target the PB is given: within the targets, and target - speed within the
        errors, it was taught (the target itself without those ranges)."""
        target = target_mps
        if self.taught_target_mps is not None:
            target = min(max(target, self.taught_target_mps[0]), self.taught_target_mps[1])
        if self.taught_error_mps is not None:
            lo, hi = self.taught_error_mps
            target = speed_mps + min(max(target - speed_mps, lo), hi)
        return float(target)

    def top_speed_mps(self) -> float:
        """The top-speed bound: the driver's fastest, or the speed they were heading for."""
        top = max(self.max_speed_mps, self.aimed_speed_mps or 0.0)
        return top * (1.0 + self.config.speed_margin_frac)

    def own_level_mps(self, target_mps: Any) -> Any:
        """The speed the driver would hold under this target: the target, or less for a
        driver who kept under it."""
        return target_mps + min(0.0, self.own_offset_mps or 0.0)

    def target_speed_mps(self, target_mps: float) -> float:
        """The bound the target sets: the driver's overshoot above it, or their own level
        under it, plus the margin."""
        if self.own_offset_mps is not None and self.own_offset_mps < 0.0:
            return target_mps + self.own_offset_mps + self.config.target_margin_mps
        return target_mps + self.overshoot_mps + self.config.target_margin_mps

    def curves_ahead_mps(
        self,
        track: Track,
        station_m: float,
        speed_mps: float,
        target_mps: float,
        decel_mps2: float | None = None,
    ) -> float:
        """The highest speed here from which the driver's own braking (or `decel_mps2`) meets
        every curve bound ahead (inf when none binds)."""
        cfg = self.config
        decel = max(cfg.min_plan_decel_mps2, cfg.plan_decel_frac * self.decel_mps2)
        if decel_mps2 is not None:
            decel = decel_mps2
        horizon = min(speed_mps**2 / (2.0 * decel) + 30.0, 600.0)
        ds = np.arange(0.0, horizon + 5.0, 5.0)
        k = np.abs(track.curvature_at(station_m + ds))
        if not track.closed:
            k = np.where(station_m + ds > track.length_m, 0.0, k)
        bound = self.curve_speed_mps(k, target_mps)
        return float(np.min(np.sqrt(bound**2 + 2.0 * decel * ds)))

    # -- the card -------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["curve_ay_mps2"] = list(self.curve_ay_mps2)
        for name in ("taught_target_mps", "taught_error_mps", "progress_pedal"):
            d[name] = None if d[name] is None else list(d[name])
        for name in ("curvature_edges_per_m", "progress_speed_edges_mps"):
            d["config"][name] = list(getattr(self.config, name))
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DriverEnvelope:
        """From a card; ValueError naming the field for anything malformed."""
        if not isinstance(d, dict):
            raise ValueError("envelope must be an object")
        raw_cfg = d.get("config", {})
        if not isinstance(raw_cfg, dict):
            raise ValueError("envelope.config must be an object")
        known = {f for f in EnvelopeConfig.__dataclass_fields__}
        cfg_kw = {k: v for k, v in raw_cfg.items() if k in known}
        for name in ("curvature_edges_per_m", "progress_speed_edges_mps"):
            if name in cfg_kw:
                cfg_kw[name] = tuple(_numbers(cfg_kw[name], name))
        cfg = EnvelopeConfig(**cfg_kw)
        bands = d.get("curve_ay_mps2")
        if not isinstance(bands, list) or len(bands) != len(cfg.curvature_edges_per_m) + 1:
            raise ValueError("envelope.curve_ay_mps2 must list one value per curvature band")
        curve = tuple(None if a is None else _number(a, "curve_ay_mps2") for a in bands)
        return cls(
            max_speed_mps=_number(d.get("max_speed_mps"), "max_speed_mps"),
            overshoot_mps=_number(d.get("overshoot_mps"), "overshoot_mps"),
            ay_max_mps2=_number(d.get("ay_max_mps2"), "ay_max_mps2"),
            decel_mps2=_number(d.get("decel_mps2"), "decel_mps2"),
            curve_ay_mps2=curve,
            curve_ratio=_optional(d, "curve_ratio"),
            config=cfg,
            taught_target_mps=_pair(d.get("taught_target_mps"), "taught_target_mps"),
            taught_error_mps=_pair(d.get("taught_error_mps"), "taught_error_mps"),
            progress_pedal=_progress(d.get("progress_pedal"), cfg),
            own_offset_mps=_offset(d.get("own_offset_mps")),
            aimed_speed_mps=_optional(d, "aimed_speed_mps"),
            aim_accel_mps2=_optional(d, "aim_accel_mps2"),
            hold_low_mps=_finite(d, "hold_low_mps"),
            approach_accel_mps2=_optional(d, "approach_accel_mps2"),
        )

    def limits_text(self) -> str:
        """What the guard holds this PB to, in the person's terms (the app's Done message)."""
        over = self.target_speed_mps(0.0)
        if over < 0.0 and self.own_offset_mps is not None:
            to_target = (
                f"at least {-over:.2f} m/s under a target (you held your speed "
                f"{-self.own_offset_mps:.2f} m/s under it)"
            )
        else:
            to_target = f"at most {over:.2f} m/s above a target"
        margin = f"+{self.config.speed_margin_frac:.0%}"
        if self.aimed_speed_mps is not None:
            why = (
                f"the speed you were still accelerating toward when your fastest stretch "
                f"ended, {self.aimed_speed_mps:.1f} m/s, {margin}; your fastest was "
                f"{self.max_speed_mps:.1f} m/s"
            )
        else:
            why = f"your fastest in the take, {self.max_speed_mps:.1f} m/s, {margin}"
        text = f"It drives at most {self.top_speed_mps():.1f} m/s ({why}) and " + to_target
        if self.aimed_speed_mps is not None and self.aim_accel_mps2:
            text += (
                f"; on a clear road it goes on accelerating at least at the "
                f"{self.aim_accel_mps2:.2f} m/s^2 you still had, up to "
                f"{self.config.aim_margin_mps:g} m/s under that speed"
            )
        if self.approach_accel_mps2 and self.hold_low_mps is not None:
            text += (
                f"; when its speed falls under the band you held yours in, it presses again "
                f"at least at the {self.approach_accel_mps2:.2f} m/s^2 you had there, up to "
                + (
                    f"{self.config.approach_release_mps:g} m/s under your level"
                    if self.config.approach_release_mps
                    else "your level"
                )
            )
        if self.curve_ratio is not None:
            text += f"; in curves at most {self.curve_ratio:.0%} of the target, as you drove"
        if self.progress_pedal is not None and any(self.progress_pedal):
            text += "; far below the target on a clear road it keeps at least the throttle you kept"
        return text + "."

    def describe(self) -> str:
        """One line for logs and the app."""
        curves = ", ".join("-" if a is None else f"{a:.2f}" for a in self.curve_ay_mps2)
        return (
            f"top speed {self.max_speed_mps:.1f} m/s"
            + (
                f" (heading for {self.aimed_speed_mps:.1f} m/s)"
                if self.aimed_speed_mps is not None
                else ""
            )
            + f", {self.overshoot_mps:.1f} m/s over the target at most, "
            + (
                f"own level {self.own_offset_mps:+.1f} m/s against the target, "
                if self.own_offset_mps is not None
                else ""
            )
            + (
                f"approach {self.approach_accel_mps2:.2f} m/s^2 from under "
                f"{self.hold_low_mps:+.1f} m/s against the target, "
                if self.approach_accel_mps2 and self.hold_low_mps is not None
                else ""
            )
            + f"lateral {self.ay_max_mps2:.2f} m/s^2, accepted in curves by "
            f"band [{curves}] m/s^2, "
            + (
                f"{self.curve_ratio:.0%} of the target in curves"
                if self.curve_ratio is not None
                else "curve ratio not measured"
            )
            + (
                ", least pedal far below the target by speed band ["
                + ", ".join(f"{p:.2f}" if p else "-" for p in self.progress_pedal)
                + "]"
                if self.progress_pedal is not None
                else ""
            )
        )


def _curve_ratio(
    v: np.ndarray,
    target: np.ndarray,
    ax: np.ndarray,
    k: np.ndarray,
    usable: np.ndarray,
    ay_max: float,
    cfg: EnvelopeConfig,
    runs: np.ndarray,
) -> float | None:
    """The share of the target the driver keeps in curves where grip did not limit them.

    Only rows whose target has been steady for `ratio_settle_s` count: a guided take changes
    its target where a curve begins, and a curve entered at the speed chosen for the old
    target says nothing about the new one (counted, it made the ratio read about 1 for drivers
    who slow well below the target; docs/personalization.md). Per curve its median, so
    that a keyboard driver's saw-tooth speed counts at its middle, not its peaks or dips; a
    curve whose slowest point is its last row, the car still braking, ended before the driver
    reached their speed for it and is left out.
    """
    hz = cfg.control_hz
    window = int(round(cfg.ratio_settle_s * hz))
    steady = _steady(target, runs, window)
    free = (
        usable
        & np.isfinite(target)
        & (k >= cfg.ratio_min_curvature_per_m)
        & (target >= cfg.min_ratio_target_mps)
        & steady
        & (v * v * k < cfg.ratio_grip_share * max(ay_max, 0.5))
    )
    rows = np.flatnonzero(free)
    if rows.size < cfg.min_seconds_per_band * hz:
        return None
    # A curve ends where its rows stop, or where its run does (a seam between two drives).
    cuts = np.flatnonzero((np.diff(rows) > 1) | (np.diff(runs[rows]) != 0)) + 1
    per_curve = []
    for run in np.split(rows, cuts):
        if run.size < cfg.ratio_min_curve_s * hz:
            continue
        ratio = v[run] / target[run]
        last = run[-1]
        still_braking = ratio[-1] <= ratio.min() and np.isfinite(ax[last]) and ax[last] < -0.3
        if not still_braking:
            per_curve.append(float(np.median(ratio)))
    if not per_curve:
        return None
    return float(np.quantile(per_curve, cfg.ratio_quantile))


def _held_rows(
    cfg: EnvelopeConfig,
    speed_mps: np.ndarray,
    target_mps: np.ndarray,
    ax_mps2: np.ndarray,
    clear_mps: np.ndarray,
    runs: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The rows on a clear road (nothing ahead asks for less than the target) under a target
    steady for `overshoot_settle_s`, and among them those where the driver held their speed
    (|ax| averaged over `own_offset_window_s` within `own_offset_ax_mps2`)."""
    hz = cfg.control_hz
    v, target = speed_mps, target_mps
    runs = runs_of(runs, len(v), "runs")
    steady = _steady(target, runs, int(round(cfg.overshoot_settle_s * hz)))
    ax = np.asarray(ax_mps2, float)
    mean_ax = window_mean(ax, runs, int(round(cfg.own_offset_window_s * hz)) // 2)
    with np.errstate(invalid="ignore"):
        road = (
            np.isfinite(v)
            & (v >= 1.0)
            & (target >= cfg.min_ratio_target_mps)
            & steady
            & (np.asarray(clear_mps, float) >= target)
        )
        held = road & (np.abs(mean_ax) <= cfg.own_offset_ax_mps2)
    return road, held


def _steady(target: np.ndarray, runs: np.ndarray, window: int) -> np.ndarray:
    """Rows whose target has stayed within 0.5 m/s over themselves and the `window` rows
    before them in their run; a run's first `window` rows cannot tell, so they are not."""
    span = recent_max(target, runs, window) + recent_max(-target, runs, window)
    return (rows_into_run(runs) >= window) & (span <= 0.5)


def _offset(v: Any) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v >= 0:
        raise ValueError(f"envelope.own_offset_mps must be a finite number < 0 or null, got {v!r}")
    return float(v)


def _optional(d: dict[str, Any], name: str) -> float | None:
    return None if d.get(name) is None else _number(d.get(name), name)


def _finite(d: dict[str, Any], name: str) -> float | None:
    v = d.get(name)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"envelope.{name} must be a finite number or null, got {v!r}")
    return float(v)


def _number(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise ValueError(f"envelope.{name} must be a finite number >= 0, got {v!r}")
    return float(v)


def _span(x: np.ndarray) -> tuple[float, float] | None:
    return (float(np.min(x)), float(np.max(x))) if x.size else None


def _pair(v: Any, name: str) -> tuple[float, float] | None:
    if v is None:
        return None
    ok = isinstance(v, list) and len(v) == 2
    ok = ok and all(not isinstance(x, bool) and isinstance(x, int | float) for x in v)
    if not ok or not all(math.isfinite(x) for x in v) or v[0] > v[1]:
        raise ValueError(f"envelope.{name} must be [lowest, highest] finite numbers, got {v!r}")
    return float(v[0]), float(v[1])


def _numbers(v: Any, name: str) -> list[float]:
    if not isinstance(v, list) or not v:
        raise ValueError(f"envelope.config.{name} must be a list of numbers")
    out = [_number(x, f"config.{name}") for x in v]
    if any(b <= a for a, b in zip(out, out[1:], strict=False)):
        raise ValueError(f"envelope.config.{name} must be increasing")
    return out


def _progress(v: Any, cfg: EnvelopeConfig) -> tuple[float, ...] | None:
    if v is None:
        return None
    bands = len(cfg.progress_speed_edges_mps) + 1
    if not isinstance(v, list) or len(v) != bands:
        raise ValueError(f"envelope.progress_pedal must list one value per speed band ({bands})")
    out = tuple(_number(x, "progress_pedal") for x in v)
    if any(x > 1.0 for x in out):
        raise ValueError(f"envelope.progress_pedal must be pedals in [0, 1], got {v!r}")
    return out
