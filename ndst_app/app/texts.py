"""What the panels say: the HUD, the session and model lists, coverage, the style table.

Pure functions from values to HTML or Markdown, so the wording is tested without a browser.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ndst_app.analysis.coverage import PHASES
from ndst_app.analysis.verdict import Verdict
from ndst_app.app import input as inp
from ndst_app.app.live_coverage import CoverageView
from ndst_app.app.state import Guidance
from ndst_app.drivers.envelope import DriverEnvelope
from ndst_app.drivers.guard_rules import rules_of
from ndst_app.sim.guided_reference import TOP_BAND_MPS


@dataclass(frozen=True)
class HudState:
    """One car's instruments."""

    speed_mps: float
    target_mps: float
    steering: float
    throttle: float
    brake: float
    lap: int
    off_road: bool
    label: str = ""  # "A baseline", "B personal"; "" for the single car
    guidance: Guidance | None = None  # a guided take's next change, None when free driving


@dataclass(frozen=True)
class HudBanner:
    """The line above the instruments: who drives, recording state."""

    mode: str  # "Manual", "Autopilot (baseline)", "A/B", ...
    recording: bool = False
    paused: bool = False
    rec_s: float = 0.0
    rec_frames: int = 0
    pb_weight: float | None = None  # the autopilot's PB weight, None without a PB
    note: str = ""  # a warning ("input silent", "takeover")


RULE_WORDS = {
    "steering": "steering bound",
    "bdm_brake": "the baseline's brake",
    "lateral_accel": "lateral limit",
    "top_speed": "your top speed",
    "target_speed": "your speed over the target",
    "curve_speed": "your curve speed",
    "launch": "launch from standstill",
    "progress": "your pedal below the target",
}


def guard_note(counts: Mapping[str, int], last_mask: float) -> str:
    """What the guard does to the PB now, and how often each rule acted in this drive."""
    now = [RULE_WORDS.get(r, r) for r in rules_of(last_mask)]
    seen = [f"{RULE_WORDS.get(r, r)} {n}" for r, n in counts.items() if n]
    if not now and not seen:
        return ""
    head = f"Guard now: {', '.join(now)}." if now else "Guard idle."
    return head + (f" Steps so far: {', '.join(seen)}." if seen else "")


DRIVE_HINT = "Click the road view and press W to drive (S brakes, A/D steer)."


def input_note(s: inp.InputStatus) -> str:
    """What the HUD says about the driving tab's keys: why the car brakes by itself (the
    dead-man stop), why keys cannot reach it, or how to start; "" when all is well."""
    if s.kind == inp.NOBODY:
        return "Nobody drives: press Take control."
    if s.kind == inp.CLOSED:
        return (
            "Dead-man stop: the driving tab closed or lost its connection, so the car brakes. "
            "Press Take control in a tab to drive."
        )
    if s.kind == inp.WAITING:
        return DRIVE_HINT
    if s.kind == inp.HIDDEN:
        return "Dead-man stop: the driving tab is hidden, so the car brakes. Show it to drive."
    if s.kind == inp.STALE:
        return (
            f"Dead-man stop: no input from the driving tab for {s.quiet_s:.1f} s (its timeout "
            f"is {s.timeout_s:.1f} s; the page is busy or the connection stalls), so the car "
            "brakes."
        )
    if s.typing:
        return "Keys go to the text field: press Esc or click the road view to drive."
    if not s.focused:
        return "The page does not have the keyboard focus: click the road view to drive."
    if not s.pressed:
        return DRIVE_HINT
    return ""


def _bar(value: float, color: str, centred: bool = False) -> str:
    v = 0.0 if not math.isfinite(value) else value
    if centred:
        # Steering: +1 is left, so the bar grows from the middle to the left for positive.
        w = min(50.0, abs(v) * 50.0)
        left = 50.0 - w if v > 0 else 50.0
        inner = f"left:{left:.1f}%;width:{w:.1f}%"
    else:
        inner = f"left:0;width:{min(100.0, max(0.0, v) * 100.0):.1f}%"
    return (
        '<div style="position:relative;height:9px;background:#e9ecef;border-radius:3px;'
        'margin:2px 0 5px 0">'
        f'<div style="position:absolute;top:0;bottom:0;{inner};background:{color};'
        'border-radius:3px"></div>'
        + (
            '<div style="position:absolute;left:50%;top:-1px;bottom:-1px;width:1px;'
            'background:#495057"></div>'
            if centred
            else ""
        )
        + "</div>"
    )


