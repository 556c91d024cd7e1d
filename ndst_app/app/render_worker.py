"""A car's camera rendered in a process of its own, ahead of the step that needs it.

pybullet's tiny renderer holds the GIL, so a second thread gains nothing; a second process
renders the car's next frame on the other core right after a step, while the loop refreshes
the GUI and waits for the next step (and in A/B renders the other car and runs the networks).
A frame is a pure function of the pose (sim/render.py), so it is the same image the loop would
have rendered. Any failure of the process is logged once and the loop renders in-process again.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
from typing import Any

import numpy as np

from ndst_app.config import CameraConfig
from ndst_app.sim.track import Track

log = logging.getLogger(__name__)

START_TIMEOUT_S = 60.0  # spawn, imports and the track's meshes, on a loaded machine
FRAME_TIMEOUT_S = 5.0  # one frame: far beyond a render; past it the process is taken as hung


class RenderWorkerError(RuntimeError):
    """The render process failed, hung or is gone."""


def _serve(conn: Any, track: Track, camera: CameraConfig) -> None:
    """The render process: one pose in, one image out, until the pipe closes."""
    from ndst_app.sim.render import Renderer

    with Renderer(track, camera) as renderer:
        conn.send("ready")
        while True:
            try:
                pose = conn.recv()
            except (EOFError, OSError):
                return
            if pose is None:
                return
            conn.send(renderer.render(*pose))


class RenderWorker:
    """`request(pose)` starts a frame, `result()` waits for it; one frame in flight at most."""

    def __init__(self, track: Track, camera: CameraConfig) -> None:
        ctx = mp.get_context("spawn")  # fork would copy the server's threads and sockets
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, track, camera), name="ndst-render", daemon=True
        )
        self._proc.start()
        child.close()
        self.pose: tuple[float, float, float] | None = None  # of the frame in flight
        if not self._conn.poll(START_TIMEOUT_S) or self._recv() != "ready":
            self.close()
            raise RenderWorkerError("the render process did not start")

    def _recv(self) -> Any:
        try:
            return self._conn.recv()
        except (EOFError, OSError) as e:
            raise RenderWorkerError(f"the render process ended: {e}") from e

    def request(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        if self.pose is not None:
            self.result()  # the frame nobody collected
        try:
            self._conn.send((x_m, y_m, yaw_rad))
        except (BrokenPipeError, OSError) as e:
            raise RenderWorkerError(f"the render process is gone: {e}") from e
        self.pose = (x_m, y_m, yaw_rad)

    def result(self) -> np.ndarray:
        if self.pose is None:
            raise RenderWorkerError("no frame was asked for")
        self.pose = None
        if not self._conn.poll(FRAME_TIMEOUT_S):
            raise RenderWorkerError(f"no frame within {FRAME_TIMEOUT_S:g} s")
        return self._recv()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._conn.send(None)
        self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        with contextlib.suppress(Exception):
            self._conn.close()


class FramesAhead:
    """One car's next frame, asked of a RenderWorker right after each step and collected
    when the loop needs it (the pose must match, or the loop renders it itself)."""

    def __init__(self, car: int, worker: RenderWorker | None) -> None:
        self.car = car
        self.worker = worker  # None: the loop renders in-process (the process did not start)

    def ask(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        if self.worker is None:
            return
        try:
            self.worker.request(x_m, y_m, yaw_rad)
        except RenderWorkerError as e:
            self._lose(e)

    def take(self, car: int, pose: tuple[float, float, float]) -> np.ndarray | None:
        w = self.worker
        if car != self.car or w is None or w.pose is None:
            return None
        asked = w.pose
        try:
            image = w.result()
        except RenderWorkerError as e:
            self._lose(e)
            return None
        return image if asked == pose else None

    def _lose(self, e: Exception) -> None:
        log.warning("car %d renders in-process from now on: %s", self.car, e)
        self.close()

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
            self.worker = None


def start_worker(track: Track, camera: CameraConfig) -> RenderWorker | None:
    """A render process, or None (logged) when it cannot start: the loop renders itself."""
    try:
        return RenderWorker(track, camera)
    except (RenderWorkerError, OSError) as e:
        log.warning("rendering in-process: %s", e)
        return None
