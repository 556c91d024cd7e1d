"""Export sessions as a LeRobotDataset-style folder (the v2.1 layout), for the tools that read
LeRobot datasets (LeRobot itself, the Rerun viewer, Hugging Face's dataset tools).

```
OUT/meta/info.json             codebase_version v2.1, fps, features, path templates
OUT/meta/episodes.jsonl        {"episode_index", "tasks", "length"} per episode
OUT/meta/tasks.jsonl           {"task_index", "task"}: one task per driver by default
OUT/meta/episodes_stats.jsonl  per-episode min/max/mean/std/count of every feature
OUT/meta/stats.json            the same over the whole dataset
OUT/meta/ndst_sources.jsonl    which session and time range each episode came from
OUT/data/chunk-000/episode_000000.parquet
OUT/images/observation.images.front/episode_000000/frame_000000.jpg
```

LeRobot normally stores camera streams as MP4 videos (`dtype: "video"`); this export keeps
the session's JPEG frames as they are (`dtype: "image"`), embedded in the parquet files the
way LeRobot's own image datasets are (struct of `bytes` and `path`) and also as files. An
episode is an unbroken stretch of rows that training would use: excluded time ranges split a
session into several episodes, wholly excluded sessions are left out (unless asked).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ndst_app.data.publish import check_new_out, publishing
from ndst_app.data.session import POLICY_COLUMNS, Session
from ndst_app.interop import InteropError
from ndst_app.interop.lerobot_stats import aggregate, image_stats, stats

__all__ = [
    "ACTION_NAMES",
    "CODEBASE_VERSION",
    "IMAGE_KEY",
    "IMAGE_MODES",
    "STATE_NAMES",
    "LeRobotExport",
    "export_lerobot",
]

CODEBASE_VERSION = "v2.1"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
IMAGE_PATH = "images/{image_key}/episode_{episode_index:06d}/frame_{frame_index:06d}.jpg"
IMAGE_KEY = "observation.images.front"
ROBOT_TYPE = "ndst_sim_car"
STATE_NAMES: tuple[str, ...] = (
    "speed_mps",
    "target_speed_mps",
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
)
ACTION_NAMES: tuple[str, ...] = ("steering", "throttle", "brake")
IMAGE_MODES: tuple[str, ...] = ("both", "embedded", "files")
# LeRobot's default tolerance when it checks that timestamps step by 1/fps.
_LEROBOT_TOLERANCE_S = 1e-4


@dataclass(frozen=True)
class LeRobotExport:
    """What `export_lerobot` wrote."""

    out_dir: Path
    episodes: int
    frames: int
    fps: int
    features: tuple[str, ...]
    notes: tuple[str, ...]

    def report(self) -> list[str]:
        lines = [
            f"wrote {self.episodes} episode(s), {self.frames} frames at {self.fps} fps "
            f"(LeRobotDataset {CODEBASE_VERSION} layout) to {self.out_dir}",
            "features: " + ", ".join(self.features),
        ]
        return lines + [f"note: {n}" for n in self.notes]


@dataclass
class _Episode:
    session: Session
    rows: np.ndarray
    task: str


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """The unbroken stretches of True in `mask`, as row indices."""
    idx = np.flatnonzero(mask)
    if not idx.size:
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    return np.split(idx, breaks)


def _hf_value(dtype: str) -> dict[str, str]:
    return {"dtype": dtype, "_type": "Value"}


def _write_jsonl(path: Path, items: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(i, allow_nan=False) + "\n" for i in items), encoding="utf-8")


def export_lerobot(
    session_paths: Sequence[Path | str],
    out_dir: Path | str,
    task: str | None = None,
    include_excluded: bool = False,
    images: str = "both",
    progress: Callable[[int, int], None] | None = None,
) -> LeRobotExport:
    """Write the sessions as a LeRobotDataset v2.1-style folder `out_dir` (new or empty).

    `task`: the task text of every episode (default "drive in the style of DRIVER", one task
    per driver). `include_excluded`: keep excluded ranges and sessions. `images`: "both"
    (embedded in the parquet and as files), "embedded" or "files".
    """
    import pyarrow as pa

    if images not in IMAGE_MODES:
        raise InteropError(f"unknown image mode {images!r}: use {', '.join(IMAGE_MODES)}")
    if not session_paths:
        raise InteropError("no sessions to export")
    out = Path(out_dir)
    check_new_out(out)
    sessions = [Session.open(p) for p in session_paths]
    notes: list[str] = []

    rates = sorted({round(s.meta.control_hz, 6) for s in sessions})
    if len(rates) > 1:
        raise InteropError(
            f"the sessions have different rates ({', '.join(f'{r:g} Hz' for r in rates)}): a "
            "LeRobot dataset has one fps, export them separately"
        )
    fps = max(1, round(rates[0]))
    if abs(rates[0] - fps) > 1e-6:
        notes.append(f"rate {rates[0]:.3f} Hz written as fps {fps} (LeRobot wants an integer)")

    with_images = [s.has_images() for s in sessions]
    if any(with_images) and not all(with_images):
        names = [s.meta.session_id for s, w in zip(sessions, with_images, strict=True) if not w]
        raise InteropError(
            f"telemetry-only session(s) {', '.join(names)} cannot share a dataset with camera "
            "frames: export them separately"
        )
    has_images = all(with_images)
    if has_images:
        for s in sessions:
            s.check_frames()
    policy = all(s.policy_columns for s in sessions)

    episodes: list[_Episode] = []
    for s in sessions:
        label = f"{s.meta.driver}/{s.meta.session_id}"
        if s.meta.excluded_all and not include_excluded:
            notes.append(f"left out {label}: excluded from training")
            continue
        mask = np.ones(len(s), dtype=bool) if include_excluded else s.training_mask()
        if has_images:
            mask &= s.column("image") != ""
        left = int(len(s) - mask.sum())
        if left:
            notes.append(f"{label}: {left} row(s) left out (excluded ranges or no image)")
        for rows in _runs(mask):
            episodes.append(_Episode(s, rows, task or f"drive in the style of {s.meta.driver}"))
    if not episodes:
        raise InteropError(
            "nothing to export: every row is excluded (--include-excluded keeps them)"
        )

    required = ("t_s", *ACTION_NAMES, *(POLICY_COLUMNS if policy else ()))
    for e in episodes:
        _check_finite(e, required)

    # A feature must mean the same in every episode; an unknown one (NaN) is left out.
    state_names = []
    for name in STATE_NAMES:
        finite = all(np.isfinite(e.session.column(name)[e.rows]).all() for e in episodes)
        if finite:
            state_names.append(name)
        else:
            notes.append(f"observation.state leaves out {name}: unknown (NaN) in some rows")
    for e in episodes:
        _check_magnitude(e, state_names)

    image_shape: tuple[int, int, int] | None = None
    if has_images:
        shapes = {e.session.image(int(e.rows[0])).shape for e in episodes}
        if len(shapes) > 1:
            raise InteropError(f"the sessions' frames differ in size {sorted(shapes)}")
        image_shape = shapes.pop()

    features: dict[str, dict[str, Any]] = {
        "observation.state": {
            "dtype": "float32",
            "shape": [len(state_names)],
            "names": state_names,
        },
        "action": {"dtype": "float32", "shape": [3], "names": list(ACTION_NAMES)},
    }
    if policy:
        for who in ("bdm", "pb"):
            features[f"{who}.action"] = {
                "dtype": "float32",
                "shape": [3],
                "names": list(ACTION_NAMES),
            }
        features["pb.weight"] = {"dtype": "float32", "shape": [1], "names": None}
    if image_shape is not None:
        features[IMAGE_KEY] = {
            "dtype": "image",
            "shape": list(image_shape),
            "names": ["height", "width", "channel"],
        }
    for key, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}

    # The Hugging Face `datasets` schema, so that `datasets` (and LeRobot through it) decodes
    # the image column as images rather than as a plain struct.
    hf: dict[str, Any] = {}
    arrow_fields = []
    for key, ft in features.items():
        if ft["dtype"] == "image":
            hf[key] = {"_type": "Image"}
            arrow_fields.append(
                pa.field(key, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
            )
        elif ft["shape"] == [1]:
            hf[key] = _hf_value(ft["dtype"])
            arrow_fields.append(pa.field(key, pa.from_numpy_dtype(np.dtype(ft["dtype"]))))
        else:
            n = ft["shape"][0]
            hf[key] = {"feature": _hf_value(ft["dtype"]), "length": n, "_type": "Sequence"}
            arrow_fields.append(pa.field(key, pa.list_(pa.float32(), n)))
    schema = pa.schema(
        arrow_fields, metadata={"huggingface": json.dumps({"info": {"features": hf}})}
    )

    tasks: dict[str, int] = {}
    for e in episodes:
        tasks.setdefault(e.task, len(tasks))

    # Written under a temporary name and renamed when complete: a half-written dataset would
    # look complete to a reader that trusts info.json.
    with publishing(out) as tmp:
        result = _write_dataset(
            tmp,
            episodes,
            features,
            schema,
            state_names,
            policy,
            image_shape,
            images,
            tasks,
            fps,
            notes,
            progress,
        )
    return dataclasses.replace(result, out_dir=out)


def _check_finite(episode: _Episode, columns: Sequence[str]) -> None:
    """InteropError naming the file, column and row of the first NaN or infinite value: the
    dataset's statistics would otherwise fail deep in JSON with no file named."""
    s = episode.session
    for name in columns:
        values = s.column(name)[episode.rows]
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            row = int(episode.rows[bad[0]])
            raise InteropError(
                f"{s.path / 'telemetry.csv'}: column {name} is {values[bad[0]]} at row {row} "
                f"({bad.size} row(s) not finite): fix or exclude them before exporting"
            )