def guidance_text(g: Guidance) -> str:
    """The guided take's line: what comes next and where ("next: 30 m/s in 180 m")."""
    if g.stopping:
        then = f", then {g.next_mps:.0f} m/s" if g.next_mps is not None else ""
        return f"STOP: stand still{then}"
    if g.next_mps is None or g.in_m is None:
        return "guided: no change ahead"
    return f"next: {g.next_mps:.0f} m/s in {g.in_m:.0f} m"


def _guidance_html(g: Guidance | None) -> str:
    if g is None:
        return ""
    color = "#e03131" if g.stopping else "#1864ab"
    return (
        f'<div style="font-size:0.9em;font-weight:600;color:{color}" data-testid="guided-next">'
        f"{html.escape(guidance_text(g))}</div>"
    )


def _meter(label: str, value: float, color: str, centred: bool, numbers: bool) -> str:
    sign = "+" if centred else ""
    text = f"{label} {value:{sign}.2f}" if numbers else label
    return (
        f'<div style="flex:1;min-width:0"><div style="font-size:0.72em;color:#495057;'
        f'white-space:nowrap;overflow:hidden">{text}</div>'
        f"{_bar(value, color, centred)}</div>"
    )


def _car_html(c: HudState, numbers: bool = True) -> str:
    warn = (
        '<span style="background:#e03131;color:white;font-weight:700;border-radius:4px;'
        'padding:1px 6px;margin-left:auto" data-testid="off-road">OFF ROAD</span>'
        if c.off_road
        else ""
    )
    title = (
        f'<div style="font-weight:600;font-size:0.85em">{html.escape(c.label)}</div>'
        if c.label
        else ""
    )
    return (
        f'<div style="flex:1;min-width:0">{title}'
        f'<div style="display:flex;align-items:baseline;gap:6px;flex-wrap:wrap">'
        f'<span style="font-size:1.9em;font-weight:700" data-testid="hud-speed">'
        f"{c.speed_mps * 3.6:.0f}</span>"
        f'<span>km/h</span><span style="color:#868e96">({c.speed_mps:.1f} m/s)</span>{warn}'
        "</div>"
        f'<div style="font-size:0.85em">target {c.target_mps * 3.6:.0f} km/h '
        f"({c.target_mps:.1f} m/s) &middot; lap {c.lap}</div>"
        f"{_guidance_html(c.guidance)}"
        '<div style="display:flex;gap:6px">'
        f"{_meter('steer', c.steering, '#7048e8', True, numbers)}"
        f"{_meter('throttle', c.throttle, '#2f9e44', False, numbers)}"
        f"{_meter('brake', c.brake, '#e03131', False, numbers)}</div></div>"
    )


def hud_html(banner: HudBanner, cars: Sequence[HudState]) -> str:
    parts = [f"<b>{html.escape(banner.mode)}</b>"]
    if banner.pb_weight is not None:
        on = banner.pb_weight >= 0.5
        parts.append(
            f'<span style="font-weight:700;color:{"#2f9e44" if on else "#868e96"}" '
            f'data-testid="hud-pb">PB {"on" if on else "off"}</span> ({banner.pb_weight:.2f})'
        )
    if banner.recording:
        dot = "#868e96" if banner.paused else "#e03131"
        state = "PAUSED" if banner.paused else "REC"
        parts.append(
            f'<span style="color:{dot};font-weight:700" data-testid="hud-rec">&#9679; {state}'
            f"</span> {banner.rec_s:.0f} s, {banner.rec_frames} frames"
        )
    head = " &middot; ".join(parts)
    note = (
        f'<div style="background:#fff3bf;border-radius:4px;padding:2px 6px;margin-top:3px;'
        f'font-size:0.85em" data-testid="hud-note">{html.escape(banner.note)}</div>'
        if banner.note
        else ""
    )
    # Two cars side by side (A/B) leave no room for the numbers beside the bars.
    body = "".join(_car_html(c, numbers=len(cars) == 1) for c in cars)
    return (
        f'<div style="font-family:sans-serif;line-height:1.25" data-testid="hud">'
        f"<div>{head}</div>"
        f'<div style="display:flex;gap:10px;margin-top:2px">{body}</div>{note}</div>'
    )


