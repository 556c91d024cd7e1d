"""Which of two drives is closer to the person's own: per measure, and honestly overall.

A drive that left the road or did not reach the end cannot be the closer one, whatever its
numbers: its metrics describe a drive the person never made. Between two clean drives each
style measure is judged on its own; a difference of relative errors below `noise` is called
a tie, since two drives of one policy differ by about that much (seeds, start, load). The
overall verdict goes to the drive that is closer on more measures with its mean relative
error lower by more than `noise`; otherwise there is no clear difference.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ndst_app.analysis.metrics import STYLE_KEYS

NOISE_REL = 0.05  # relative-error differences below this are ties


@dataclass(frozen=True)
class DriveOutcome:
    """How one drive ended."""

    label: str  # "A (baseline)", "B (personalized)"
    off_road_events: int  # times it left the road
    completed: bool  # reached the end of the A/B distance
    distance_m: float  # how far it got


@dataclass(frozen=True)
class Verdict:
    """The A/B comparison's conclusion."""

    closer: str | None  # the closer drive's label, None when neither is
    reason: str  # one sentence a person reads
    per_measure: dict[str, str] = field(default_factory=dict)  # key -> label, "tie" or "-"


def failed(o: DriveOutcome) -> str:
    """Why a drive cannot count ("" when it can)."""
    if o.off_road_events:
        return f"{o.label} left the road"
    if not o.completed:
        return f"{o.label} did not finish ({o.distance_m:.0f} m)"
    return ""


def ab_verdict(
    a: DriveOutcome,
    b: DriveOutcome,
    fid_a: Mapping[str, Any],
    fid_b: Mapping[str, Any],
    noise: float = NOISE_REL,
) -> Verdict:
    """Per style measure and overall, which of A and B is closer to the person's drive."""
    per: dict[str, str] = {}
    wins = {a.label: 0, b.label: 0}
    for key in STYLE_KEYS:
        ea, eb = fid_a.get(key), fid_b.get(key)
        if ea is None or eb is None:
            per[key] = "-"
        elif abs(ea - eb) < noise:
            per[key] = "tie"
        else:
            winner = a.label if ea < eb else b.label
            per[key] = winner
            wins[winner] += 1
    why_a, why_b = failed(a), failed(b)
    if why_a and why_b:
        return Verdict(None, f"Neither: {why_a}, and {why_b}.", per)
    if why_a or why_b:
        ok, why = (b, why_a) if why_a else (a, why_b)
        return Verdict(ok.label, f"{why}: only {ok.label} drove the whole way on the road.", per)
    ma, mb = fid_a.get("mean_rel_error"), fid_b.get("mean_rel_error")
    if ma is None or mb is None:
        return Verdict(None, "Not enough measures to say which is closer.", per)
    if abs(ma - mb) < noise or wins[a.label] == wins[b.label]:
        return Verdict(
            None,
            f"No clear difference: mean relative error {ma:.0%} against {mb:.0%}, within "
            f"noise or split across the measures ({wins[a.label]} to {wins[b.label]}).",
            per,
        )
    better, worse = (a, b) if ma < mb else (b, a)
    if wins[better.label] < wins[worse.label]:
        return Verdict(
            None,
            f"No clear difference: {better.label} has the lower mean relative error, "
            f"{worse.label} is closer on more measures.",
            per,
        )
    lo, hi = min(ma, mb), max(ma, mb)
    return Verdict(
        better.label,
        f"closer on {wins[better.label]} of {len(STYLE_KEYS)} measures, mean relative error "
        f"{lo:.0%} against {hi:.0%}.",
        per,
    )
