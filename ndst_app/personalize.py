"""Personalize: train one driver's Personalized Block on top of the frozen baseline.

The same function serves `ndst-app personalize` and the app's background job: it reports
through a callback and honours a stop event. The BDM is frozen by construction, since only its
cached outputs and road features (computed once per run) reach the PB's training loop.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from ndst_app.analysis.coverage import coverage_of_sessions
from ndst_app.analysis.metrics import load_session_track, load_session_tracks
from ndst_app.analysis.row_balance import band_ids
from ndst_app.analysis.training_rows import IntentConfig, TrainingRows, training_rows
from ndst_app.data.session import Session, SessionError
from ndst_app.data.training_set import training_sessions  # the rule the app's list shows too
from ndst_app.drivers.envelope import DriverEnvelope
from ndst_app.modelstore import ModelStore
from ndst_app.nn.checkpoint import WEIGHTS_NAME, file_sha256, load_bdm
from ndst_app.nn.dataset import (
    DriveArrays,
    load_drive_arrays,
    require_validation_chunks,
    usable_rows,
)
from ndst_app.nn.fit import budget_train_config
from ndst_app.nn.preprocess import ActionScale
from ndst_app.nn.stopping import StopEvent, Stopped, check_stop
from ndst_app.nn.train import Progress, compute_features, train_pb
from ndst_app.personalize_config import PersonalizeConfig
from ndst_app.row_windows import runs_of_picks
from ndst_app.sim.lookahead import LookaheadConfig, curvature_lookahead
from ndst_app.sim.track import Track
from ndst_app.version import code_version

# Frames per BDM forward while caching features: a stop waits for at most one such batch, and
# a small batch costs no throughput on one thread.
FEATURE_BATCH = 64


def _pb_scale(bdm_scale: ActionScale, longitudinal: float) -> ActionScale:
    """The PB's target scale (stored in its card; driving unscales with it)."""
    return replace(
        bdm_scale,
        throttle=bdm_scale.throttle * longitudinal,
        brake=bdm_scale.brake * longitudinal,
    )


def lookahead_config(
    cfg: PersonalizeConfig, envelope: DriverEnvelope | None
) -> LookaheadConfig | None:
    """The PB's look-ahead input as this recipe asks (None: no look-ahead)."""
    if not cfg.lookahead:
        return None
    if cfg.lookahead_braking_frac <= 0 or envelope is None:
        return LookaheadConfig()
    # Not below 1 m/s^2, the envelope's own floor for planned braking: a take with hardly any
    # braking must not blind the input to every curve.
    decel = max(1.0, cfg.lookahead_braking_frac * envelope.decel_mps2)
    return LookaheadConfig(braking_decel_mps2=round(decel, 3))


def lookahead_inputs(
    sessions: Sequence[Session],
    rows: Sequence[int],
    stations_m: np.ndarray,
    cfg: LookaheadConfig,
    speeds_mps: np.ndarray | None = None,
) -> np.ndarray:
    """The look-ahead input of every training row, from each session's track, stations and
    (when the config reads only the road within braking) speeds.

    `rows[i]` consecutive rows of `stations_m` belong to `sessions[i]` (DriveArrays order).
    A session whose track does not load is an error: its rows would have no road ahead.
    """
    out = np.empty((len(stations_m), cfg.size), dtype=np.float32)
    start = 0
    for session, n in zip(sessions, rows, strict=True):
        track = load_session_track(session)
        if track is None and n:
            raise SessionError(
                f"session {session.meta.session_id}: its track {session.meta.track!r} does not "
                "load, so the look-ahead input cannot be computed (personalize without it)"
            )
        if n:
            speeds = None if speeds_mps is None else speeds_mps[start : start + n]
            out[start : start + n] = curvature_lookahead(
                track, stations_m[start : start + n], cfg, speeds
            )
        start += n
    return out


