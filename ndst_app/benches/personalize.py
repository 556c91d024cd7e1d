"""`personalize` end to end on a 5-minute take, per torch thread count (figures)."""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

# The recipe the app is about to make its default; the bench times what a user will wait for.
BENCH_RECIPE: dict[str, Any] = {"lookahead": True, "retrain_all_rows": True}
TAKE_S = 300.0  # a 5-minute take, 6000 samples at 20 Hz


def record_take(sessions_dir: Path, driver: str = "bench", seconds: float = TAKE_S) -> Path:
    """Record a scripted take (style B, random target speeds) like a user's; -> its folder."""
    from ndst_app.workflows.drive import DriveConfig, drive

    cfg = DriveConfig(
        track="circuit-train",
        policy="scripted:style-b",
        out_dir=Path(sessions_dir),
        label=driver,
        duration_s=seconds,
        target_profile="random:1",
    )
    return drive(cfg).path


def personalize_figures(threads: int, result: dict[str, Any], wall_s: float) -> dict[str, float]:
    """One personalize run as flat bench figures: wall seconds per stage, samples, epochs."""
    p = f"personalize_{threads}thread"
    first = result.get("retrain_all_rows") or {}
    figures = {f"{p}_wall_s": wall_s}
    figures |= {f"{p}_{k}": float(v) for k, v in result["stages"].items()}
    figures |= {
        f"{p}_samples": float(result["n_train"] + (0 if first else result["n_val"])),
        f"{p}_epochs": float(first.get("epochs_done", 0) + result["epochs_done"]),
        f"{p}_train_samples_per_s": float(result["samples_per_s"]),
    }
    return figures


def bench_personalize(
    models_dir: str | Path, take: str | Path | None = None, threads: Sequence[int] = (1, 2)
) -> dict[str, float]:
    """`personalize()` end to end on a 5-minute take with BENCH_RECIPE, per torch thread count.

    take: a session folder (SESSIONS/DRIVER/ID); without one a take is recorded in a temporary
    folder first (about 2 minutes, not timed). Models are written to a temporary copy of
    MODELS/baseline, so nothing is added to MODELS. Keys: personalize_<n>thread_<stage>_s.
    """
    from ndst_app.personalize_config import PersonalizeConfig
    from ndst_app.policies import baseline_dir
    from ndst_app.workflows.personalize import PersonalizeJob, personalize

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        path = Path(take) if take is not None else record_take(work / "sessions")
        if not (path / "meta.json").is_file():
            raise ValueError(f"bench: {path} is not a session folder (SESSIONS/DRIVER/ID)")
        models = work / "models"
        shutil.copytree(baseline_dir(Path(models_dir)), baseline_dir(models))
        results: dict[str, float] = {}
        for n in threads:
            cfg = replace(PersonalizeConfig(), **BENCH_RECIPE, threads=n)
            job = PersonalizeJob(path.parent.name, path.parent.parent, models, (path.name,), cfg)
            t0 = time.perf_counter()
            result = asdict(personalize(job, log=lambda m: None))
            results |= personalize_figures(n, result, time.perf_counter() - t0)
    return results
