"""The session format's names: files, columns, sources and the schema version.

A session is a folder `<sessions_dir>/<driver>/<session_id>/` holding `meta.json`,
`telemetry.csv` (one row per control step) and `frames/NNNNNN.jpg`. The format is a
user-facing contract (docs/formats.md describes it).
"""

from __future__ import annotations

SCHEMA_VERSION = 1
SOURCES = ("human", "scripted", "policy")
MAX_CONTROL_HZ = 10_000.0  # rows per second a meta.json may claim (the recorders write 20)
META_FILE = "meta.json"
TELEMETRY_FILE = "telemetry.csv"
FRAMES_DIR = "frames"

TELEMETRY_COLUMNS: tuple[str, ...] = (
    "frame",
    "t_s",
    "image",
    "steering",
    "throttle",
    "brake",
    "speed_mps",
    "vx_mps",
    "vy_mps",
    "ax_mps2",
    "ay_mps2",
    "yaw_rate_rps",
    "x_m",
    "y_m",
    "yaw_rad",
    "station_m",
    "lateral_offset_m",
    "target_speed_mps",
    "source",
)
POLICY_COLUMNS: tuple[str, ...] = (
    "bdm_steering",
    "bdm_throttle",
    "bdm_brake",
    "pb_steering",
    "pb_throttle",
    "pb_brake",
    "pb_weight",
    "guard",
)
TEXT_COLUMNS = frozenset({"image", "source"})
# The writer supplies these; a caller passing them would be ambiguous about frame numbering.
WRITER_COLUMNS = frozenset({"frame", "image"})
# %.6g would round a 12 km station or a 2-hour timestamp to 0.1 m / 0.1 s.
CELL_FORMATS: dict[str, str] = {"t_s": "%.4f", "x_m": "%.3f", "y_m": "%.3f", "station_m": "%.3f"}
DEFAULT_CELL_FORMAT = "%.6g"
META_INTERVAL_S = 10.0


class SessionError(ValueError):
    """A session on disk that cannot be read; the message names the file (and line/column)."""


def is_int(v: object) -> bool:
    """Whether `v` is a JSON integer (bool is an int subclass, but `true` is never a valid
    count or version)."""
    return isinstance(v, int) and not isinstance(v, bool)
