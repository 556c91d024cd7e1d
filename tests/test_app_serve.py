"""`ndst-app serve` as a user starts it: prints the URL, serves the page, stops on Ctrl-C."""

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import serve_argv

from ndst_app.app.server import config_from_args
from ndst_app.app.settings import AppConfig

pytestmark = pytest.mark.slow  # starts the server in its own process


@contextlib.contextmanager
def _serve(tmp_path: Path) -> Iterator[subprocess.Popen]:
    """`ndst-app serve` in a child process, killed at the end if it is still running."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "ndst_app.cli", *serve_argv(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
        # As from a terminal: a shell's background job (a CI script run with &) ignores
        # SIGINT, and Python keeps an inherited "ignore", so Ctrl-C would never arrive.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _wait_for_url(proc: subprocess.Popen) -> str:
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        if "ndst-app is ready at " in line:
            return line.split("ready at ")[1].split()[0]
    raise AssertionError(proc.stderr.read())


def _interrupt(proc: subprocess.Popen, sig: int = signal.SIGINT) -> int:
    """Ctrl-C (or `sig`); if it does not exit within a minute, fail with every thread's stack."""
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)  # serve's faulthandler dumps the threads to stderr
        time.sleep(2)
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"serve did not stop on Ctrl-C within 60 s:\n{err[-6000:]}") from None


def test_serve_prints_the_url_serves_the_page_and_stops_on_ctrl_c(tmp_path):
    with _serve(tmp_path) as proc:
        url = _wait_for_url(proc)
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        assert _interrupt(proc) == 0
        # No baseline in this models folder: the app says so, and still served.
        assert "No baseline model" in proc.stderr.read()


def test_ctrl_c_right_as_it_is_ready_still_stops_it(tmp_path):
    # The main thread may not have got past announcing itself yet (a loaded machine): the
    # interrupt must stop the app's threads all the same, or the process never exits.
    with _serve(tmp_path) as proc:
        _wait_for_url(proc)
        assert _interrupt(proc) == 0


def test_kill_stops_it_as_cleanly_as_ctrl_c(tmp_path):
    with _serve(tmp_path) as proc:
        _wait_for_url(proc)
        assert _interrupt(proc, signal.SIGTERM) == 0
        assert "stopping..." in proc.stderr.read()


def test_options_map_to_the_config_and_only_loopback_is_the_default():
    args = argparse.Namespace(
        host="127.0.0.1",
        port=9000,
        no_browser=True,
        sessions_dir=Path("s"),
        models_dir=Path("m"),
        rerun="save",
        rerun_port=9999,
        input_timeout=1.5,
    )
    cfg = config_from_args(args)
    assert cfg.input_timeout_s == 1.5
    assert cfg.port == 9000 and not cfg.open_browser and cfg.sessions_dir == Path("s")
    assert cfg.rerun_target == "save" and cfg.rerun_web_port == 9999
    assert cfg.loopback and AppConfig().loopback and AppConfig().host == "127.0.0.1"
    assert not AppConfig(host="0.0.0.0").loopback
