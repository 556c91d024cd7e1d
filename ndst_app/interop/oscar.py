"""The NDST authors' recording format (their OSCAR data collector), both ways.

One row per camera frame, no header, 15 columns:
`image_fname, steering_angle, throttle, brake, linux_time, vel, vel_x, vel_y, vel_z,
accel_x, accel_y, pos_x, pos_y, pos_z, goal_vel`. Velocities and positions are world-frame;
`accel_y` held the yaw rate in their collector (a quirk we keep, both ways, so that files
exchanged with their tools mean what those tools think they mean). The images sit beside the
CSV, named in its first column.

The format has no heading, no body-frame velocities, no lateral acceleration and no track
position, so an import recovers them as well as the columns allow (see `import_oscar`), and
an export writes what the format can hold (see `export_oscar`).
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ndst_app.data.publish import check_new_out, publishing
from ndst_app.data.session import Session, SessionWriter, update_meta
from ndst_app.interop import InteropError

__all__ = [
    "OSCAR_COLUMNS",
    "OscarExport",
    "OscarImport",
    "OscarTable",
    "export_oscar",
    "import_oscar",
    "read_oscar_csv",
]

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
_NUMERIC = OSCAR_COLUMNS[1:]
# What a session may hold (data/session.py refuses larger values as impossible): an import
# of 1e300 m would be a session no reader can use.
_MAX_ABS_VALUE = 1e7
# Unix seconds up to the year 2286 (as `export --start-epoch`): beyond, a float no longer
# tells the rows' times apart.
_MAX_EPOCH_S = 1e10
# Below this speed the velocity direction is noise, not a heading.
_MOVING_MPS = 0.5
# Half-width of the window of the derivatives we compute (speed -> ax, yaw -> yaw rate).
_DERIVATIVE_HALF_WINDOW_S = 0.15


# ----------------------------------------------------------------------------- reading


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
        return self.values[:, _NUMERIC.index(name)]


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
        for name, cell in zip(_NUMERIC, cells[1:], strict=True):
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
    values = np.asarray(rows, dtype=np.float64).reshape(-1, len(_NUMERIC))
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


# ----------------------------------------------------------------------------- import


@dataclass(frozen=True)
class OscarImport:
    """What `import_oscar` did."""

    path: Path  # the new session folder
    rows: int
    clipped_rows: int  # rows where any control was outside its range
    clipped: dict[str, int]  # per control
    images_found: int  # rows that got an image
    telemetry_only: bool
    control_hz: float  # from the median time step
    mean_hz: float
    duration_s: float
    notes: tuple[str, ...]

    def report(self) -> list[str]:
        """Human-readable lines for the command line (without the session path)."""
        lines = [
            f"imported {self.rows} rows, {self.duration_s:.1f} s, {self.control_hz:.2f} Hz "
            f"(median step; mean {self.mean_hz:.2f} Hz)",
            f"clipped {self.clipped_rows} row(s) with controls out of range ("
            + ", ".join(f"{k} {v}" for k, v in self.clipped.items())
            + ")",
        ]
        if self.telemetry_only:
            lines.append(
                "no usable images: imported as telemetry-only (viewable and exportable; "
                "personalize will not train on it)"
            )
        else:
            lines.append(f"images: {self.images_found} of {self.rows} rows have one")
        lines += [f"note: {n}" for n in self.notes]
        return lines


def _derivative(v: np.ndarray, t: np.ndarray, half: int) -> np.ndarray:
    # A centred difference over 2*half steps: the authors' timestamps jitter by +-30 ms, which
    # turns one-step differences into noise.
    n = len(v)
    if n < 2:
        return np.zeros(n)
    i = np.arange(n)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half, n - 1)
    dt = t[hi] - t[lo]
    with np.errstate(divide="ignore", invalid="ignore"):
        d = (v[hi] - v[lo]) / dt
    return np.where(dt > 0, d, 0.0)


def _heading(vx_w: np.ndarray, vy_w: np.ndarray) -> tuple[np.ndarray, str]:
    """Yaw from the velocity direction while moving, else the last known one; and a note.

    Not from position steps: the authors' files start with placeholder (0, 0) positions and
    their timestamps jitter, so steps between positions point anywhere at low speed.
    """
    n = len(vx_w)
    moving = np.hypot(vx_w, vy_w) > _MOVING_MPS
    known = np.flatnonzero(moving)
    if not known.size:
        return np.zeros(n), "the car never moved: heading set to 0"
    yaw = np.arctan2(vy_w, vx_w)
    # Hold the last known heading through stops; before the first one, use the first one.
    idx = np.maximum.accumulate(np.where(moving, np.arange(n), -1))
    yaw = np.where(idx >= 0, yaw[np.maximum(idx, 0)], yaw[known[0]])
    return np.unwrap(yaw), "heading from the velocity direction (held while stopped)"


def _safe_image_path(images_dir: Path, name: str) -> Path | None:
    p = Path(name)
    if not name or p.is_absolute() or ".." in p.parts:
        return None
    return images_dir / p


def _read_rgb(path: Path) -> np.ndarray | None:
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def import_oscar(
    csv_path: Path | str,
    sessions_dir: Path | str,
    driver: str,
    images_dir: Path | str | None = None,
    track: str | None = None,
    session_id: str | None = None,
    allow_truncated: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> OscarImport:
    """Turn an authors' CSV into a session of `driver` (source "human": they drove a wheel).

    Recovered: t_s = linux_time minus the first; control_hz from the median step; speed = vel;
    yaw from the velocity direction (so vx = the horizontal speed and vy = 0: the format
    cannot tell sideslip); yaw rate from accel_y (their quirk) unless that column is all zero,
    then from the heading; ax from accel_x unless all zero, then from the speed; ay = speed x
    yaw rate; station and lateral offset by projection onto `track` if one is given, else
    NaN. Controls outside their range are clipped and counted. Rows whose image is missing
    get none; with no `images_dir`, or no image found, the session is telemetry-only.
    """
    from ndst_app.sim.track import load_track

    table = read_oscar_csv(csv_path, allow_truncated)
    notes = list(table.notes)
    if images_dir is not None:
        images_dir = Path(images_dir)
        if not images_dir.is_dir():
            raise InteropError(f"image folder {images_dir} does not exist")
    track_obj = load_track(track) if track is not None else None

    n = len(table)
    t_abs = table.column("linux_time")
    t = t_abs - t_abs[0]
    steps = np.diff(t)
    positive = steps[steps > 0]
    if positive.size:
        control_hz = float(1.0 / np.median(positive))
        mean_hz = float((n - 1) / (t[-1] - t[0]))
    else:
        control_hz = mean_hz = 30.0  # the authors' camera rate, for a one-row file
        notes.append("a single timestamp: rate set to the authors' 30 Hz")
    if (steps == 0).any():
        notes.append(f"{int((steps == 0).sum())} row(s) repeat the previous timestamp")

    controls = {}
    clipped: dict[str, int] = {}
    out_of_range = np.zeros(n, dtype=bool)
    for name, col, lo in (
        ("throttle", "throttle", 0.0),
        ("brake", "brake", 0.0),
        ("steering", "steering_angle", -1.0),
    ):
        v = table.column(col)
        bad = (v < lo) | (v > 1.0)
        clipped[name] = int(bad.sum())
        out_of_range |= bad
        controls[name] = np.clip(v, lo, 1.0)

    vx_w, vy_w = table.column("vel_x"), table.column("vel_y")
    x, y = table.column("pos_x"), table.column("pos_y")
    speed = table.column("vel")
    yaw, yaw_note = _heading(vx_w, vy_w)
    notes.append(yaw_note)
    c, s = np.cos(yaw), np.sin(yaw)
    vx = c * vx_w + s * vy_w
    vy = -s * vx_w + c * vy_w
    half = max(1, round(_DERIVATIVE_HALF_WINDOW_S * control_hz))
    accel_x, accel_y = table.column("accel_x"), table.column("accel_y")
    if np.any(accel_y != 0.0):
        yaw_rate, yaw_rate_from = accel_y, "accel_y (the authors' collector stored yaw rate there)"
    else:
        yaw_rate, yaw_rate_from = _derivative(yaw, t, half), "the heading (accel_y was all zero)"
    if np.any(accel_x != 0.0):
        ax, ax_from = accel_x, "accel_x"
    else:
        ax, ax_from = _derivative(speed, t, half), "the speed (accel_x was all zero)"
    ay = speed * yaw_rate
    if track_obj is not None:
        station, road_offset = track_obj.project(x, y)
        lateral = track_obj.lane_offset(road_offset)
    else:
        station = lateral = np.full(n, np.nan)
    target = table.column("goal_vel")

    # Which rows have an image: a missing folder is an error above; missing files are not.
    image_of_row: list[Path | None] = [None] * n
    if images_dir is not None:
        exists: dict[str, Path | None] = {}
        for i, name in enumerate(table.image_names):
            if name not in exists:
                p = _safe_image_path(images_dir, name)
                exists[name] = p if p is not None and p.is_file() else None
            image_of_row[i] = exists[name]
        found = sum(1 for v in exists.values() if v is not None)
        if found < len(exists):
            notes.append(
                f"{len(exists) - found} of {len(exists)} image name(s) not in {images_dir}"
            )
    else:
        notes.append("no --images folder given: no camera frames")
    unique_names = len(set(table.image_names))
    if unique_names < n:
        notes.append(f"{n - unique_names} row(s) repeat an earlier row's image name")

    extra: dict[str, Any] = {
        "imported_from": {
            "format": "oscar",
            "file": str(Path(csv_path).resolve()),
            "images_dir": str(images_dir.resolve()) if images_dir is not None else None,
            "rows": n,
            "clipped_rows": int(out_of_range.sum()),
            "clipped": clipped,
            "start_linux_time": float(t_abs[0]),
            "median_hz": round(control_hz, 4),
            "mean_hz": round(mean_hz, 4),
            "yaw_from": "velocity direction",
            "yaw_rate_from": yaw_rate_from.split(" (")[0],
            "ax_from": ax_from.split(" (")[0],
            "ay_from": "speed x yaw rate",
            "station_from": f"projection onto {track}" if track_obj is not None else None,
        }
    }
    notes.append(f"yaw rate from {yaw_rate_from}; ax from {ax_from}; ay = speed x yaw rate")
    if track_obj is None:
        notes.append("no --track: station and lateral offset are unknown (NaN)")

    writer = SessionWriter(
        sessions_dir,
        driver,
        track if track is not None else "unknown",
        "human",
        control_hz,
        extra=extra,
        session_id=session_id,
        jpeg_quality=95,
    )
    images_found = unreadable = 0
    sizes: set[tuple[int, int]] = set()
    last: tuple[Path | None, np.ndarray | None] = (None, None)
    try:
        for i in range(n):
            image = None
            p = image_of_row[i]
            if p is not None:
                if p != last[0]:  # repeated names are the norm: decode each file once in a row
                    last = (p, _read_rgb(p))
                image = last[1]
                if image is None:
                    unreadable += 1
                else:
                    images_found += 1
                    sizes.add((image.shape[1], image.shape[0]))
            writer.append(
                {
                    "t_s": t[i],
                    "steering": controls["steering"][i],
                    "throttle": controls["throttle"][i],
                    "brake": controls["brake"][i],
                    "speed_mps": speed[i],
                    "vx_mps": vx[i],
                    "vy_mps": vy[i],
                    "ax_mps2": ax[i],
                    "ay_mps2": ay[i],
                    "yaw_rate_rps": yaw_rate[i],
                    "x_m": x[i],
                    "y_m": y[i],
                    "yaw_rad": yaw[i],
                    "station_m": station[i],
                    "lateral_offset_m": lateral[i],
                    "target_speed_mps": target[i],
                },
                image,
            )
            if progress is not None and (i % 500 == 0 or i == n - 1):
                progress(i + 1, n)
        path = writer.close(complete=True)
    except BaseException:
        writer.discard()  # a half-imported session would look like a real recording
        raise
    if unreadable:
        notes.append(f"{unreadable} row(s) name an image that cannot be decoded: left without")
    camera: dict[str, Any] = {}
    if sizes:
        w, h = sorted(sizes)[0]
        camera = {"width_px": w, "height_px": h, "note": "imported frames; camera geometry unknown"}
        if len(sizes) > 1:
            notes.append(f"images come in {len(sizes)} sizes: {sorted(sizes)}")
        if (w, h) != (320, 160):
            notes.append(
                f"frames are {w}x{h}, not the app camera's 320x160: the app's networks were not "
                "trained on such images"
            )
    extra["imported_from"]["images_found"] = images_found
    meta = update_meta(path, camera=camera, extra=extra)
    return OscarImport(
        path=path,
        rows=n,
        clipped_rows=int(out_of_range.sum()),
        clipped=clipped,
        images_found=images_found,
        telemetry_only=meta.telemetry_only,
        control_hz=control_hz,
        mean_hz=mean_hz,
        duration_s=meta.duration_s,
        notes=tuple(notes),
    )


# ----------------------------------------------------------------------------- export


@dataclass(frozen=True)
class OscarExport:
    """What `export_oscar` wrote."""

    csv_path: Path
    rows: int
    images: int


def _cell(v: float) -> str:
    # repr is the shortest text that reads back to the same float: nothing lost in the file.
    return repr(float(v))


def export_oscar(
    session_path: Path | str, out_dir: Path | str, start_epoch_s: float | None = None
) -> OscarExport:
    """Write `OUT/<session_id>.csv` in the authors' format with the frames beside it.

    World-frame velocities come from the body-frame ones rotated by the yaw; vel_z and pos_z
    are 0; accel_x is the body-frame longitudinal acceleration and accel_y the yaw rate (the
    authors' quirk); goal_vel is the target speed; linux_time is `start_epoch_s` (default: the
    session's creation time) plus t_s. Frames are copied byte for byte (JPEG). Lost: lateral
    acceleration, sideslip as such, station and lane offset, the BDM/PB outputs, the meta.

    `out_dir` must be new or empty; it appears only once complete (see data.publish).
    """
    session = Session.open(session_path)
    out = Path(out_dir)
    check_new_out(out)
    session.check_frames()
    if start_epoch_s is None:
        start_epoch_s = datetime.fromisoformat(session.meta.created_utc).timestamp()

    col = session.column
    yaw = col("yaw_rad")
    vx, vy = col("vx_mps"), col("vy_mps")
    c, s = np.cos(yaw), np.sin(yaw)
    vel_x, vel_y = c * vx - s * vy, s * vx + c * vy
    numeric = np.stack(
        [
            col("steering"),
            col("throttle"),
            col("brake"),
            start_epoch_s + col("t_s"),
            col("speed_mps"),
            vel_x,
            vel_y,
            np.zeros(len(session)),
            col("ax_mps2"),
            col("yaw_rate_rps"),  # accel_y: the authors' collector put the yaw rate here
            col("x_m"),
            col("y_m"),
            np.zeros(len(session)),
            col("target_speed_mps"),
        ],
        axis=1,
    )
    name = f"{session.meta.session_id}.csv"
    with publishing(out) as tmp:
        images = _write_oscar(session, numeric, tmp, name)
    return OscarExport(out / name, len(session), images)


def _write_oscar(session: Session, numeric: np.ndarray, folder: Path, csv_name: str) -> int:
    """The CSV and the frames into `folder`; returns the number of frames copied."""
    images = 0
    lines = []
    for i in range(len(session)):
        src = session.image_path(i)
        name = ""
        if src is not None:
            name = src.name
            shutil.copyfile(src, folder / name, follow_symlinks=False)
            images += 1
        lines.append(",".join([name, *(_cell(v) for v in numeric[i])]))
    (folder / csv_name).write_text("\n".join(lines) + ("\n" if lines else ""), encoding="utf-8")
    return images
