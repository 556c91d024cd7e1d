"""Fixtures shared by the test files.

The tiers: `python -m pytest -q` runs the fast tier (unit and small integration tests);
training, spawned processes, servers, reproduce and end-to-end runs are marked `slow`, the
headless-Chromium tests `browser`, and `.ci/run` runs them as its second step.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from browser_support import NO_CHROMIUM, chromium_path


def serve_argv(tmp_path: Path) -> list[str]:
    """`ndst-app serve`'s arguments for a test: a free port, no browser, folders in tmp_path."""
    return [
        "serve",
        "--port",
        "0",
        "--no-browser",
        "--sessions-dir",
        str(tmp_path / "sessions"),
        "--models-dir",
        str(tmp_path / "models"),
    ]


def untrained_baseline(models_dir: Path, seed: int = 0) -> Path:
    """An untrained BDM saved as `models_dir/baseline`: enough for every code path that needs a
    baseline, and it takes a second instead of a training run."""
    import torch

    from ndst_app.nn.bdm import BDM
    from ndst_app.nn.checkpoint import save_model
    from ndst_app.nn.preprocess import ActionScale

    torch.manual_seed(seed)
    target = Path(models_dir) / "baseline"
    save_model(target, BDM(), {"action_scale": ActionScale()})
    return target


@pytest.fixture(scope="session")
def chromium() -> str:
    """The path of Chromium for the browser tests (tests/browser_support.py starts it); the
    test is skipped without one."""
    path = chromium_path()
    if path is None:
        # .ci/run fails before it gets here when it cannot install Chromium.
        pytest.skip(NO_CHROMIUM)
    return path


@pytest.fixture
def baseline_models(tmp_path: Path) -> Path:
    """A models folder holding an untrained baseline."""
    models = tmp_path / "models"
    untrained_baseline(models)
    return models


@contextlib.contextmanager
def headless_app(
    sessions_dir: Path, models_dir: Path, controller: int | None = None, **changes: Any
) -> Iterator[Any]:
    """The app on a free port without a browser or a model warm-up (AppConfig `changes` over
    that), the tab `controller` in control; its loop and server stopped afterwards."""
    from ndst_app.app.server import App
    from ndst_app.app.settings import AppConfig

    # The loop is ticked back to back in tests: a frame rendered ahead in a process of its own
    # would have no wait to overlap, only a process to wake (a test asks for it by name).
    settings = {
        "port": 0,
        "open_browser": False,
        "warm_up_models": False,
        "render_ahead": False,
    } | changes
    app = App(AppConfig(sessions_dir=sessions_dir, models_dir=models_dir, **settings))
    try:
        if controller is not None:
            app.hub.set_controller(controller)
        yield app
    finally:
        app.loop.shutdown()
        app.server.stop()
