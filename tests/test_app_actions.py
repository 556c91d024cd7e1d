"""The logic behind the app's actions, without a server: stats as rates, the Personalize job's
progress, ETA, cancel and clean-up, stopping per batch, and the cleaning timeline."""

import threading
from dataclasses import asdict

import numpy as np
import pytest

from ndst_app.app import training as tr
from ndst_app.app.jobs import (
    DECODE_SHARE,
    FEATURES_SHARE,
    FIRST_RUN_SHARE,
    JobState,
    PersonalizeJob,
    progress_fraction,
    whole_job_eta_s,
)
from ndst_app.app.stats import LoopStats
from ndst_app.app.texts import stats_markdown
from ndst_app.app.timeline import TakeTimeline, describe, plot_data
from ndst_app.interop.cleaning import ExclusionState
from ndst_app.nn.stopping import Stopped
from ndst_app.personalize_config import PersonalizeConfig


def test_stats_are_rates_over_the_recent_window():
    s = LoopStats()
    # 30 s at 20 Hz: 50 ms steps, except the first 20 s held 200 ms stalls every second.
    t = 0.0
    for k in range(600):
        period = 200.0 if (t < 20.0 and k % 20 == 0) else 50.0
        s.add_step(t, period, 10.0)
        if period > 100.0:
            s.add_behind(t)
        if k % 20 == 0:
            s.add_plot_count(t, int(t * 12))  # 12 plot updates a second
        t += 0.05
    r = s.rates(t)
    # Only the last 10 s count: the stalls are older, so p99 is the plain 50 ms.
    assert r.steps == pytest.approx(200, abs=1)
    assert r.period_ms_p50 == r.period_ms_p99 == 50.0
    # 20 stalls in the last minute, over the 30 s the loop has run: 40 per minute.
    assert r.behind_per_min == pytest.approx(40.0)
    assert r.plot_updates_per_s == pytest.approx(12.0, rel=0.05)
    text = stats_markdown(
        {
            **asdict(r),
            "key_to_command_ms_p50": None,
            "key_to_command_ms_p95": None,
            "key_samples": 0,
            "key_transit_ms_p50": None,
        }
    )
    assert "p99 50.0 ms" in text and "40.0 per minute" in text and "12.0 per second" in text
    assert "over the last 10 s" in text


def test_a_stall_shows_in_p99_while_it_is_in_the_window():
    s = LoopStats()
    for k in range(200):
        s.add_step(k * 0.05, 300.0 if k in (150, 160, 170) else 50.0, 5.0)
    assert s.rates(10.0).period_ms_p99 > 50.0
    assert s.rates(25.0).steps == 0  # nothing in the last 10 s: no figure, not a stale one
    assert s.rates(25.0).period_ms_p99 is None


def _progress(stage, batch, batches, epoch=0, epochs=0, done=False):
    return {
        "stage": stage,
        "batch": batch,
        "batches": batches,
        "epoch": epoch,
        "epochs": epochs,
        "done": done,
    }


def test_progress_covers_the_whole_job_in_order():
    before = DECODE_SHARE + FEATURES_SHARE
    seq = [
        progress_fraction(_progress("decode", 1, 4)),
        progress_fraction(_progress("decode", 4, 4)),
        progress_fraction(_progress("features", 2, 4)),
        progress_fraction(_progress("train", 5, 10, 1, 10), 0, True),
        progress_fraction(_progress("train", 10, 10, 4, 10, done=True), 0, True),  # early stop
        progress_fraction(_progress("train", 5, 10, 1, 2), 1, True),  # again on all rows
    ]
    assert seq == sorted(seq) and seq[1] == pytest.approx(DECODE_SHARE)
    assert seq[4] == pytest.approx(before + FIRST_RUN_SHARE)  # an early stop ends the run
    assert seq[-1] < 1.0


def test_the_eta_is_for_the_whole_job_and_finite():
    assert whole_job_eta_s(0.0, 10.0) is None  # nothing done yet: no guess
    assert whole_job_eta_s(0.25, 10.0) == pytest.approx(30.0)
    assert np.isfinite(whole_job_eta_s(0.999, 1e6))
    # Between stage boundaries it never reads 0 s while the job still runs.
    assert whole_job_eta_s(DECODE_SHARE, 5.0) > 0


