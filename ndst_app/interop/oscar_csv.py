"""Reading the NDST authors' OSCAR CSV (the format is described in ndst_app/interop/oscar.py):
15 columns, no header, every number finite."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ndst_app.interop import InteropError

__all__ = ["OSCAR_COLUMNS", "OscarTable", "read_oscar_csv"]

OSCAR_COLUMNS: tuple[str, ...] = (
    "image_fname",
    "steering_angle",
    "throttle",
    "brake",
    "linux_time",
    "vel",
    "vel_x",
    "vel_y",
    "vel_z",
    "accel_x",
    "accel_y",
    "pos_x",
    "pos_y",
    "pos_z",
    "goal_vel",
)
NUMERIC_COLUMNS = OSCAR_COLUMNS[1:]
# What a session may hold (data/session.py refuses larger values as impossible): an import
# of 1e300 m would be a session no reader can use.
_MAX_ABS_VALUE = 1e7
# Unix seconds up to the year 2286 (as `export --start-epoch`): beyond, a float no longer
# tells the rows' times apart.
_MAX_EPOCH_S = 1e10


@dataclass(frozen=True)
class OscarTable:
    """The parsed rows of an authors' CSV: names and a (N, 14) float array of the rest."""

    path: Path
    image_names: list[str]
    values: np.ndarray  # columns in OSCAR_COLUMNS[1:] order
    notes: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.image_names)

    def column(self, name: str) -> np.ndarray:
        return self.values[:, NUMERIC_COLUMNS.index(name)]


def read_oscar_csv(path: Path | str, allow_truncated: bool = False) -> OscarTable:
    """Parse an authors' CSV, strictly: every error names the file, the line and the column.

    Tolerated: a header line (their files have none, hand-made ones may), blank lines, CRLF.
    A last line with fewer than 15 fields is what an interrupted copy leaves; it is an error
    unless `allow_truncated`, which drops it with a note.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InteropError(f"{path}: no such file") from None
    except OSError as e:
        raise InteropError(f"{path}: cannot be read ({e})") from None
    text = raw.decode("utf-8", errors="replace")
    numbered = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip()]
    notes: list[str] = []
    if numbered and numbered[0][1].split(",")[0].strip().lower() == OSCAR_COLUMNS[0]:
        numbered = numbered[1:]
        notes.append("skipped a header line (the authors' files have none)")
    if not numbered:
        raise InteropError(f"{path}: no data rows (expected {len(OSCAR_COLUMNS)} columns a row)")

    names: list[str] = []
    rows: list[list[float]] = []
    linenos: list[int] = []
    last = len(numbered) - 1
    for k, (lineno, line) in enumerate(numbered):
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != len(OSCAR_COLUMNS):
            if k == last and len(cells) < len(OSCAR_COLUMNS):
                if allow_truncated and k > 0:
                    notes.append(f"dropped the truncated last line {lineno}")
                    break
                raise InteropError(
                    f"{path}: line {lineno}: {len(cells)} of {len(OSCAR_COLUMNS)} fields, the "
                    "file looks truncated (--allow-truncated drops that last line)"
                )
            raise InteropError(
                f"{path}: line {lineno}: {len(cells)} fields, expected {len(OSCAR_COLUMNS)} "
                f"({', '.join(OSCAR_COLUMNS)})"
            )
        row = []
        for name, cell in zip(NUMERIC_COLUMNS, cells[1:], strict=True):
            try:
                v = float(cell)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                raise InteropError(
                    f"{path}: line {lineno}: column {name}: {cell!r} is not a number"
                )
            limit = _MAX_EPOCH_S if name == "linux_time" else _MAX_ABS_VALUE
            if abs(v) > limit:
                raise InteropError(
                    f"{path}: line {lineno}: column {name}: {cell[:40]!r} is beyond "
                    f"+-{limit:g}, not a measurement"
                )
            row.append(v)
        names.append(cells[0])
        rows.append(row)
        linenos.append(lineno)
    values = np.asarray(rows, dtype=np.float64).reshape(-1, len(NUMERIC_COLUMNS))
    table = OscarTable(path, names, values, tuple(notes))
    t = table.column("linux_time")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise InteropError(
            f"{path}: line {linenos[i]}: linux_time goes back by {t[i - 1] - t[i]:.3f} s "
            "(rows must be in recording order)"
        )
    return table