def situation_bands(
    sessions: Sequence[Session],
    arrays: DriveArrays,
    ahead: np.ndarray | None,
    ahead_cfg: LookaheadConfig | None,
) -> np.ndarray:
    """The situation band of every training row (analysis/row_balance.py), from the labels
    already in `arrays`. The road ahead is the look-ahead input's first 200 m when there is
    one, else the same from each session's track (a track that does not load: straight)."""
    near = LookaheadConfig(horizon_m=200.0)
    if ahead is not None and ahead_cfg is not None:
        bins = max(1, int(round(near.horizon_m / ahead_cfg.bin_m)))
        curvature = ahead[:, :bins].max(axis=1) / ahead_cfg.curvature_scale_m
    else:
        curvature = np.zeros(len(arrays))
        start = 0
        for session, n in zip(sessions, arrays.session_rows, strict=True):
            track = load_session_track(session)
            if track is not None and n:
                rows = curvature_lookahead(track, arrays.stations_m[start : start + n], near)
                curvature[start : start + n] = rows.max(axis=1) / near.curvature_scale_m
            start += n
    pedal = arrays.actions[:, 1] - arrays.actions[:, 2]
    return band_ids(arrays.speeds_mps, pedal, curvature)


def training_picks(
    usable: Sequence[np.ndarray], parts: Sequence[TrainingRows], leave_out_excursions: bool
) -> list[np.ndarray]:
    """The rows each session trains on: its usable rows (`nn.dataset.usable_rows`: not
    excluded, with a frame), less the rows of its excursions off the road when the recipe
    leaves them out."""
    if not leave_out_excursions:
        return list(usable)
    return [r[~p.excursions[r]] for r, p in zip(usable, parts, strict=True)]


