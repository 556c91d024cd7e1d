"""Drive analysis: G-G spread, distances to the target speed, style fidelity to a driver."""

from ndst_app.analysis.metrics import (
    STYLE_KEYS,
    Metrics,
    Trace,
    convex_hull,
    drive_metrics,
    gg_area,
    load_session_track,
    relative_difference,
    relative_error,
    session_metrics,
    style_fidelity,
    trace_from_session,
    write_metrics_json,
)

__all__ = [
    "STYLE_KEYS",
    "Metrics",
    "Trace",
    "convex_hull",
    "drive_metrics",
    "gg_area",
    "load_session_track",
    "relative_difference",
    "relative_error",
    "session_metrics",
    "style_fidelity",
    "trace_from_session",
    "write_metrics_json",
]