def sessions_markdown(rows: Sequence[Mapping[str, Any]], driver: str) -> str:
    """The driver's sessions, newest first."""
    if not driver:
        return "Enter a driver name to see and record sessions."
    if not rows:
        return f"No sessions of **{driver}** yet: press Record and drive."
    # viser's tables have no cell padding: without a gap the headers run together ("sframes").
    gap = "&nbsp;&nbsp;"
    lines = [
        f"**{driver}**: {len(rows)} session(s)",
        "",
        f"| session | {gap}track | {gap}source | {gap}s | {gap}frames{gap} | training |",
        "|---|---|---|---:|---:|---|",
    ]
    for r in rows:
        use = r["training"] if r["complete"] else "incomplete"
        lines.append(
            f"| {r['id']} | {gap}{r['track']} | {gap}{r['source']} | {r['duration_s']:.0f} | "
            f"{r['frames']}{gap} | {use} |"
        )
    return "\n".join(lines)


def left_out_text(seconds: float) -> str:
    """The coverage table's note on what it does not count."""
    if seconds <= 0:
        return ""
    return (
        f"; {seconds:.0f} s off the road, with the seconds before and after, not counted "
        "(Personalize leaves them out)"
    )


def coverage_html(view: CoverageView | None) -> str:
    if view is None:
        return "<i>Enter a driver name: coverage counts that driver's sessions.</i>"
    cfg = view.config
    need = cfg.min_seconds_per_cell

    def cell(s: float) -> str:
        # Green when covered, amber when started, red when empty.
        color = "#b2f2bb" if s >= need else "#ffec99" if s > 0 else "#ffc9c9"
        return f'<td style="background:{color};text-align:right;padding:1px 5px">{s:.0f}</td>'

    rows = "".join(
        f'<tr><td style="padding:1px 5px">{band}</td>'
        + "".join(cell(phases.get(p, 0.0)) for p in PHASES)
        + "</tr>"
        for band, phases in view.cells.items()
    )
    head = "".join(f'<th style="padding:1px 5px">{p}</th>' for p in PHASES)

    def count(n: int, k: int, what: str) -> str:
        color = "#2f9e44" if n >= k else "#e03131"
        return f'<span style="color:{color};font-weight:600">{what}: {n} of {k}</span>'

    missing = (
        "<div style='color:#2f9e44;font-weight:600'>Covered: ready to personalize.</div>"
        if view.ok
        else "<div><b>Still to drive</b>:<ul style='margin:2px 0;padding-left:18px'>"
        + "".join(f"<li>{html.escape(m)}</li>" for m in view.missing[:8])
        + ("<li>...</li>" if len(view.missing) > 8 else "")
        + "</ul></div>"
    )
    return (
        '<div style="font-size:0.85em" data-testid="coverage">'
        f"<div>Seconds per speed band (m/s) and phase; {need:g} s needed in each.</div>"
        '<table style="border-collapse:collapse;margin:3px 0">'
        f"<tr><th>band</th>{head}</tr>{rows}</table>"
        f"<div>{count(view.launches, cfg.min_launches, 'launches from standstill')}<br>"
        f"{count(view.curve_approaches, cfg.min_curve_approaches, 'curve approaches')}<br>"
        f"total {view.total_s:.0f} s{left_out_text(view.left_out_s)}</div>{missing}</div>"
    )


def models_markdown(baseline_ok: bool, baseline_note: str, models: Sequence[str]) -> str:
    lines = [
        "**Baseline**: " + ("ready" if baseline_ok else f"missing. {baseline_note}"),
        "",
    ]
    if models:
        lines.append("**Personal models** (newest first):")
        lines += [f"- {m}" for m in models]
    else:
        lines.append("No personal model for this driver yet.")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


STYLE_ROWS: tuple[tuple[str, str], ...] = (
    ("dist_to_target_from_standstill_m", "standstill to target, m"),
    ("curve_exit_dist_to_target_m", "curve exit to target, m"),
    ("ax_p95_mps2", "ax p95, m/s²"),
    ("ax_p05_mps2", "ax p5, m/s²"),
    ("ay_p95_abs_mps2", "ay p95 (abs), m/s²"),
    ("gg_area", "G-G area"),
    ("mean_speed_mps", "mean speed, m/s"),
    ("distance_m", "distance, m"),
    ("off_road_events", "off-road events"),
    ("mean_abs_lateral_offset_m", "mean lane offset (abs), m"),
)


