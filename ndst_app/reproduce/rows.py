"""Which metrics the tables show, the paper's figures beside them, and the paper's claims.

The paper's numbers (NDST, Kim, Khalil, Nam, Kwon): on a straight road, 0 -> 30 m/s took
PB1 (style A) 2250 m and PB2 (style B) 500 m; after a curve exit on the test track at a
20 m/s target PB1 needed 150 m and PB2 80 m; both slowed to about 15 m/s through the curves;
PB2's G-G diagram spans almost three times PB1's acceleration.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ndst_app.reproduce.table import ALL_TESTS, FLOOR_BY_UNIT, Column, Row, build_table, lookup

STRAIGHT, NDST_TEST = "straight", "ndst_test"  # the experiment's two tests
PAPER = {
    "straight_to_30_m": (2250.0, 500.0),
    "curve_exit_to_20_m": (150.0, 80.0),
    "curve_speed_mps": (15.0, 15.0),
    "gg_spread_ratio_b_over_a": 3.0,
}


def add_derived(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The metrics plus what the tables derive from them (None where undefined).

    curve_mean_speed_mps: mean speed over the left and right curves (weighted by samples);
    ax_spread_mps2: ax p95 - ax p5, the longitudinal width of the G-G diagram.
    """
    out = dict(metrics)
    total, weighted = 0, 0.0
    for side in ("left", "right"):
        n = lookup(metrics, f"per_road_type.{side}.samples") or 0
        v = lookup(metrics, f"per_road_type.{side}.mean_speed_mps")
        if n and v is not None:
            total += n
            weighted += n * v
    out["curve_mean_speed_mps"] = weighted / total if total else None
    hi, lo = metrics.get("ax_p95_mps2"), metrics.get("ax_p05_mps2")
    out["ax_spread_mps2"] = hi - lo if hi is not None and lo is not None else None
    return out


def experiment_rows() -> list[Row]:
    pa, pb = PAPER["straight_to_30_m"], PAPER["curve_exit_to_20_m"]
    cs = PAPER["curve_speed_mps"]
    s, t = STRAIGHT, NDST_TEST
    return [
        Row(
            "dist_to_target_from_standstill_m",
            "straight: standstill to 30 m/s (95 %)",
            "m",
            s,
            paper_a=pa[0],
            paper_b=pa[1],
        ),
        Row("ax_p95_mps2", "straight: peak acceleration (p95)", "m/s²", s, digits=2),
        Row(
            "curve_exit_dist_to_target_m",
            "ndst-test: curve exit to 20 m/s (95 %, median)",
            "m",
            t,
            paper_a=pb[0],
            paper_b=pb[1],
        ),
        Row(
            "curve_mean_speed_mps",
            "ndst-test: mean speed in curves",
            "m/s",
            t,
            paper_a=cs[0],
            paper_b=cs[1],
            digits=1,
        ),
        Row("gg_area", "ndst-test: G-G area", "m²/s⁴", t, digits=1),
        Row("ax_p95_mps2", "ndst-test: peak acceleration (p95)", "m/s²", t, digits=2),
        Row("ax_p05_mps2", "ndst-test: peak braking (p5 of ax)", "m/s²", t, digits=2),
        Row(
            "ay_p95_abs_mps2",
            "ndst-test: lateral acceleration (p95 of abs ay)",
            "m/s²",
            t,
            digits=2,
        ),
        Row(
            "ax_spread_mps2",
            "ndst-test: longitudinal G-G spread (ax p95 - p5)",
            "m/s²",
            t,
            style=False,
            digits=2,
        ),
        Row(
            "mean_abs_lateral_offset_m",
            "ndst-test: mean lateral offset (abs)",
            "m",
            t,
            style=False,
            digits=2,
        ),
        Row("off_road_events", "off-road events (both tests)", "", ALL_TESTS, style=False),
        Row("guard_interventions", "guard interventions (both tests)", "", ALL_TESTS, style=False),
        Row("distance_m", "straight: distance driven", "m", s, style=False),
        Row("distance_m", "ndst-test: distance driven", "m", t, style=False),
    ]