# Beyond what a session can hold (data/session.py calls larger values impossible), and where
# the dataset's variance would overflow into JSON that names no file.
_MAX_ABS_VALUE = 1e7


def _check_magnitude(episode: _Episode, columns: Sequence[str]) -> None:
    s = episode.session
    for name in columns:
        values = s.column(name)[episode.rows]
        bad = np.flatnonzero(np.abs(values) > _MAX_ABS_VALUE)
        if bad.size:
            raise InteropError(
                f"{s.path / 'telemetry.csv'}: column {name} is {values[bad[0]]:g} at row "
                f"{int(episode.rows[bad[0]])}, beyond +-{_MAX_ABS_VALUE:g}: not a measurement"
            )


def _write_dataset(
    out: Path,
    episodes: list[_Episode],
    features: dict[str, dict[str, Any]],
    schema: Any,
    state_names: list[str],
    policy: bool,
    image_shape: tuple[int, int, int] | None,
    images: str,
    tasks: dict[str, int],
    fps: int,
    notes: list[str],
    progress: Callable[[int, int], None] | None,
) -> LeRobotExport:
    import pyarrow as pa
    import pyarrow.parquet as pq

    (out / "meta").mkdir()
    episode_lines, stats_lines, source_lines, all_stats = [], [], [], []
    index = 0
    total = sum(len(e.rows) for e in episodes)
    irregular = 0
    for ep, e in enumerate(episodes):
        s, rows, n = e.session, e.rows, len(e.rows)
        t = s.column("t_s")[rows]
        timestamp = (t - t[0]).astype(np.float32)
        if n > 1 and np.abs(np.diff(t) - 1.0 / fps).max() > _LEROBOT_TOLERANCE_S:
            irregular += 1
        state = np.stack([s.column(c)[rows] for c in state_names], 1).astype(np.float32)
        action = np.stack([s.column(c)[rows] for c in ACTION_NAMES], 1).astype(np.float32)
        columns: dict[str, Any] = {
            "observation.state": state,
            "action": action,
        }
        if policy:
            for who in ("bdm", "pb"):
                columns[f"{who}.action"] = np.stack(
                    [s.column(f"{who}_{c}")[rows] for c in ACTION_NAMES], 1
                ).astype(np.float32)
            columns["pb.weight"] = s.column("pb_weight")[rows].astype(np.float32)
        chunk = ep // CHUNKS_SIZE
        jpegs: list[bytes] = []
        if image_shape is not None:
            paths = []
            for k, i in enumerate(rows):
                src = s.image_path(int(i))
                assert src is not None  # rows without an image were masked out above
                data = src.read_bytes()
                jpegs.append(data)
                rel = IMAGE_PATH.format(image_key=IMAGE_KEY, episode_index=ep, frame_index=k)
                if images != "embedded":
                    (out / rel).parent.mkdir(parents=True, exist_ok=True)
                    (out / rel).write_bytes(data)
                # Embedded images keep only their file name, as LeRobot's own embedding does.
                paths.append(Path(rel).name if images != "files" else rel)
            columns[IMAGE_KEY] = pa.array(
                [
                    {"bytes": b if images != "files" else None, "path": p}
                    for b, p in zip(jpegs, paths, strict=True)
                ],
                type=schema.field(IMAGE_KEY).type,
            )
        columns["timestamp"] = timestamp
        columns["frame_index"] = np.arange(n, dtype=np.int64)
        columns["episode_index"] = np.full(n, ep, dtype=np.int64)
        columns["index"] = np.arange(index, index + n, dtype=np.int64)
        columns["task_index"] = np.full(n, tasks[e.task], dtype=np.int64)

        arrays = []
        for f in schema:
            v = columns[f.name]
            if isinstance(v, pa.Array):
                arrays.append(v)
            elif v.ndim == 2:
                flat = pa.array(v.reshape(-1), type=pa.float32())
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, v.shape[1]))
            else:
                arrays.append(pa.array(v, type=f.type))
        path = out / DATA_PATH.format(episode_chunk=chunk, episode_index=ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_arrays(arrays, schema=schema), path)

        ep_stats: dict[str, dict[str, list[Any]]] = {}
        for key, v in columns.items():
            if key == IMAGE_KEY:
                ep_stats[key] = image_stats(jpegs)
            else:
                ep_stats[key] = stats(np.asarray(v))
        all_stats.append(ep_stats)
        episode_lines.append({"episode_index": ep, "tasks": [e.task], "length": n})
        stats_lines.append({"episode_index": ep, "stats": ep_stats})
        source_lines.append(
            {
                "episode_index": ep,
                "driver": s.meta.driver,
                "session_id": s.meta.session_id,
                "track": s.meta.track,
                "source": s.meta.source,
                "from_s": float(t[0]),
                "to_s": float(t[-1]),
                "first_frame": int(s.column("frame")[rows[0]]),
            }
        )
        index += n
        if progress is not None:
            progress(index, total)
    if irregular:
        notes.append(
            f"{irregular} episode(s) have timestamps that do not step by 1/fps: LeRobot's "
            f"timestamp check (tolerance_s={_LEROBOT_TOLERANCE_S:g}) will refuse them"
        )

    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": len(episodes),
        "total_frames": index,
        "total_tasks": len(tasks),
        "total_videos": 0,
        "total_chunks": math.ceil(len(episodes) / CHUNKS_SIZE),
        "chunks_size": CHUNKS_SIZE,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }
    meta = out / "meta"
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n", encoding="utf-8")
    _write_jsonl(meta / "episodes.jsonl", episode_lines)
    _write_jsonl(meta / "tasks.jsonl", [{"task_index": i, "task": k} for k, i in tasks.items()])
    _write_jsonl(meta / "episodes_stats.jsonl", stats_lines)
    _write_jsonl(meta / "ndst_sources.jsonl", source_lines)
    (meta / "stats.json").write_text(
        json.dumps(aggregate(all_stats), indent=4) + "\n", encoding="utf-8"
    )
    return LeRobotExport(out, len(episodes), index, fps, tuple(features), tuple(notes))
