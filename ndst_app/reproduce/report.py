"""The report's files: results.json, table.md and report.html (which opens from disk).

The HTML embeds every figure as base64 as well as linking the PNG beside it, so the one
file can be mailed or moved on its own; it needs no server, no script and no network.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ndst_app import fileio
from ndst_app.reproduce.table import fmt_value, header_and_cells, table_markdown

RESULTS_FILE, TABLE_FILE, REPORT_FILE, FIGURES_DIR = (
    "results.json",
    "table.md",
    "report.html",
    "figures",
)

DEFINITIONS = (
    "A distance 'to the target' ends where the speed first reaches 95 % of it "
    "(`analysis.metrics`); '–' in a table and null in results.json mean never reached "
    "within the drive (or not applicable).",
    "Curve exit: the median over the drive's slow curve exits (exit speed below 95 % of the "
    "target) of the distance back to 95 % of the target before the next curve.",
    "Peak acceleration and braking are the 95th and 5th percentiles of the longitudinal "
    "acceleration ax (robust peaks); the G-G area is the area of the convex hull of (ay, ax).",
)
FIDELITY_EXPERIMENT = (
    "Style fidelity: for each style metric the relative error |drive - source| / |source| "
    "against the source driver (in brackets; '–' where the source's value is too close to 0 "
    "to divide by: 1 m, 0.5 m/s, 0.05 m/s², 0.1 m²/s⁴); the last row is its mean over the "
    "metrics that are defined. The BDM is compared with both sources. Safety rows (lateral offset, "
    "off-road events, guard interventions, distance) are not style metrics."
)
FIDELITY_COMPARE = (
    "Style fidelity: for each style metric the relative error |drive - reference| / "
    "|reference| (in brackets; '–' where the reference is too close to 0 to divide by); the "
    "last row is its mean over the metrics that are defined. "
    "Safety rows (lateral offset, off-road events, guard interventions, distance) are not "
    "style metrics."
)


def write_json(path: Path, obj: Any) -> None:
    fileio.write_json(path, obj, indent=1, ensure_ascii=False)


# ----------------------------------------------------------------------------- claims


def _fmt_pair(values: Sequence[float | None] | None, digits: int = 0) -> str:
    if values is None:
        return "–"
    return " / ".join(fmt_value(v, digits) for v in values)


def _fmt_ratio(r: float | None) -> str:
    return "–" if r is None else f"{r:.2f}x"


def claims_cells(claims: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    header = [
        "the paper's claim",
        "paper A / B",
        "sources A / B",
        "PB1 / PB2",
        "ratio",
        "paper",
        "sources",
        "PBs",
    ]
    body = []
    for c in claims:
        digits = 1 if c["unit"] == "m/s" or "²" in c["unit"] else 0
        unit = f", {c['unit']}" if c["unit"] else ""
        body.append(
            [
                c["claim"] + unit,
                _fmt_pair(c["paper"], digits),
                _fmt_pair(c["sources"], digits),
                _fmt_pair(c["pbs"], digits),
                c["ratio"],
                _fmt_ratio(c["paper_ratio"]),
                _fmt_ratio(c["sources_ratio"]),
                _fmt_ratio(c["pbs_ratio"]),
            ]
        )
    return header, body


def _md_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- markdown


def markdown(results: Mapping[str, Any]) -> str:
    parts = [f"# {results['title']}", ""]
    if results.get("banner"):
        parts += [f"**{results['banner']}**", ""]
    parts += [f"- {line}" for line in results.get("setup", [])]
    parts += ["", "## Style fidelity", "", table_markdown(results["table"]), ""]
    if results.get("claims"):
        header, body = claims_cells(results["claims"])
        parts += ["## Beside the paper", "", _md_table(header, body), ""]
    parts += ["## Definitions", ""] + [f"- {d}" for d in results.get("definitions", [])]
    if results.get("notes"):
        parts += ["", "## Notes on this run", ""] + [f"- {n}" for n in results["notes"]]
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------- html

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2rem auto;
max-width:1200px;padding:0 1rem;color:#222;line-height:1.45}
h1{font-size:1.6rem}h2{font-size:1.25rem;margin-top:2rem;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.88rem;margin:.5rem 0}
td,th{border:1px solid #ccc;padding:.25rem .5rem;text-align:right;vertical-align:top}
td:first-child,th:first-child{text-align:left}th{background:#f3f3f3}
table.fidelity tr:last-child td{font-weight:600;background:#fafafa}
.banner{background:#fff4ce;border:1px solid #e0c060;padding:.6rem 1rem;border-radius:4px}
figure{margin:1.5rem 0}figure img{max-width:100%;border:1px solid #eee}
figcaption{font-size:.9rem;color:#444}code{font-size:.85rem}.small{font-size:.85rem;color:#555}
"""


