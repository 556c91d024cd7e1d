"""`ndst-app reproduce` and `compare`: the paper's experiment as a report beside the paper.

Modules: `budget` (how much each stage does), `drives` (headless drives as tasks, pooled),
`experiment` (the stages), `table` and `rows` (the style-fidelity table and the paper's
figures), `figures` (matplotlib, Agg), `report` (results.json, table.md, report.html),
`pipeline` (reproduce end to end) and `compare` (the same table and plots for any drives).

Names are loaded on first use, so that the table code (`rows.compare_metrics`,
`table.table_markdown`) can be used without importing matplotlib or torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from ndst_app.reproduce.budget import BUDGETS, FULL, QUICK, TINY, Budget

_LAZY = {
    "ExperimentConfig": "experiment",
    "compare_drives": "compare",
    "compare_metrics": "rows",
    "reproduce": "pipeline",
    "table_markdown": "table",
}

__all__ = ["BUDGETS", "FULL", "QUICK", "TINY", "Budget", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"ndst_app.reproduce.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'ndst_app.reproduce' has no attribute {name!r}")
