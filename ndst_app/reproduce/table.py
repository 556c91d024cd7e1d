"""The style-fidelity table: metric rows, one column per drive, errors against a reference.

One builder serves `reproduce` (rows tied to a test: the straight road or ndst-test) and
`compare` (every row from one drive's metrics). Style fidelity is the relative error
|value - reference| / |reference| of each style metric (`analysis.metrics.relative_error`),
and a column's fidelity is the mean of those that are defined, as `style_fidelity` does.
A value that was never reached (a distance to a speed never attained) is None throughout.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ndst_app.analysis.metrics import relative_error

ALL_TESTS = "*"  # a row summed over every test a column drove (counts of events)
# Below these a reference value is noise, whatever the row says (see Row.floor).
FLOOR_BY_UNIT = {"m": 1.0, "m/s": 0.5, "m/s²": 0.05, "m²/s⁴": 0.1}


@dataclass(frozen=True)
class Row:
    """One metric of the table."""

    key: str  # metrics key; "a.b.c" reaches into nested dicts (per_road_type)
    label: str  # what the reader sees
    unit: str  # "" for counts
    test: str = ""  # which of a column's drives it comes from; "" for a single drive
    style: bool = True  # counts towards style fidelity (safety rows do not)
    paper_a: float | None = None  # the paper's figure for style A / PB1, when it gives one
    paper_b: float | None = None  # ... for style B / PB2
    digits: int = 0  # decimals shown
    # A reference closer to 0 than this makes a relative error meaningless (a source that
    # never brakes has ax p5 of about 0): the error is then None, not a billion per cent.
    floor: float = 0.0

    @property
    def id(self) -> str:
        return f"{self.test}:{self.key}" if self.test else self.key


@dataclass(frozen=True)
class Column:
    """One drive (or, in the experiment, one driver's drives on every test)."""

    name: str  # e.g. "BDM + PB1"
    metrics: Mapping[str, Mapping[str, Any] | None]  # by test ("" for a single drive)
    references: tuple[str, ...] = ()  # names of the columns it is compared with
    sessions: Mapping[str, str] = field(default_factory=dict)  # by test, for the reader
    note: str = ""  # e.g. "no recorded drive on this track"


def lookup(metrics: Mapping[str, Any] | None, key: str) -> Any:
    """metrics[key], following dots into nested dicts; None where anything is missing."""
    value: Any = metrics
    for part in key.split("."):
        if not isinstance(value, Mapping):
            return None
        value = value.get(part)
    return value


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def cell_value(column: Column, row: Row) -> float | None:
    if row.test != ALL_TESTS:
        return _number(lookup(column.metrics.get(row.test), row.key))
    values = [_number(lookup(m, row.key)) for m in column.metrics.values() if m]
    known = [v for v in values if v is not None]
    return float(sum(known)) if known else None


def _error(value: float | None, reference: float | None, row: Row) -> float | None:
    if reference is None or abs(reference) < max(row.floor, FLOOR_BY_UNIT.get(row.unit, 0.0)):
        return None
    return relative_error(value, reference)


def build_table(rows: Sequence[Row], columns: Sequence[Column]) -> dict[str, Any]:
    """The table as plain data (what results.json holds and the renderers read)."""
    by_name = {c.name: c for c in columns}
    values = {c.name: {r.id: cell_value(c, r) for r in rows} for c in columns}
    out_columns = []
    for c in columns:
        errors: dict[str, dict[str, float | None]] = {}
        fidelity: dict[str, float | None] = {}
        for ref in c.references:
            if ref not in by_name:
                raise ValueError(f"column {c.name!r} refers to unknown column {ref!r}")
            errs = {
                r.id: _error(values[c.name][r.id], values[ref][r.id], r) for r in rows if r.style
            }
            errors[ref] = errs
            known = [e for e in errs.values() if e is not None]
            fidelity[ref] = sum(known) / len(known) if known else None
        out_columns.append(
            {
                "name": c.name,
                "references": list(c.references),
                "values": values[c.name],
                "rel_errors": errors,
                "mean_rel_error": fidelity,
                "sessions": dict(c.sessions),
                "note": c.note,
            }
        )
    return {
        "rows": [
            {
                "id": r.id,
                "key": r.key,
                "test": r.test,
                "label": r.label,
                "unit": r.unit,
                "style": r.style,
                "paper_a": r.paper_a,
                "paper_b": r.paper_b,
                "digits": r.digits,
                "floor": r.floor,
            }
            for r in rows
        ],
        "columns": out_columns,
    }


# ----------------------------------------------------------------------------- rendering


def fmt_value(value: float | None, digits: int = 0) -> str:
    if value is None:
        return "–"
    if float(value).is_integer() and digits == 0:
        return f"{int(value)}"
    return f"{value:.{digits}f}"


def fmt_error(err: float | None) -> str:
    return "–" if err is None else f"{err * 100:.0f}%"


def _short(name: str) -> str:
    # "A (source)" -> "A": the reference named inside a cell must stay short.
    return name.split(" (")[0]


def cell_text(table: Mapping[str, Any], column: Mapping[str, Any], row: Mapping[str, Any]) -> str:
    """'value (err vs reference)'; two references name each."""
    text = fmt_value(column["values"][row["id"]], row["digits"])
    if not row["style"] or not column["references"]:
        return text
    errs = [(ref, column["rel_errors"][ref].get(row["id"])) for ref in column["references"]]
    if len(errs) == 1:
        return f"{text} ({fmt_error(errs[0][1])})"
    inner = ", ".join(f"{_short(ref)} {fmt_error(e)}" for ref, e in errs)
    return f"{text} ({inner})"


def has_paper(table: Mapping[str, Any]) -> bool:
    return any(r["paper_a"] is not None or r["paper_b"] is not None for r in table["rows"])


def header_and_cells(table: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and body cells shared by the Markdown and HTML renderings."""
    paper = has_paper(table)
    header = ["metric", *(c["name"] for c in table["columns"])]
    if paper:
        header += ["paper A / PB1", "paper B / PB2"]
    body = []
    for r in table["rows"]:
        label = r["label"] + (f", {r['unit']}" if r["unit"] else "")
        cells = [label, *(cell_text(table, c, r) for c in table["columns"])]
        if paper:
            cells += [fmt_value(r["paper_a"], r["digits"]), fmt_value(r["paper_b"], r["digits"])]
        body.append(cells)
    fidelity = ["**style fidelity** (mean relative error)"]
    for c in table["columns"]:
        parts = [(ref, c["mean_rel_error"].get(ref)) for ref in c["references"]]
        if not parts:
            fidelity.append("reference" if _is_reference(table, c["name"]) else "")
        elif len(parts) == 1:
            fidelity.append(f"{fmt_error(parts[0][1])} vs {_short(parts[0][0])}")
        else:
            fidelity.append(", ".join(f"{fmt_error(e)} vs {_short(ref)}" for ref, e in parts))
    if paper:
        fidelity += ["", ""]
    body.append(fidelity)
    return header, body


def _is_reference(table: Mapping[str, Any], name: str) -> bool:
    return any(name in c["references"] for c in table["columns"])


def table_markdown(table: Mapping[str, Any]) -> str:
    header, body = header_and_cells(table)
    lines = [
        "| " + " | ".join(header) + " |",
        "|---|" + "---:|" * (len(header) - 1),
    ]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |" for cells in body]
    return "\n".join(lines)
