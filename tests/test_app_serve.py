"""`ndst-app serve` as a user starts it: prints the URL, serves the page, stops on Ctrl-C."""

import argparse
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from ndst_app.app.server import config_from_args
from ndst_app.app.settings import AppConfig


def test_serve_prints_the_url_serves_the_page_and_stops_on_ctrl_c(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ndst_app.cli",
            "serve",
            "--port",
            "0",
            "--no-browser",
            "--sessions-dir",
            str(tmp_path / "sessions"),
            "--models-dir",
            str(tmp_path / "models"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        url = None
        t0 = time.monotonic()
        while url is None and time.monotonic() - t0 < 120:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            if "ndst-app is ready at " in line:
                url = line.split("ready at ")[1].split()[0]
        assert url is not None, proc.stderr.read()
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
        # No baseline in this models folder: the app says so, and still served.
        assert "No baseline model" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_options_map_to_the_config_and_only_loopback_is_the_default():
    args = argparse.Namespace(
        host="127.0.0.1",
        port=9000,
        no_browser=True,
        sessions_dir=Path("s"),
        models_dir=Path("m"),
        rerun="save",
        rerun_port=9999,
    )
    cfg = config_from_args(args)
    assert cfg.port == 9000 and not cfg.open_browser and cfg.sessions_dir == Path("s")
    assert cfg.rerun_target == "save" and cfg.rerun_web_port == 9999
    assert cfg.loopback and AppConfig().loopback and AppConfig().host == "127.0.0.1"
    assert not AppConfig(host="0.0.0.0").loopback