def compare_rows() -> list[Row]:
    """One drive per column: the style metrics of `analysis.metrics.STYLE_KEYS` and safety."""
    return [
        Row("dist_to_target_from_standstill_m", "standstill to 95 % of the target", "m"),
        Row("curve_exit_dist_to_target_m", "curve exit to 95 % of the target (median)", "m"),
        Row("curve_mean_speed_mps", "mean speed in curves", "m/s", digits=1),
        Row("gg_area", "G-G area", "m²/s⁴", digits=1),
        Row("ax_p95_mps2", "peak acceleration (p95)", "m/s²", digits=2),
        Row("ax_p05_mps2", "peak braking (p5 of ax)", "m/s²", digits=2),
        Row("ay_p95_abs_mps2", "lateral acceleration (p95 of abs ay)", "m/s²", digits=2),
        Row("mean_speed_mps", "mean speed", "m/s", digits=1),
        Row("mean_abs_lateral_offset_m", "mean lateral offset (abs)", "m", style=False, digits=2),
        Row("off_road_events", "off-road events", "", style=False),
        Row("guard_interventions", "guard interventions", "", style=False),
        Row("distance_m", "distance driven", "m", style=False),
    ]


def compare_metrics(
    named: Mapping[str, Mapping[str, Any] | None], reference: str | None = None
) -> dict[str, Any]:
    """The comparison table of drives given as {name: metrics}; `reference` names one.

    Render it with `table.table_markdown`; the app's A/B panel can use this as it stands.
    """
    if reference is not None and reference not in named:
        raise ValueError(f"reference {reference!r} is not one of the drives")
    cols = [
        Column(
            name,
            {"": add_derived(m) if m is not None else None},
            references=(reference,) if reference is not None and name != reference else (),
        )
        for name, m in named.items()
    ]
    return build_table(compare_rows(), cols)


def _ratio(a: float | None, b: float | None, unit: str) -> float | None:
    # As in the table: a denominator that is noise gives no ratio.
    if a is None or b is None or abs(b) < max(FLOOR_BY_UNIT.get(unit, 0.0), 1e-12):
        return None
    return a / b


def claims(table: Mapping[str, Any], names: Mapping[str, str]) -> list[dict[str, Any]]:
    """The paper's claims beside this run's sources and PBs.

    `names` maps roles ("A", "B", "PB1", "PB2") to column names of `table`.
    """
    cols = {c["name"]: c["values"] for c in table["columns"]}

    def v(role: str, row_id: str) -> float | None:
        name = names.get(role)
        return cols.get(name, {}).get(row_id) if name else None

    def pair(row_id: str, paper: tuple[float, float], unit: str, what: str) -> dict[str, Any]:
        return {
            "claim": what,
            "unit": unit,
            "paper": list(paper),
            "sources": [v("A", row_id), v("B", row_id)],
            "pbs": [v("PB1", row_id), v("PB2", row_id)],
            "paper_ratio": _ratio(*paper, unit),
            "sources_ratio": _ratio(v("A", row_id), v("B", row_id), unit),
            "pbs_ratio": _ratio(v("PB1", row_id), v("PB2", row_id), unit),
            "ratio": "A / B",
        }

    out = [
        pair(
            f"{STRAIGHT}:dist_to_target_from_standstill_m",
            PAPER["straight_to_30_m"],
            "m",
            "straight road, 0 to 30 m/s: distance",
        ),
        pair(
            f"{NDST_TEST}:curve_exit_dist_to_target_m",
            PAPER["curve_exit_to_20_m"],
            "m",
            "test track, curve exit to 20 m/s: distance",
        ),
        pair(
            f"{NDST_TEST}:curve_mean_speed_mps",
            PAPER["curve_speed_mps"],
            "m/s",
            "test track at 20 m/s: speed through the curves",
        ),
    ]
    for row_id, what, unit in (
        (f"{NDST_TEST}:gg_area", "test track: G-G spread, area of the diagram", "m²/s⁴"),
        (f"{NDST_TEST}:ax_spread_mps2", "test track: G-G spread, ax p95 - p5", "m/s²"),
    ):
        out.append(
            {
                "claim": what,
                "unit": unit,
                "paper": None,  # the paper gives the ratio only ("almost three times")
                "sources": [v("A", row_id), v("B", row_id)],
                "pbs": [v("PB1", row_id), v("PB2", row_id)],
                "paper_ratio": PAPER["gg_spread_ratio_b_over_a"],
                "sources_ratio": _ratio(v("B", row_id), v("A", row_id), unit),
                "pbs_ratio": _ratio(v("PB2", row_id), v("PB1", row_id), unit),
                "ratio": "B / A",
            }
        )
    return out