def _esc(text: str) -> str:
    # Markdown bold in shared cells becomes <strong>; everything else is escaped.
    out = html.escape(text)
    while out.count("**") >= 2:
        out = out.replace("**", "<strong>", 1).replace("**", "</strong>", 1)
    return out.replace("`", "")


def _html_table(header: Sequence[str], body: Sequence[Sequence[str]], css: str = "") -> str:
    rows = ["<tr>" + "".join(f"<th>{_esc(h)}</th>" for h in header) + "</tr>"]
    rows += ["<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in r) + "</tr>" for r in body]
    head = f'<table class="{css}">' if css else "<table>"
    return head + "\n" + "\n".join(rows) + "\n</table>"


def _figure_html(out_dir: Path, fig: Mapping[str, Any]) -> str:
    rel = f"{FIGURES_DIR}/{fig['file']}"
    data = base64.b64encode((out_dir / rel).read_bytes()).decode("ascii")
    return (
        f'<figure id="{html.escape(Path(fig["file"]).stem)}">'
        f'<img src="data:image/png;base64,{data}" width="{fig["width_px"]}" '
        f'alt="{html.escape(fig["title"])}">'
        f"<figcaption><strong>{html.escape(fig['title'])}.</strong> "
        f"{html.escape(fig['caption'])} "
        f'<a href="{html.escape(rel)}">{html.escape(rel)}</a> '
        f"({fig['width_px']}x{fig['height_px']} px)</figcaption></figure>"
    )


def report_html(out_dir: Path, results: Mapping[str, Any]) -> str:
    title = html.escape(results["title"])
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{title}</title><style>{_CSS}</style></head><body>",
        f"<h1>{title}</h1>",
    ]
    if results.get("banner"):
        parts.append(f'<p class="banner">{_esc(results["banner"])}</p>')
    if results.get("intro"):
        parts += [f"<p>{_esc(p)}</p>" for p in results["intro"]]
    parts.append("<h2>Setup</h2><ul>")
    parts += [f"<li>{_esc(line)}</li>" for line in results.get("setup", [])]
    parts.append("</ul>")
    parts.append("<h2>Style fidelity</h2>")
    header, body = header_and_cells(results["table"])
    parts.append(_html_table(header, body, "fidelity"))
    if results.get("claims"):
        parts.append("<h2>Beside the paper</h2>")
        parts.append(_html_table(*claims_cells(results["claims"])))
    parts.append("<h2>Definitions</h2><ul>")
    parts += [f"<li>{_esc(d)}</li>" for d in results.get("definitions", [])]
    parts.append("</ul>")
    if results.get("notes"):
        parts.append("<h2>Notes on this run</h2><ul>")
        parts += [f"<li>{_esc(n)}</li>" for n in results["notes"]]
        parts.append("</ul>")
    parts.append("<h2>Figures</h2>")
    parts += [_figure_html(out_dir, f) for f in results.get("figures", [])]
    if results.get("files"):
        parts.append("<h2>Files</h2><ul class='small'>")
        for label, rel in results["files"]:
            parts.append(f'<li>{_esc(label)}: <a href="{html.escape(rel)}">{_esc(rel)}</a></li>')
        parts.append("</ul>")
    parts.append(f"<p class='small'>{_esc(results.get('footer', ''))}</p></body></html>")
    return "\n".join(parts) + "\n"


def write_report(out_dir: Path, results: dict[str, Any]) -> dict[str, str]:
    """Write results.json, table.md and report.html into out_dir; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fidelity = FIDELITY_EXPERIMENT if results.get("kind") == "reproduce" else FIDELITY_COMPARE
    results.setdefault("definitions", [*DEFINITIONS, fidelity])
    paths = {
        "results": out_dir / RESULTS_FILE,
        "table": out_dir / TABLE_FILE,
        "report": out_dir / REPORT_FILE,
    }
    write_json(paths["results"], results)
    paths["table"].write_text(markdown(results), encoding="utf-8")
    paths["report"].write_text(report_html(out_dir, results), encoding="utf-8")
    return {k: str(v) for k, v in paths.items()}
