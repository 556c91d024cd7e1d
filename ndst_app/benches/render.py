"""Speed of the camera renderer on this machine (figures, asserts nothing)."""

from __future__ import annotations

import time

import numpy as np

from ndst_app.sim.render import Renderer
from ndst_app.sim.track import load_track


def bench_render(track_name: str = "circuit-train") -> dict[str, float]:
    """Frame times along the driving lane (200 frames, 1 m apart) at both working sizes.

    Wall-clock ms (what the control loop feels) and thread CPU ms (what rendering costs
    when other processes share the cores).
    """
    track = load_track(track_name)
    t0 = time.perf_counter()
    renderer = Renderer(track)
    out: dict[str, float] = {"build_s": time.perf_counter() - t0}
    stations = 100.0 + np.arange(200, dtype=float)
    x, y, yaw = track.pose_at(stations, track.lane_offset_m)
    with renderer:
        for w, h in ((320, 160), (200, 66)):
            wall, cpu = [], []
            for xi, yi, hi in zip(x, y, yaw, strict=True):
                t, c = time.perf_counter(), time.thread_time()
                renderer.render(float(xi), float(yi), float(hi), w, h)
                cpu.append(1000.0 * (time.thread_time() - c))
                wall.append(1000.0 * (time.perf_counter() - t))
            out[f"ms_{w}x{h}_median"] = float(np.median(wall))
            out[f"ms_{w}x{h}_p95"] = float(np.percentile(wall, 95))
            out[f"ms_{w}x{h}_max"] = float(np.max(wall))
            out[f"cpu_ms_{w}x{h}_median"] = float(np.median(cpu))
    return out