class _Handles:
    class _W:
        content = ""
        value = 0.0
        animated = False
        data = None
        scales = None

    def __init__(self):
        self.progress, self.job_status, self.loss_plot = self._W(), self._W(), self._W()


class _FakeJob:
    """A job whose process still sends progress after Cancel was pressed."""

    driver = "dora"

    def __init__(self):
        self.state = JobState(stage="features", fraction=0.2)
        self.cancelled_at = None
        self.reported = False

    def cancel(self):
        self.cancelled_at = True

    @property
    def cancelling(self):
        return self.cancelled_at is not None

    def poll(self):
        return ["progress"]


def test_cancelling_stays_on_screen_until_the_job_has_ended():
    h = _Handles()
    t = tr.Training(None, h, lambda *a: None)
    t.job = _FakeJob()
    t.cancel()
    assert h.job_status.content == tr.CANCELLING_TEXT
    t.poll()  # progress arrives from the stopping process
    assert h.job_status.content == tr.CANCELLING_TEXT
    t.job.state.finished, t.job.state.cancelled = True, True
    t.poll()
    assert h.job_status.content == "Cancelled: no model saved."


def test_the_personalize_tab_forgets_the_previous_driver():
    h = _Handles()
    t = tr.Training(None, h, lambda *a: None)
    h.job_status.content, h.progress.value = "**Done**: model `x`", 100.0
    t.clear()
    assert h.job_status.content == tr.IDLE_TEXT and h.progress.value == 0.0
    t.job = _FakeJob()  # a job still running keeps showing (it names its driver)
    h.job_status.content = "Epoch 2 of 15"
    t.clear()
    assert h.job_status.content == "Epoch 2 of 15"


@pytest.mark.parametrize("kind", ["error", "cancelled"])
def test_a_failed_or_cancelled_job_leaves_no_empty_driver_folder(tmp_path, kind):
    models = tmp_path / "models"
    job = PersonalizeJob("nobody", tmp_path / "sessions", models, PersonalizeConfig.app())
    assert job.out_dir.is_dir()  # claimed at the start
    job._apply(kind, {"message": "driver 'nobody' has no usable session"})
    assert not (models / "personal" / "nobody").exists()
    # Another model of the driver keeps the driver's folder.
    other = models / "personal" / "kept" / "20250101-000000"
    other.mkdir(parents=True)
    job = PersonalizeJob("kept", tmp_path / "sessions", models, PersonalizeConfig.app())
    job._apply(kind, {"message": "failed"})
    assert other.is_dir() and not job.out_dir.exists()


def test_personalize_with_no_usable_session_creates_no_folder(tmp_path, baseline_models):
    from ndst_app.data.session import SessionError
    from ndst_app.personalize import personalize

    with pytest.raises(SessionError, match="no usable session"):
        personalize("nobody", tmp_path / "sessions", baseline_models, log=lambda m: None)
    assert not (baseline_models / "personal").exists()


def test_a_stop_before_the_run_returns_stopped(tmp_path, baseline_models):
    from ndst_app.personalize import personalize

    stop = threading.Event()
    stop.set()
    r = personalize("nobody", tmp_path / "s", baseline_models, stop=stop, log=lambda m: None)
    assert r["stopped"] and r["model_dir"] is None
    assert not (baseline_models / "personal").exists()


class _StopAfter:
    """A stop event that is set after `n` polls: counts how often the loop asked."""

    def __init__(self, n):
        self.n, self.polls = n, 0

    def is_set(self):
        self.polls += 1
        return self.polls > self.n


def test_feature_caching_polls_the_stop_per_batch():
    import torch

    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.train import compute_features

    torch.manual_seed(0)
    images = np.zeros((40, 66, 200, 3), np.uint8)
    stop = _StopAfter(2)
    batches = []
    with pytest.raises(Stopped):
        compute_features(
            BDM(), images, np.zeros(40), batch_size=8, progress=batches.append, stop=stop
        )
    assert stop.polls == 3  # one poll per batch: the third batch never ran


