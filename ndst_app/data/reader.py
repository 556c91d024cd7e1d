"""Reading a recorded session into memory: what training, analysis and the GUI use.

Reading tolerates what a crash leaves behind (see `Session`) and fails on any other damage
with one line naming the file, line and column.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import operator
import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ndst_app.data.frames import (
    bad_frames_message,
    describe_rows,
    frame_file,
    frame_name,
    jpeg_ok,
    listed_frames,
    unusable_frames,
)
from ndst_app.data.meta import SessionMeta, read_meta, session_dir
from ndst_app.data.schema import (
    META_FILE,
    POLICY_COLUMNS,
    SOURCES,
    TELEMETRY_COLUMNS,
    TELEMETRY_FILE,
    TEXT_COLUMNS,
    SessionError,
)

log = logging.getLogger(__name__)


def _header_problem(header: list[str]) -> str | None:
    base, full = list(TELEMETRY_COLUMNS), list(TELEMETRY_COLUMNS + POLICY_COLUMNS)
    if header in (base, full):
        return None
    known = set(full)
    unknown = [c for c in header if c not in known]
    if unknown:
        return f"unknown column {unknown[0]!r} in the header"
    expected = full if any(c in POLICY_COLUMNS for c in header) else base
    missing = [c for c in expected if c not in header]
    if missing:
        return f"missing column {missing[0]!r} in the header"
    for i, (got, want) in enumerate(zip(header, expected, strict=False)):
        if got != want:
            return f"header column {i + 1} is {got!r}, expected {want!r}"
    return f"header has {len(header)} columns, expected {len(expected)}"


# What a recorder can write: commands within their travel, finite measurements of a car on a
# road of at most some km, and a clock that only moves forward.
_COMMAND_RANGES = {"steering": (-1.0, 1.0), "throttle": (0.0, 1.0), "brake": (0.0, 1.0)}
_MAX_ABS_VALUE = 1e7  # m, m/s, rad: anything larger is not a measurement
_MAX_SPEED_MPS = 150.0
_ALWAYS_KNOWN = frozenset({"t_s", "steering", "throttle", "brake", "speed_mps", "target_speed_mps"})


def _value_damage(csv_path: Path, data: dict[str, np.ndarray]) -> list[str]:
    """One line per kind of impossible value in the telemetry columns (policy columns may be
    NaN by design: a PB switched off has no output)."""
    out: list[str] = []
    for name in TELEMETRY_COLUMNS:
        if name in TEXT_COLUMNS or name == "frame" or name not in data:
            continue
        v = data[name]
        # NaN is "not known" where an import could not derive a value (a station without a
        # track); the clock, the speeds and the commands are always known.
        unknown_ok = name not in _ALWAYS_KNOWN
        bad = np.flatnonzero(
            (np.isnan(v) & (not unknown_ok)) | np.isinf(v) | (np.abs(v) > _MAX_ABS_VALUE)
        )
        lo, hi = _COMMAND_RANGES.get(name, (None, None))
        if lo is not None:
            bad = np.union1d(bad, np.flatnonzero((v < lo - 1e-6) | (v > hi + 1e-6)))
        elif name == "speed_mps" or name == "target_speed_mps":
            bad = np.union1d(bad, np.flatnonzero((v < 0) | (v > _MAX_SPEED_MPS)))
        if bad.size:
            out.append(
                f"{csv_path}: column {name} has impossible values ({describe_rows(bad)}, "
                f"first {v[bad[0]]!r})"
            )
    t = data.get("t_s")
    if t is not None and len(t) > 1:
        back = np.flatnonzero(~(np.diff(t) > 0)) + 1
        if back.size:
            out.append(
                f"{csv_path}: column t_s does not increase ({describe_rows(back)}, "
                f"first {t[back[0] - 1]!r} then {t[back[0]]!r})"
            )
    return out


class Session:
    """A recorded session, read into memory (numeric columns as float64 arrays).

    Reading tolerates what a crash leaves behind: a truncated last line, trailing rows whose
    image is missing or unreadable, a meta.json whose frame_count lags. Such rows are
    dropped, `meta.complete` is False, `meta.frame_count` and `meta.duration_s` describe the
    rows actually read, and `warnings` says what was dropped. Damage anywhere else raises
    SessionError naming the file, line and column.
    """

    def __init__(
        self,
        path: Path,
        meta: SessionMeta,
        columns: tuple[str, ...],
        data: dict[str, np.ndarray],
        warnings: tuple[str, ...] = (),
    ) -> None:
        self.path = path
        self.meta = meta
        self._columns = columns
        self._data = data
        self.warnings = warnings
        # Rows whose image cell names a frame that cannot be read safely (see frame_file).
        self.bad_frames: np.ndarray = np.zeros(0, dtype=np.int64)
        # What is wrong with the rows (bad frames, impossible values), one line each; such a
        # session is never complete and never trains a model.
        self.damage: tuple[str, ...] = ()
        self.impossible_values: tuple[str, ...] = ()  # the damage in the numbers alone

    @classmethod
    def open(cls, path: Path | str) -> Session:
        """Read the session folder `path` (or its meta.json)."""
        path = session_dir(path)
        try:
            return cls._read(path)
        except (ArithmeticError, RecursionError, MemoryError) as e:
            # Hostile values the checks did not foresee still end as one line naming the folder.
            raise SessionError(f"{path}: cannot be read ({type(e).__name__}: {e})") from None

    @classmethod
    def _read(cls, path: Path) -> Session:
        meta = read_meta(path / META_FILE)
        csv_path = path / TELEMETRY_FILE
        notes: list[str] = []
        try:
            raw = csv_path.read_bytes()
        except FileNotFoundError:
            if meta.complete:
                raise SessionError(f"{csv_path}: missing") from None
            raw = b""
        except OSError as e:
            raise SessionError(f"{csv_path}: cannot be read ({e})") from None

        body_bytes, newline, tail = raw.rpartition(b"\n")
        if tail.strip(b"\r\x00 "):
            notes.append(f"{csv_path}: dropped a truncated last line")
        if not newline:
            # Not even a complete header: only a recorder killed in its first instant does that.
            if meta.complete:
                raise SessionError(f"{csv_path}: no complete header line")
            notes.append(f"{csv_path}: no complete header line; read as 0 rows")
            data = _empty_columns(TELEMETRY_COLUMNS)
            return cls._finish(path, meta, TELEMETRY_COLUMNS, data, notes, dropped=True)

        # Invalid bytes only show up in crash garbage; they must fail as a row, not as a file.
        text = body_bytes.decode("utf-8", errors="replace")
        if "\r" in text:
            text = text.replace("\r\n", "\n")
        lines = text.split("\n")
        header = next(csv.reader([lines[0]]), [])
        problem = _header_problem(header)
        if problem is not None:
            raise SessionError(f"{csv_path}: {problem}")
        columns = tuple(header)
        body = lines[1:]
        while body and not body[-1].strip():
            body.pop()  # blank lines at the end are editor noise, not data loss

        dropped = False
        try:
            _check_field_counts(body, columns, csv_path)
            data = _parse_rows(body, columns, csv_path)
        except _BadRow as e:
            if not _damaged_to_end(body, columns, e.index):
                raise SessionError(str(e)) from None
            notes.append(f"dropped {len(body) - e.index} damaged trailing line(s): {e}")
            body = body[: e.index]
            data = _parse_rows(body, columns, csv_path)
            dropped = True

        # A crash can leave the newest rows' images missing; walk back to the first good one.
        images = data["image"]
        listing = listed_frames(path)
        n = len(body)
        with_image = np.flatnonzero(images != "")
        for i in with_image[::-1]:
            rel = str(images[i])
            if not listing.debris(rel) and (
                frame_name(rel) not in listing.regular or jpeg_ok(path / rel)
            ):
                break
            n = int(i)
        if n < len(body):
            notes.append(
                f"{path}: dropped {len(body) - n} trailing row(s) whose image is missing "
                f"or unreadable (from {images[n]})"
            )
            data = {k: v[:n].copy() for k, v in data.items()}
            dropped = True
        # Damage in the middle is not crash debris: keep the rows, but say so and never
        # call the session complete (training takes complete sessions only).
        bad = unusable_frames(data["image"], listing)
        values = _value_damage(csv_path, data)
        damage = ([bad_frames_message(path, bad, data["image"])] if bad.size else []) + values
        if damage:
            notes.extend(damage)
            dropped = True
        session = cls._finish(path, meta, columns, data, notes, dropped)
        session.bad_frames = bad
        session.damage = tuple(damage)
        session.impossible_values = tuple(values)
        return session

    @classmethod
    def _finish(
        cls,
        path: Path,
        meta: SessionMeta,
        columns: tuple[str, ...],
        data: dict[str, np.ndarray],
        notes: list[str],
        dropped: bool,
    ) -> Session:
        n = len(data["frame"])
        complete = meta.complete
        if complete and (dropped or n != meta.frame_count):
            notes.append(
                f"{path / META_FILE}: says complete with {meta.frame_count} frames, "
                f"but {n} rows are readable; treated as incomplete"
            )
            complete = False
        if not complete:
            t = data["t_s"]
            duration = float(t[-1] - t[0] + 1.0 / meta.control_hz) if n else 0.0
            meta = dataclasses.replace(
                meta,
                frame_count=n,
                duration_s=max(0.0, round(duration, 6)),
                complete=False,
                telemetry_only=meta.telemetry_only or not bool(np.any(data["image"] != "")),
            )
        for arr in data.values():
            arr.flags.writeable = False  # columns are shared views; callers copy to modify
        for note in notes:
            log.info("%s", note)
        return cls(path, meta, columns, data, tuple(notes))

    def __len__(self) -> int:
        return len(self._data["frame"])

    def __repr__(self) -> str:
        state = "complete" if self.meta.complete else "incomplete"
        return f"Session({str(self.path)!r}, rows={len(self)}, {state})"

    @property
    def columns(self) -> tuple[str, ...]:
        """The CSV columns in file order (TELEMETRY_COLUMNS, then POLICY_COLUMNS if present)."""
        return self._columns

    @property
    def policy_columns(self) -> bool:
        return POLICY_COLUMNS[0] in self._data

    def column(self, name: str) -> np.ndarray:
        """A read-only array: float64 for numeric columns, str for `image` and `source`."""
        try:
            return self._data[name]
        except KeyError:
            raise KeyError(
                f"{self.path / TELEMETRY_FILE} has no column {name!r}; "
                f"columns: {', '.join(self._columns)}"
            ) from None

    def image_path(self, i: int) -> Path | None:
        """The file of row `i`'s image, or None if that row has none; SessionError if that
        file is missing, a symlink or outside the session's frames folder."""
        i = self._index(i)
        rel = str(self._data["image"][i])
        if not rel:
            return None
        return frame_file(self.path, rel, f"{self.path / TELEMETRY_FILE}: row {i}")

    @property
    def frames_problem(self) -> str | None:
        """One line naming the rows whose frame cannot be read safely, or None."""
        if not self.bad_frames.size:
            return None
        return bad_frames_message(self.path, self.bad_frames, self._data["image"])

    def check_frames(self) -> None:
        """SessionError with `frames_problem`, if any: what an export or a viewer calls
        before it writes anything."""
        problem = self.frames_problem
        if problem is not None:
            raise SessionError(problem)

    def image(self, i: int) -> np.ndarray:
        """Row `i`'s camera image as RGB uint8 (H, W, 3); SessionError if it has none."""
        p = self.image_path(i)
        if p is None:
            frame = int(self._data["frame"][self._index(i)])
            where = self.path / TELEMETRY_FILE
            raise SessionError(f"{where}: row {i} (frame {frame}) has no image")
        try:
            buf = np.fromfile(p, dtype=np.uint8)
        except OSError as e:
            raise SessionError(f"{p}: cannot be read ({e})") from None
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if bgr is None:
            raise SessionError(f"{p}: not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def has_images(self) -> bool:
        """Whether any row has a usable image (False for telemetry-only sessions)."""
        return not self.meta.telemetry_only and bool(np.any(self._data["image"] != ""))

    def training_mask(self) -> np.ndarray:
        """Bool per row: False where `t_s` lies in an excluded range (ends included) or if
        the whole session is excluded. Rows without an image are not masked here."""
        t = self._data["t_s"]
        if self.meta.excluded_all:
            return np.zeros(len(t), dtype=bool)
        mask = np.ones(len(t), dtype=bool)
        for a, b in self.meta.excluded:
            mask &= ~((t >= a) & (t <= b))
        return mask

    def _index(self, i: int) -> int:
        n = len(self)
        i = operator.index(i)
        if not -n <= i < n:
            raise IndexError(f"row {i} out of range for a session of {n} rows")
        return i % n


def _empty_columns(columns: Sequence[str]) -> dict[str, np.ndarray]:
    return {c: np.zeros(0, dtype=str if c in TEXT_COLUMNS else np.float64) for c in columns}


def _line_problem(line: str, columns: tuple[str, ...]) -> str | None:
    cells = line.split(",")
    if len(cells) != len(columns):
        return f"{len(cells)} fields, expected {len(columns)}"
    for c, v in zip(columns, cells, strict=True):
        if c == "source":
            if v not in SOURCES:
                return f"column source: {v!r} is not one of {', '.join(SOURCES)}"
        elif c not in TEXT_COLUMNS:
            try:
                float(v)
            except ValueError:
                return f"column {c}: {v!r} is not a number"
    return None


class _BadRow(SessionError):
    def __init__(self, message: str, index: int) -> None:
        super().__init__(message)
        self.index = index


def _damaged_to_end(body: list[str], columns: tuple[str, ...], first_bad: int) -> bool:
    """Whether every row from `first_bad` on is damaged.

    Damaged rows are only forgiven as a contiguous tail (a crash leaves garbage at the end and
    nowhere else); a bad row followed by a good one is corruption.
    """
    return all(_line_problem(line, columns) is not None for line in body[first_bad:])


def _check_field_counts(body: list[str], columns: tuple[str, ...], csv_path: Path) -> None:
    n_commas = len(columns) - 1
    for i, line in enumerate(body):
        if line.count(",") != n_commas:
            raise _BadRow(f"{csv_path}: line {i + 2}: {_line_problem(line, columns)}", i)


def _parse_rows(body: list[str], columns: tuple[str, ...], csv_path: Path) -> dict[str, np.ndarray]:
    if not body:
        return _empty_columns(columns)
    numeric = [j for j, c in enumerate(columns) if c not in TEXT_COLUMNS]
    textual = [j for j, c in enumerate(columns) if c in TEXT_COLUMNS]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # np.loadtxt has a C parser: 100k rows take a fraction of a second.
            nums = np.loadtxt(
                body, delimiter=",", usecols=numeric, dtype=np.float64, ndmin=2, comments=None
            )
            texts = np.loadtxt(
                body, delimiter=",", usecols=textual, dtype=str, ndmin=2, comments=None
            )
    except ValueError as e:
        for i, line in enumerate(body):
            problem = _line_problem(line, columns)
            if problem is not None:
                raise _BadRow(f"{csv_path}: line {i + 2}: {problem}", i) from None
        raise SessionError(f"{csv_path}: cannot be parsed ({e})") from None
    data: dict[str, np.ndarray] = {}
    for k, j in enumerate(numeric):
        data[columns[j]] = np.ascontiguousarray(nums[:, k])
    for k, j in enumerate(textual):
        data[columns[j]] = np.ascontiguousarray(texts[:, k])
    bad_source = np.flatnonzero(~np.isin(data["source"], SOURCES))
    if bad_source.size:
        i = int(bad_source[0])
        raise _BadRow(
            f"{csv_path}: line {i + 2}: column source: {data['source'][i]!r} "
            f"is not one of {', '.join(SOURCES)}",
            i,
        )
    return data


# ----------------------------------------------------------------------------- listing