def style_table_markdown(
    a: Mapping[str, Any],
    b: Mapping[str, Any],
    human: Mapping[str, Any] | None,
    verdict: Verdict | None,
    fid_a: Mapping[str, Any] | None = None,
    fid_b: Mapping[str, Any] | None = None,
) -> str:
    """Metrics of A, B and the human side by side, which is closer per measure, and overall."""
    gap = "&nbsp;&nbsp;"  # viser's tables have no cell padding ("youcloser")
    lines = [
        f"| metric | {gap}A baseline | {gap}B personal | {gap}you | {gap}closer |",
        "|---|---:|---:|---:|---|",
    ]
    per = verdict.per_measure if verdict is not None else {}
    for key, label in STYLE_ROWS:
        h = human.get(key) if human else None
        closer = per.get(key, "")
        closer = closer.split(" ")[0] if closer not in ("tie", "-", "") else closer
        lines.append(
            f"| {label} | {_fmt(a.get(key))} | {_fmt(b.get(key))} | {_fmt(h)} | {gap}{closer} |"
        )
    if human is None or verdict is None:
        lines += ["", "No recorded drive of yours on this track: nothing to compare with."]
        return "\n".join(lines)
    ea = fid_a.get("mean_rel_error") if fid_a else None
    eb = fid_b.get("mean_rel_error") if fid_b else None
    lines += ["", f"Mean relative error to your drive: A {_fmt(ea)}, B {_fmt(eb)}."]
    if verdict.closer is None:
        lines.append(f"**{verdict.reason}**")
    else:
        lines.append(f"**Closer to you: {verdict.closer}**: {verdict.reason}")
    return "\n".join(lines)


# What a tab says when it has nothing of the current driver to show (at start, and after a
# driver change clears the previous driver's results).
KEYS_HELP = (
    "Keys: **W/S** or **Up/Down** throttle and brake, **A/D** or **Left/Right** steer, "
    "**Space** brake."
)
IDLE_TEXT = "Trains your PB from your sessions in the background."


def envelope_note(envelope: Mapping[str, Any] | None) -> str:
    """The Done message's word on the guard's limits, so a PB that levels off below a fast
    target is no surprise: it never drives faster than its take showed."""
    if not envelope:
        return ""
    try:
        env = DriverEnvelope.from_dict(dict(envelope))
    except ValueError:
        return ""  # an unreadable envelope is the card's problem, reported where it is loaded
    text = " " + env.limits_text()
    taught = env.taught_target_mps
    if taught is not None and taught[1] < TOP_BAND_MPS:
        text += (
            f" A target above {taught[1]:g} m/s reads as {taught[1]:g} m/s to it, the highest"
            " your take had."
        )
    if max(env.max_speed_mps, env.aimed_speed_mps or 0.0) < TOP_BAND_MPS:
        text += (
            f" Your take never went above {env.max_speed_mps:.0f} m/s: for a PB that drives"
            " faster, record a guided take with long straights (personal-train)."
        )
    return text


def excursion_note(seconds: float | None) -> str:
    """The Done message's word on the driving it left out: a person who ran wide should know
    the PB did not learn it."""
    if not seconds:
        return ""
    digits = 0 if seconds >= 1 else 1
    return (
        f" {seconds:.{digits}f} s of your take around times off the road were left out of"
        " training: the PB does not learn them."
    )


AB_IDLE_TEXT = (
    "A (baseline, blue) and B (your personal model, red) drive the same track at once; at "
    "the end, a style table against your own drive."
)
CLEAN_IDLE_TEXT = "Excluded rows stay on disk but are left out of Personalize."


def stats_markdown(s: Mapping[str, Any]) -> str:
    """The Stats tab: rates over recent windows (app/stats.py), not counts since the start."""

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    training = " *while training*" if s.get("training") else ""
    return "\n".join(
        [
            f"**Control loop** over the last {s['window_s']:.0f} s ({s['steps']} steps, "
            f"target period 50 ms){training}",
            "",
            f"- period p50 {f(s['period_ms_p50'])} ms, p95 {f(s['period_ms_p95'])} ms, "
            f"p99 {f(s['period_ms_p99'])} ms",
            f"- work per step p50 {f(s['work_ms_p50'])} ms, p95 {f(s['work_ms_p95'])} ms",
            f"- steps behind schedule: {s['behind_per_min']:.1f} per minute",
            f"- key event to applied command: p50 {f(s['key_to_command_ms_p50'])} ms, "
            f"p95 {f(s['key_to_command_ms_p95'])} ms (last {s['key_samples']} key events)",
            f"- of which key event to server: p50 {f(s['key_transit_ms_p50'])} ms",
            f"- plot updates: {s['plot_updates_per_s']:.1f} per second",
        ]
    )