def test_reading_frames_polls_the_stop(tmp_path):
    from ndst_app.data.session import SessionWriter
    from ndst_app.nn.dataset import PROGRESS_EVERY, load_drive_arrays
    from ndst_app.nn.preprocess import InputConfig

    cols = ("steering", "throttle", "brake", "vy_mps", "ay_mps2", "yaw_rate_rps", "x_m", "y_m")
    frame = np.zeros((160, 320, 3), np.uint8)
    with SessionWriter(tmp_path, "ina", "circuit-train", "scripted", 20.0) as w:
        for k in range(3 * PROGRESS_EVERY):
            row = dict.fromkeys(cols, 0.0) | {"yaw_rad": 0.0, "lateral_offset_m": 0.0}
            row |= {"t_s": k * 0.05, "speed_mps": 5.0, "vx_mps": 5.0, "ax_mps2": 0.0}
            w.append(row | {"station_m": k * 0.25, "target_speed_mps": 5.0}, image=frame)
    seen = []
    stop = _StopAfter(1)
    with pytest.raises(Stopped):
        load_drive_arrays(
            [w.path], InputConfig(), threads=1, progress=lambda d, n: seen.append(d), stop=stop
        )
    assert seen == [PROGRESS_EVERY] and stop.polls == 2  # stopped at the second poll


def test_the_timeline_is_in_the_take_s_own_time():
    tl = TakeTimeline(
        "20250101-000000",
        None,
        100.0,  # the sim clock read 100 s at the take's first row
        np.arange(0.0, 10.0, 0.5),
        np.linspace(0.0, 19.0, 20),
        ((8.0, 9.0),),
        False,
    )
    t, v, chosen, gone = plot_data(tl, 2.0, 4.0)
    assert t[0] == 0.0 and np.isfinite(chosen).sum() == 5  # 2.0, 2.5, ..., 4.0
    assert np.all(np.isnan(chosen[(t < 2.0) | (t > 4.0)]))
    assert np.isfinite(gone).sum() == 3 and np.all(t[np.isfinite(gone)] >= 8.0)
    state = ExclusionState("ina/20250101-000000", ((102.0, 104.0),), False, 200, 41, (100, 110))
    assert "excluded 2.0-4.0 s (take time); 41 of 200 rows left out" in describe(state, 100.0)
    t, v, chosen, gone = plot_data(None, 0.0, 1.0)
    assert len(t) == 1 and np.isnan(v).all()  # no session chosen: an empty chart


@pytest.mark.slow
def test_a_frame_rendered_ahead_is_the_frame_the_loop_would_render():
    from ndst_app.app.render_worker import FramesAhead, start_worker
    from ndst_app.config import CameraConfig
    from ndst_app.sim.render import Renderer
    from ndst_app.sim.track import load_track

    track = load_track("circuit-train")
    frames = FramesAhead(0, start_worker(track, CameraConfig()))
    assert frames.worker is not None
    try:
        with Renderer(track, CameraConfig()) as here:
            for pose in ((0.0, 0.0, 0.0), (30.0, 2.0, 0.3)):
                frames.ask(*pose)
                assert np.array_equal(frames.take(0, pose), here.render(*pose))
            frames.ask(1.0, 0.0, 0.0)
            assert frames.take(0, (2.0, 0.0, 0.0)) is None  # another pose: the loop renders
            assert frames.take(1, (1.0, 0.0, 0.0)) is None  # another car's frame: not this one
    finally:
        frames.close()
    assert frames.worker is None


class _Process:
    """Stands in for the training process: alive until terminated."""

    def __init__(self):
        self.alive = True

    def is_alive(self):
        return self.alive

    def terminate(self):
        self.alive = False

    def join(self, timeout=None):
        pass


def test_a_process_that_does_not_stop_is_ended_after_the_grace(tmp_path):
    job = PersonalizeJob(
        "olga", tmp_path / "sessions", tmp_path / "models", PersonalizeConfig.app()
    )
    job._proc = _Process()
    job.cancel_grace_s = 0.0  # the process never answers the stop
    job.cancel()
    events = job.poll()
    assert [e.kind for e in events] == ["cancelled"] and not job._proc.alive
    assert job.state.finished and job.state.cancelled
    assert not (tmp_path / "models" / "personal" / "olga").exists()
