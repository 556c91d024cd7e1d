"""A guided take: a target-speed programme laid over the track, for a person to follow.

A free take rarely holds what a Personalized Block needs (launches from standstill, the top
speed band, stops, slowing at many speeds, curves approached at several speeds). The
programme asks for each of them where the track allows it: fast stretches begin at the curve
before a straight long enough to get above 28 m/s, stops fall on straights with room to brake
and launch, and the other straights get zones at varied speeds.

The plan is a list of legs along progress (metres driven since the reset), one or more per
straight, most starting where the curve before their straight starts, so that a leg's target
is also the speed that curve is taken at (a stop straight's curve gets a target of its own,
or the slow approach). A stop is the one leg that ends on an event:
target 0 until the car has stood still for `stop_hold_s`, then a short crawl, then the leg's
onward speed. Everything is drawn from a seeded generator while planning, so a seed and a
track give the same programme whatever the car does.

Reachability uses a point-mass reference driver (sim/guided_reference.py), not the car a
person drives: it only decides where the programme asks for speed, and what the `notes` warn
about.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from ndst_app.sim.guided_reference import (
    BRISK,
    GENTLE,
    TOP_BAND_MPS,
    ReferenceDriver,
    Straight,
    straights_of,
)
from ndst_app.sim.track import Track

__all__ = ["GuidedTake", "Leg", "straights_of"]


@dataclass(frozen=True)
class Leg:
    """From `start_m` of progress on, the target is `target_mps` (a stop: see below)."""

    start_m: float  # progress where the leg begins
    target_mps: float  # its target; 0 for a stop
    kind: str = "zone"  # "fast", "zone", "curve" (before a stop straight), "approach", "stop"
    launch_mps: float = 0.0  # a stop: the crawl target once the car has stood still long enough
    launch_m: float = 0.0  # a stop: how far the crawl lasts
    after_mps: float = 0.0  # a stop: the target after the crawl, until the next leg


@dataclass
class GuidedTake:
    """The guided take's programme on one track; a TargetProfile (ndst_app.sim.targets)."""

    track: Track  # whose geometry the programme follows
    seed: int = 0  # the same seed and track give the same programme
    start_station_m: float = 0.0  # where progress 0 lies (the car's reset station)
    fast_min_mps: float = 30.0  # lowest target of a fast stretch
    # Above 30 on purpose: a curve caps the speed at 0.75 x target, and far below its target a
    # driver's acceleration depends on its speed only, so a higher target shows more of it.
    fast_max_mps: float = 34.0  # highest target of a fast stretch
    fast_share: float = 0.34  # at most this fraction of the straights are fast
    fast_peak_mps: float = 29.0  # a straight is fast only if a brisk driver gets this fast
    top_hold_min_s: float = 10.0  # a note says so when the top band cannot be held this long
    curve_ratio: float = 0.75  # drivers take a curve at up to this fraction of the target
    ease_min_mps: float = 28.6  # lowest target a fast stretch eases off to before its end
    ease_max_mps: float = 29.6  # highest one: slowing a little above 28 m/s is braking there
    # Fast straights alternate hold and fast passes, lap by lap; 1: the first is a fast pass,
    # so a take that starts on its longest straight shows the launch all the way up.
    hold_parity: int = 0
    ease_fraction: float = 0.55  # a fast straight eases off after this fraction of its length
    # The same on the straight the car starts on (0.85 with hold_parity 1: a gentle driver's
    # launch all the way up on personal-train; measured, not the default: docs/results.md).
    launch_ease_fraction: float = 0.55
    zone_min_mps: float = 12.0  # lowest zone target
    zone_max_mps: float = 25.0  # highest zone target
    zone_bands: int = 4  # zone targets are drawn from this many slices in turn
    split_min_m: float = 260.0  # a zone straight at least this long gets two speeds
    part_max_m: float = 600.0  # a straight that is not fast is planned in parts this long
    approach_min_mps: float = 12.0  # slowest approach to a stop
    approach_max_mps: float = 16.0  # fastest approach to a stop
    stop_min_straight_m: float = 180.0  # shortest straight a stop is placed on
    stop_offset_m: float = 40.0  # a stop's target 0 begins this far into its straight
    # Targets of a curve before a stop straight, the two ranges in turn: taken at 0.75 of
    # them (15-20 m/s, the band below 22), or at the grip limit or 22-25 m/s.
    curve_targets_mps: tuple[tuple[float, float], ...] = ((20.5, 26.5), (29.5, 33.0))
    stop_hold_s: float = 3.0  # standstill time before the launch
    crawl_min_mps: float = 5.5  # slowest crawl after a launch
    crawl_max_mps: float = 7.5  # fastest crawl after a launch: cruising below 8 m/s
    crawl_m: float = 180.0  # how far the crawl lasts (every other launch has none)
    stop_preview_m: float = 30.0  # the plot shows a stop ahead as this much of target 0
    stop_every: int = 2  # of the straight parts that are not fast, every Nth one is a stop
    plan_ahead_m: float = 20000.0  # the plan is extended this far ahead of the car
    notes: list[str] = field(default_factory=list, init=False)  # what the track cannot give

    def __post_init__(self) -> None:
        self._straights = straights_of(self.track)
        self._fast = self._fast_straights()
        self.notes = self._judge()
        self.reset()

    # -- planning -----------------------------------------------------------------------
    @property
    def spec(self) -> str:
        """The `--target-profile` that gives this programme."""
        return f"guided:{self.seed}"

    def _curve_mps(self, ref: ReferenceDriver, curvature_1pm: float, none_mps: float) -> float:
        """`ref`'s speed through a curve of this curvature; `none_mps` where there is none."""
        return ref.curve_mps(curvature_1pm, self.fast_max_mps) if curvature_1pm else none_mps

    def _peak(self, ref: ReferenceDriver, s: Straight) -> float:
        v0 = self._curve_mps(ref, s.curvature_before_1pm, 0)
        v_end = self._curve_mps(ref, s.curvature_after_1pm, 60)
        return ref.peak_mps(v0, s.length_m, v_end, self.fast_max_mps)

    def _top_hold_s(self, ref: ReferenceDriver, s: Straight) -> float:
        """How long a straight lets the driver hold the top band's edge (+1 m/s), entered at
        its curve speed and leaving at the next curve's."""
        v0 = self._curve_mps(ref, s.curvature_before_1pm, 0)
        v_end = self._curve_mps(ref, s.curvature_after_1pm, 0)
        top = TOP_BAND_MPS + 1.0
        v = np.arange(min(v0, top), top, 0.05)
        accel_m = float(np.sum(v / ref.accel(v)) * 0.05)
        brake_m = max(top**2 - v_end**2, 0.0) / (2 * ref.decel_mps2)
        return float(max(s.length_m - accel_m - brake_m, 0.0) / top)

    def _fast_straights(self) -> set[int]:
        """The straights for fast stretches: where the gentle, then the brisk driver gets
        furthest into the top band, at most `fast_share` of them, only those where the brisk
        one gets to `fast_peak_mps` (the best one at least), so that the others are left for
        stops and zones."""
        if not self._straights:
            return set()
        rank = sorted(
            range(len(self._straights)),
            key=lambda i: (
                -round(self._peak(GENTLE, self._straights[i]), 1),
                -round(self._peak(BRISK, self._straights[i]), 1),
                -self._straights[i].length_m,
            ),
        )
        n = max(1, round(self.fast_share * len(rank)))
        reach = [i for i in rank[:n] if self._peak(BRISK, self._straights[i]) >= self.fast_peak_mps]
        return set(reach or rank[:1])

    def _judge(self) -> list[str]:
        if not self._straights:
            return [f"track {self.track.name!r} has no straight: no fast stretch, no stop"]
        notes = []
        best = {
            ref.name: max(self._peak(ref, self._straights[i]) for i in self._fast)
            for ref in (BRISK, GENTLE)
        }
        longest = max(s.length_m for s in self._straights)
        for ref in (BRISK, GENTLE):
            if best[ref.name] < TOP_BAND_MPS:
                notes.append(
                    f"track {self.track.name!r}: a {ref.name} driver reaches about "
                    f"{best[ref.name]:.0f} m/s on its straights (the longest {longest:.0f} m), "
                    f"never {TOP_BAND_MPS:g} m/s: record on personal-train (a 2.4 km "
                    "straight from the start) or ndst-train (2 km straights)"
                )
        hold_s = max(self._top_hold_s(BRISK, self._straights[i]) for i in self._fast)
        if best["brisk"] >= TOP_BAND_MPS and hold_s < self.top_hold_min_s:
            notes.append(
                f"track {self.track.name!r}: even a brisk driver holds a speed above "
                f"{TOP_BAND_MPS:g} m/s for only about {hold_s:.0f} s a lap here, so the top "
                "band's cruising and braking fill slowly: personal-train or ndst-train "
                "(2 km straights) fill them in one take"
            )
        if not any(s.length_m >= self.stop_min_straight_m for s in self._straights):
            notes.append(
                f"track {self.track.name!r}: no straight of {self.stop_min_straight_m:g} m "
                "for a stop: the programme stops on the longest one"
            )
        return notes

    def _plan_lap(self, lap: int) -> None:
        """Append the legs of one more lap (or of the whole open track)."""
        rng, L = self._rng, self.track.length_m
        base = lap * L - self.start_station_m
        stop_ok = [s.length_m >= self.stop_min_straight_m for s in self._straights]
        if not any(stop_ok):
            longest = max(range(len(self._straights)), key=lambda i: self._straights[i].length_m)
            stop_ok[longest] = True
        for i, s in enumerate(self._straights):
            c0, s0 = base + s.curve_start_m, base + s.start_m
            end = s0 + s.length_m
            if end <= 0:
                continue  # behind the car's start
            if i in self._fast:
                fast = self._fast_speed(lap, i)
                ease = float(rng.uniform(self.ease_min_mps, self.ease_max_mps))
                hold = (lap + i) % 2 == self.hold_parity
                if not hold or c0 < s0 and s0 > 0:
                    self._legs.append(Leg(max(c0, 0.0), fast, "fast"))
                if hold:
                    # A hold pass: the straight at just above 28 m/s, which a brisk driver
                    # reaches soon and cruises at, and a gentle one approaches all the way.
                    self._legs.append(Leg(max(s0, 0.0), ease, "fast"))
                else:
                    # A fast pass, easing off late: slowing a little above 28 m/s. From a
                    # standing start later still: a gentle driver needs most of the straight
                    # to get near their top speed, which is what a PB cannot guess.
                    frac = self.launch_ease_fraction if s0 <= 0.0 < end else self.ease_fraction
                    self._legs.append(Leg(s0 + frac * s.length_m, ease, "fast"))
                continue
            # A long straight is planned in parts, so that a lap of long straights still has
            # stops and zones every few hundred metres.
            k = max(1, math.ceil(s.length_m / self.part_max_m))
            part = s.length_m / k
            for j in range(k):
                p0 = s0 + j * part
                last = j == k - 1
                self._plan_part(lap, i, c0 if j == 0 else p0, p0, part, stop_ok[i], last)
        self._legs.sort(key=lambda g: g.start_m)
        self._starts = [g.start_m for g in self._legs]
        self._laps_planned = lap + 1

    def _plan_part(
        self, lap: int, i: int, c0: float, s0: float, length_m: float, stop_ok: bool, last: bool
    ) -> None:
        """The legs of a part of a straight that is not fast: a stop or one or two zones."""
        rng, n = self._rng, len(self._straights)
        if s0 + length_m <= 0:
            return  # behind the car's start
        nxt = (lap + (i + 1) // n, (i + 1) % n)
        before_fast = last and (self.track.closed or i + 1 < n) and nxt[1] in self._fast
        self._since_stop += 1
        # Not where the car starts: it stands there already, and would stop at once. Not
        # right before a fast straight: the curve between is taken at the fast target (a
        # long cruise at 0.75 of it), which a stop would spoil.
        room = s0 + self.stop_offset_m > 0 and length_m >= self.stop_min_straight_m
        if stop_ok and room and not before_fast and self._since_stop >= self.stop_every:
            self._since_stop = 0
            approach = float(rng.uniform(self.approach_min_mps, self.approach_max_mps))
            if self._stops_planned % 2 and c0 < s0:
                # Every other stop is approached through the curve before: a slow curve.
                self._legs.append(Leg(max(c0, 0.0), approach, "approach"))
            else:
                # The others from the straight on, the curve before at a speed of its own:
                # curves taken at several speeds, some at their grip limit.
                if c0 < s0:
                    self._legs.append(Leg(max(c0, 0.0), self._curve_speed(), "curve"))
                self._legs.append(Leg(max(s0, 0.0), approach, "approach"))
            self._stops_planned += 1
            # Every other launch goes straight to a real target: a PB learns launching from
            # standstill to 12-25 m/s there (the autopilot starts that way), and crawling
            # below 8 m/s from the others.
            crawl = self._stops_planned % 2 == 0
            crawl_mps = float(rng.uniform(self.crawl_min_mps, self.crawl_max_mps))
            self._legs.append(
                Leg(
                    max(s0 + self.stop_offset_m, 0.0),
                    0.0,
                    "stop",
                    crawl_mps,
                    self.crawl_m if crawl else 0.0,
                    float(rng.uniform(self.zone_min_mps, self.zone_max_mps)),
                )
            )
            return
        if before_fast:
            # The curve before the fast straight caps the speed at curve_ratio x the fast
            # target: arriving at that speed, the car holds it through the whole curve.
            hold = self.curve_ratio * self._fast_speed(*nxt)
            v = min(max(hold, self.zone_min_mps), self.zone_max_mps)
            self._legs.append(Leg(max(c0, 0.0), v, "zone"))
            return
        self._legs.append(Leg(max(c0, 0.0), self._zone_speed(), "zone"))
        if length_m >= self.split_min_m:
            self._legs.append(Leg(s0 + 0.5 * length_m, self._zone_speed(), "zone"))

    def _curve_speed(self) -> float:
        """A curve's own target, from the ranges of `curve_targets_mps` in turn."""
        lo, hi = self.curve_targets_mps[self._curves_planned % len(self.curve_targets_mps)]
        self._curves_planned += 1
        return float(self._rng.uniform(lo, hi))

    def _fast_speed(self, lap: int, i: int) -> float:
        """The fast target of straight i in a lap, drawn when first asked for."""
        key = (lap, i)
        if key not in self._fast_drawn:
            self._fast_drawn[key] = float(self._rng.uniform(self.fast_min_mps, self.fast_max_mps))
        return self._fast_drawn[key]

    def _zone_speed(self) -> float:
        """A zone target from the next of `zone_bands` slices of the zone range, in a shuffled
        order: over a few zones every part of the range comes up, not just its middle."""
        if not self._zone_order:
            self._zone_order = list(self._rng.permutation(self.zone_bands))
        k = self._zone_order.pop()
        width = (self.zone_max_mps - self.zone_min_mps) / self.zone_bands
        lo = self.zone_min_mps + k * width
        return float(self._rng.uniform(lo, lo + width))

    def _extend(self, progress_m: float) -> None:
        if not self._straights:
            return
        open_done = not self.track.closed and self._laps_planned >= 1
        while not open_done and (
            not self._legs or self._legs[-1].start_m < progress_m + self.plan_ahead_m
        ):
            self._plan_lap(self._laps_planned)
            open_done = not self.track.closed

    # -- the TargetProfile protocol -----------------------------------------------------
    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._legs: list[Leg] = []
        self._starts: list[float] = []
        self._laps_planned = 0
        self._zone_order: list[int] = []
        self._stops_planned = 0
        self._curves_planned = 0
        self._fast_drawn: dict[tuple[int, int], float] = {}
        self._since_stop = self.stop_every - 1  # the first straight that may stop, does
        self._done_stops: set[int] = set()
        self._stopping: int | None = None  # the stop leg in force
        self._still_since_s: float | None = None
        self._crawl_until_m = -math.inf
        self._crawl_mps = 0.0
        self._extend(0.0)

    def _leg_index(self, progress_m: float) -> int:
        return bisect.bisect_right(self._starts, progress_m) - 1

    def target(self, progress_m: float, station_m: float, t_s: float, speed_mps: float) -> float:
        self._extend(progress_m)
        i = self._leg_index(progress_m)
        if i < 0:
            return self._legs[0].target_mps if self._legs else 0.0
        leg = self._legs[i]
        if leg.kind == "stop" and i not in self._done_stops and self._stopping is None:
            self._stopping, self._still_since_s = i, None
        if self._stopping is not None:
            if speed_mps >= 0.1:
                self._still_since_s = None
            elif self._still_since_s is None:
                self._still_since_s = t_s
            elif t_s - self._still_since_s >= self.stop_hold_s:
                stop = self._legs[self._stopping]
                self._done_stops.add(self._stopping)
                self._stopping = None
                self._crawl_until_m, self._crawl_mps = progress_m + stop.launch_m, stop.launch_mps
                return self._effective(i, progress_m)
            return 0.0
        return self._effective(i, progress_m)

    def _effective(self, i: int, progress_m: float) -> float:
        """The target at progress in leg i with no stop in force."""
        if progress_m < self._crawl_until_m:
            return self._crawl_mps
        return self._planned(i)

    # -- guidance for the HUD and the plot ----------------------------------------------
    @property
    def stopping(self) -> bool:
        """A stop is in force: the target is 0 until the car has stood still long enough."""
        return self._stopping is not None

    def upcoming(self, progress_m: float) -> tuple[float, float] | None:
        """The next change of target (its value, metres ahead), or None when none is planned.

        During a stop it is the launch, 0 m ahead (it comes after the hold, not a distance).
        """
        self._extend(progress_m)
        if self._stopping is not None:
            stop = self._legs[self._stopping]
            return (stop.launch_mps if stop.launch_m > 0 else stop.after_mps), 0.0
        i = self._leg_index(progress_m)
        if i < 0:
            return (
                (self._legs[0].target_mps, self._legs[0].start_m - progress_m)
                if self._legs
                else None
            )
        now = self._effective(i, progress_m)
        events: list[tuple[float, float]] = []
        if progress_m < self._crawl_until_m:
            # Legs beginning during the crawl only show once it ends.
            end = self._crawl_until_m
            j = self._leg_index(end)
            events.append((end, self._planned(j)))
            i = j
        events += [(g.start_m, self._planned(j)) for j, g in enumerate(self._legs) if j > i]
        for at_m, value in events:
            if value != now:
                return float(value), float(at_m - progress_m)
        return None

    def _planned(self, j: int) -> float:
        """Leg j's target as it begins: 0 for a stop still to come."""
        leg = self._legs[j]
        if leg.kind != "stop":
            return leg.target_mps
        return leg.after_mps if j in self._done_stops else 0.0

    def ahead(
        self, progress_m: float, distance_m: float, step_m: float = 5.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Targets over the next `distance_m` (offsets from progress, targets), as planned.

        A stop ahead reads 0 for `stop_preview_m` from where it begins, then its crawl and
        onward speed, as if the car stopped there; the current state (a stop in force, a
        crawl) is taken as it is.
        """
        self._extend(progress_m + distance_m)
        d = np.arange(0.0, distance_m + step_m / 2, step_m)
        p = progress_m + d
        idx = np.searchsorted(np.asarray(self._starts), p, side="right") - 1
        out = np.empty(len(d))
        for n, (pn, i) in enumerate(zip(p.tolist(), idx.tolist(), strict=True)):
            if i < 0:
                out[n] = self._legs[0].target_mps if self._legs else 0.0
                continue
            leg = self._legs[i]
            if self._stopping is not None and i <= self._stopping:
                out[n] = 0.0
            elif leg.kind == "stop" and i not in self._done_stops:
                u = pn - leg.start_m - self.stop_preview_m
                out[n] = 0.0 if u < 0 else leg.launch_mps if u < leg.launch_m else leg.after_mps
            elif pn < self._crawl_until_m:
                out[n] = self._crawl_mps
            else:
                out[n] = leg.after_mps if leg.kind == "stop" else leg.target_mps
        if self._stopping is not None:
            # Stood still: the whole preview waits for the launch.
            out[:] = np.where(idx <= self._stopping, 0.0, out)
        return d, out

    def legs(self, until_m: float) -> list[Leg]:
        """The planned legs that begin before `until_m` of progress."""
        self._extend(until_m)
        return [g for g in self._legs if g.start_m < until_m]