def apply_training_rows(
    sessions: Sequence[Session],
    arrays: DriveArrays,
    cfg: PersonalizeConfig,
    parts: Sequence[TrainingRows],
    picks: Sequence[np.ndarray],
) -> tuple[DriverEnvelope | None, int]:
    """Put the intended labels and the targets as asked into `arrays` (in place), from each
    session's `parts` at its `picks` (the rows `arrays` holds); the driver's envelope (None
    unless cfg.envelope) and how many rows were a wait under a target > 0."""

    def cat(values: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(values) if values else np.empty(0)

    arrays.actions[:, 1] = cat([p.throttle[r] for p, r in zip(parts, picks, strict=True)])
    arrays.actions[:, 2] = cat([p.brake[r] for p, r in zip(parts, picks, strict=True)])
    arrays.target_speeds_mps[:] = cat([p.target_mps[r] for p, r in zip(parts, picks, strict=True)])
    waits = int(sum(np.count_nonzero(p.waits[r]) for p, r in zip(parts, picks, strict=True)))
    if not cfg.envelope:
        return None, waits

    return measured_envelope(sessions, parts, picks), waits


def measured_envelope(
    sessions: Sequence[Session],
    parts: Sequence[TrainingRows] | None = None,
    picks: Sequence[np.ndarray] | None = None,
) -> DriverEnvelope:
    """The driver's envelope from the usable rows of their sessions, as the recorded columns
    say (the applied speeds and targets, not the training labels); the taught ranges from the
    targets the PB trains on."""
    parts = parts if parts is not None else [training_rows(s, IntentConfig()) for s in sessions]
    if picks is None:
        usable = [usable_rows(s) for s in sessions]
        picks = training_picks(usable, parts, PersonalizeConfig().leave_out_excursions)

    def cat(values: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(values) if values else np.empty(0)

    def col(name: str) -> np.ndarray:
        return cat([s.column(name)[r] for s, r in zip(sessions, picks, strict=True)])

    taught = cat([p.target_mps[r] for p, r in zip(parts, picks, strict=True)])
    speed, target, ax = col("speed_mps"), col("target_speed_mps"), col("ax_mps2")
    runs = runs_of_picks(picks)
    envelope = DriverEnvelope.measure(
        speed,
        target,
        ax,
        col("ay_mps2"),
        cat([p.curvature_per_m[r] for p, r in zip(parts, picks, strict=True)]),
        taught_target_mps=taught,
        runs=runs,
    )
    # The own level and the progress pedal need the road ahead of each row, so the curve
    # bounds come first; the aimed speed and the progress pedal count from the own level, so
    # that comes next.
    tracks = load_session_tracks(sessions)
    clear = cat(
        [
            clear_road_rows(envelope, s, r, tracks[s.meta.track])
            for s, r in zip(sessions, picks, strict=True)
        ]
    )
    envelope = envelope.with_own_offset(speed, target, ax, clear, runs)
    # The level a cut-short fastest stretch was heading for raises the top speed, and so the
    # speeds the progress pedal counts as far below.
    envelope = envelope.with_aim(speed, target, ax, runs)
    # The approach counts from the level it is headed for, so after both.
    envelope = envelope.with_approach(speed, target, ax, clear, runs)
    return envelope.with_progress(
        speed,
        taught,
        cat([(p.throttle - p.brake)[r] for p, r in zip(parts, picks, strict=True)]),
        clear,
    )


def clear_road_rows(
    envelope: DriverEnvelope, session: Session, rows: np.ndarray, track: Track | None
) -> np.ndarray:
    """The envelope's clear-road bound (`DriverEnvelope.clear_road_mps`) at the session's
    `rows` on its own `track`; -inf where the road ahead is unknown (None: the track did not
    load), so none counts."""
    out = np.full(len(rows), -np.inf)
    if track is None:
        return out
    station = session.column("station_m")[rows]
    speed = session.column("speed_mps")[rows]
    target = session.column("target_speed_mps")[rows]
    for i, (s, v, t) in enumerate(zip(station, speed, target, strict=True)):
        if np.isfinite(s) and np.isfinite(v) and np.isfinite(t):
            out[i] = envelope.clear_road_mps(track, float(s), float(v), float(t))
    return out


def personalize(
    driver: str,
    sessions_dir: Path,
    models_dir: Path,
    cfg: PersonalizeConfig | None = None,
    session_ids: Sequence[str] | None = None,
    progress: Callable[[Progress], None] | None = None,
    stop: StopEvent | None = None,
    log: Callable[[str], None] = print,
    model_id: str | None = None,
) -> dict[str, Any]:
    """Train and save `models/personal/<driver>/<id>/`; returns the result with `model_dir`
    and `stages`, the wall seconds of each stage (what `ndst-app bench --personalize` shows).

    `stop` is polled per batch in every stage (decoding, feature caching, training); a stopped
    run returns `stopped: True` and `model_dir: None` and leaves no folder it created."""
    try:
        return _personalize(
            driver, sessions_dir, models_dir, cfg, session_ids, progress, stop, log, model_id
        )
    except Stopped as e:
        log(str(e))
        return {"stopped": True, "model_dir": None, "model_path": None, "epochs_done": 0}


def _personalize(
    driver: str,
    sessions_dir: Path,
    models_dir: Path,
    cfg: PersonalizeConfig | None,
    session_ids: Sequence[str] | None,
    progress: Callable[[Progress], None] | None,
    stop: StopEvent | None,
    log: Callable[[str], None],
    model_id: str | None,
) -> dict[str, Any]:
    cfg = cfg or PersonalizeConfig()
    check_stop(stop, "starting")
    start = mark = time.perf_counter()
    stages: dict[str, float] = {}

    def stage(name: str) -> None:
        nonlocal mark
        now = time.perf_counter()
        stages[name] = now - mark
        mark = now

    store = ModelStore(models_dir)
    # The app claims its id (an empty folder) when the job starts; a model is never
    # overwritten, and this is checked before the minute of feature caching.
    given_dir = store.unclaimed(driver, model_id) if model_id is not None else None
    sessions, skipped = training_sessions(sessions_dir, driver, session_ids)
    for line in skipped:
        log(f"left out {line}")
    if not sessions:
        raise SessionError(
            f"driver '{driver}' has no usable session in {sessions_dir} "
            "(record one first; telemetry-only, incomplete and excluded sessions do not count)"
        )
    if cfg.lookahead:
        # Checked before the minute of feature caching, which would otherwise be lost.
        lost = [s.meta.session_id for s in sessions if load_session_track(s) is None]
        if lost:
            raise SessionError(
                f"--lookahead needs each session's track, and these do not load: {', '.join(lost)}"
            )
    parts = [training_rows(s, cfg.intent) for s in sessions]
    # Coverage counts the rows training uses: without the excursions it leaves out.
    coverage = coverage_of_sessions(
        sessions, left_out=[p.excursions for p in parts] if cfg.leave_out_excursions else None
    )
    log(coverage.table())
    if not coverage.ok():
        log("warning: the data cannot teach these situations: " + "; ".join(coverage.gaps))

    stage("sessions_s")
    check_stop(stop, "reading the sessions")
    bdm_path = store.baseline
    bdm, bdm_card = load_bdm(bdm_path)
    bdm_sha = file_sha256(bdm_path / "model.pt")
    from ndst_app.nn.preprocess import InputConfig

    input_cfg = InputConfig.from_dict(bdm_card["input_config"])
    stage("baseline_s")

    def decoded(done: int, total: int) -> None:
        if progress is not None:
            rate = done / max(time.perf_counter() - mark, 1e-9)
            progress(Progress("decode", 0, 0, done, total, None, None, None, rate, None))

    usable = [usable_rows(s) for s in sessions]
    picks = training_picks(usable, parts, cfg.leave_out_excursions)
    left = [len(u) - len(r) for u, r in zip(usable, picks, strict=True)]
    excursions = sum(left)
    excursion_s = sum(n / s.meta.control_hz for s, n in zip(sessions, left, strict=True))
    arrays = load_drive_arrays(
        [s.path for s in sessions], input_cfg, cfg.chunk_s, cfg.threads, decoded, stop, picks
    )
    require_validation_chunks(arrays, cfg.chunk_s)  # before the minute of feature caching
    stage("decode_s")
    left_out = {Path(k).name: v for k, v in arrays.left_out.items() if v}
    if left_out:
        log(f"rows left out (excluded ranges, excursions off the road or no image): {left_out}")
    if excursions:
        log(
            f"{excursions} rows of excursions off the road (with "
            f"{cfg.intent.excursion_before_s:g} s before and {cfg.intent.excursion_after_s:g} s "
            "after) are left out of training and the envelope"
        )
    log(f"{len(arrays)} samples from {len(sessions)} session(s)")
    envelope, waits = apply_training_rows(sessions, arrays, cfg, parts, picks)
    if cfg.pedal_window_s > 0:
        log(f"labels: the intended pedal, averaged over {cfg.pedal_window_s:g} s")
    if waits:
        log(f"{waits} rows of the driver's own stops train with target 0")
    if envelope is not None:
        log(f"envelope: {envelope.describe()}")

    import torch

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        bdm_actions, features = compute_features(
            bdm, arrays.images, arrays.speeds_mps, FEATURE_BATCH, progress=progress, stop=stop
        )
    finally:
        torch.set_num_threads(previous_threads)
    del arrays.images  # 40 KB a frame; the features are all the PB needs from here on
    stage("features_s")
    ahead_cfg = lookahead_config(cfg, envelope)
    ahead = None
    if ahead_cfg is not None:
        ahead = lookahead_inputs(
            sessions, arrays.session_rows, arrays.stations_m, ahead_cfg, arrays.speeds_mps
        )
        log(f"look-ahead input: {ahead_cfg.size} bins of {ahead_cfg.bin_m:g} m (an option)")
        if ahead_cfg.braking_decel_mps2 > 0:
            log(f"  read within braking at {ahead_cfg.braking_decel_mps2:.2f} m/s^2")
    bands = None
    if cfg.balance_strength > 0:
        bands = situation_bands(sessions, arrays, ahead, ahead_cfg)
        log(f"rare situations weigh more: balance strength {cfg.balance_strength:g} (an option)")
    stage("lookahead_s")
    check_stop(stop, "computing the look-ahead input")

    out_dir = store.claim(driver) if given_dir is None else given_dir
    # A PB's optimiser state is 45 MB and the run takes a minute: not resumable.
    train_cfg = budget_train_config(cfg, resumable=False)
    card_extra = {
        "driver": driver,
        "input_config": bdm_card["input_config"],
        "training_data": {
            "sessions": [s.meta.session_id for s in sessions],
            "tracks": sorted({s.meta.track for s in sessions}),
            "samples": int(len(bdm_actions)),
            "left_out_rows": left_out,
            "skipped_sessions": skipped,
        },
        "coverage": coverage.to_dict(),
        "personalize_config": asdict(cfg),
        "lookahead": ahead_cfg.to_dict() if ahead_cfg is not None else None,
        "envelope": envelope.to_dict() if envelope is not None else None,
        "labels": {
            "pedal_window_s": cfg.pedal_window_s,
            "wait_rows_target_zero": waits,
            "excursion_rows_left_out": excursions,
        },
        "code_version": code_version(),
    }
    # Write, then publish: the PB is trained in a hidden folder and its files move into the
    # model's folder only once the whole recipe is done. An interrupted, stopped or failed run
    # publishes nothing, so the driver's newest model stays the previous complete one.
    try:
        work = store.start_training(out_dir)  # names this process: see ModelStore
    except BaseException:
        if given_dir is None:
            _remove_empty(out_dir, store.driver_dir(driver))  # the id this run claimed
        raise
    try:
        result = train_pb(
            features,
            bdm_actions,
            arrays.speeds_mps,
            arrays.target_speeds_mps,
            arrays.actions,
            arrays.groups,
            train_cfg,
            work,
            _pb_scale(ActionScale.from_dict(bdm_card["action_scale"]), cfg.longitudinal_scale),
            bdm_sha,
            progress=progress,
            stop=stop,
            card_extra=card_extra,
            head_refit=cfg.head_refit,
            lookahead=ahead,
            retrain_all_rows=cfg.retrain_all_rows,
            bands=bands,
            balance_strength=cfg.balance_strength,
            road_dropout=cfg.road_dropout,
            saturation=cfg.saturation,
        )
        publish_model(work, out_dir, result)
        if not result.get("model_path") and given_dir is None:
            # A stopped run: no empty id folder stays.
            _remove_empty(out_dir, store.driver_dir(driver))
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        if given_dir is None:
            _remove_empty(out_dir, store.driver_dir(driver))  # the id this run claimed, still empty
        raise
    stage("train_pb_s")
    result["stages"] = {**stages, **result.get("stages", {}), "total_s": mark - start}
    result["model_dir"] = str(out_dir) if result.get("model_path") else None
    result["coverage"] = coverage.to_dict()
    result["envelope"] = envelope.to_dict() if envelope is not None else None
    result["excursion_s_left_out"] = excursion_s
    return result


def _remove_empty(*folders: Path) -> None:
    """Remove each folder in turn while it is empty (an id, then its driver's folder)."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return


def publish_model(work: Path, out_dir: Path, result: dict[str, Any]) -> None:
    """Move a finished PB from `work` into `out_dir`, the card last (a folder with a card is
    a model); a stopped run publishes nothing. `result["model_path"]` follows the files."""
    if result.get("stopped") or not result.get("model_path"):
        shutil.rmtree(work, ignore_errors=True)
        result["model_path"] = None
        return
    ModelStore.publish(work, out_dir)
    result["model_path"] = str(out_dir / WEIGHTS_NAME)
