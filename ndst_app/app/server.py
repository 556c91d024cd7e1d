"""`ndst-app serve`: the viser server, the GUI and the simulation loop, wired together.

`App` is what tests and the bench start in-process (port 0 picks a free port); `serve` is
the command: it prints the URL, opens the browser and runs until Ctrl-C.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import math
import queue
import signal
import sys
import threading
import time
import webbrowser
from pathlib import Path

import viser

from ndst_app.app.address import bind_problem, listening_on
from ndst_app.app.input import InputHub
from ndst_app.app.loop import SimLoop
from ndst_app.app.panels import Panels
from ndst_app.app.scene import SceneView
from ndst_app.app.settings import AppConfig
from ndst_app.app.viser_hooks import check_viser_version, viser_problem
from ndst_app.config import VehicleConfig

log = logging.getLogger(__name__)


class App:
    """A running app: server, panels, scene and loop. `stop()` ends all of it."""

    def __init__(self, cfg: AppConfig) -> None:
        # Before anything is served: a viser the private hooks do not fit would otherwise
        # fail only when a tab connects, deep in a callback.
        check_viser_version()
        self.cfg = cfg
        self.commands: queue.Queue = queue.Queue()
        self.hub = InputHub(cfg.input_timeout_s, time.perf_counter)
        self.server = viser.ViserServer(host=cfg.host, port=cfg.port, verbose=False)
        try:
            self.server.scene.configure_default_lights(cast_shadow=False)
            # No image-based lighting: flat-coloured boxes and road meshes look the same under
            # the default lights alone, and a software-rendered frame at 1920x1080 takes about
            # a third less without sampling the environment map per pixel (docs/design.md).
            self.server.scene.configure_environment_map(None, environment_intensity=0.0)
            # What the environment gave instead: light from the sky above, dimmer from below,
            # so that faces away from the default lights (the back of the car) are not black.
            self.server.scene.add_light_hemisphere(
                "/lights/sky",
                sky_color=(235, 242, 255),
                ground_color=(120, 130, 110),
                intensity=2.0,
            )
            self.panels = Panels(self.server, cfg, self.commands, self.hub)
            self.scene = SceneView(self.server.scene, VehicleConfig())
            self.loop = SimLoop(cfg, self.panels, self.scene, self.hub, self.commands)
            position, look_at = self.scene.chase_camera(
                self.loop.obs[0].x_m, self.loop.obs[0].y_m, self.loop.obs[0].yaw_rad
            )
            self.server.initial_camera.position = tuple(position)
            self.server.initial_camera.look_at = tuple(look_at)
        except BaseException:
            self.server.stop()
            raise

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.cfg.host
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        if ":" in shown and not shown.startswith("["):
            shown = f"[{shown}]"
        return f"http://{shown}:{self.port}"

    def start(self) -> App:
        self.loop.start()
        return self

    def stop(self) -> None:
        self.loop.stop()
        self.server.stop()

    def __enter__(self) -> App:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def config_from_args(args: argparse.Namespace) -> AppConfig:
    return AppConfig(
        sessions_dir=Path(args.sessions_dir),
        models_dir=Path(args.models_dir),
        host=args.host,
        port=int(args.port),
        open_browser=not args.no_browser,
        input_timeout_s=float(args.input_timeout),
        rerun_target=args.rerun,
        rerun_web_port=int(args.rerun_port),
    )


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def serve(args: argparse.Namespace) -> int:
    """Run the GUI until interrupted; returns the exit code."""
    cfg = config_from_args(args)
    if not math.isfinite(cfg.input_timeout_s):
        print("ndst-app serve: error: --input-timeout must be a finite number", file=sys.stderr)
        return 2
    problem = viser_problem() or bind_problem(cfg.host, cfg.port)
    if problem is not None:
        print(f"ndst-app serve: error: {problem}", file=sys.stderr)
        return 2
    if not cfg.loopback:
        print(
            f"warning: serving on {listening_on(cfg.host, cfg.port)}: anyone who can reach "
            "this address can drive, "
            "record and train. Use --host 127.0.0.1 to keep it local.",
            file=sys.stderr,
        )
    # `kill <pid>` (how a background server is stopped) closes the app as Ctrl-C does, so an
    # open take is closed complete instead of cut off.
    signal.signal(signal.SIGTERM, _interrupt)
    if hasattr(signal, "SIGUSR1"):
        # `kill -USR1 <pid>` prints every thread's stack to stderr: how to see what a hung
        # app waits for without stopping it.
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    t0 = time.perf_counter()
    try:
        app = App(cfg)
    except OSError as e:
        print(f"ndst-app serve: error: cannot serve on {cfg.host}:{cfg.port}: {e}", file=sys.stderr)
        return 2
    # Everything from here on is inside the try: a Ctrl-C that lands while the app starts or
    # announces itself must still stop its threads, or the process would hang on exit.
    try:
        app.start()
        if app.port != cfg.port and cfg.port != 0:
            print(f"port {cfg.port} is taken; using {app.port}", file=sys.stderr)
        where = "" if cfg.loopback else f", listening on {listening_on(cfg.host, app.port)}"
        print(
            f"ndst-app is ready at {app.url} ({time.perf_counter() - t0:.1f} s{where})", flush=True
        )
        if not app.loop.baseline_ok:
            print(f"note: {app.loop.baseline_note}", file=sys.stderr)
        if cfg.open_browser:
            # In a thread: some platforms' browser launchers block until the browser exits.
            threading.Thread(target=webbrowser.open, args=(app.url,), daemon=True).start()
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("stopping...", file=sys.stderr)
    finally:
        app.stop()
    return 0
