"""`ndst-app bench`: speed figures for the simulator, the renderer and the networks, one module
each (`sim`, `render`, `nn`, `personalize`; the app's browser bench is ndst_app/app/bench.py).

Figures, not pass/fail: speed targets are checked by reading these, never by timed tests.
"""

from __future__ import annotations

from ndst_app.benches.personalize import bench_personalize
from ndst_app.benches.sim import bench_frame_codec, bench_lookahead, bench_physics, bench_recording

__all__ = ["bench_personalize", "run_bench"]


def run_bench(track_name: str = "circuit-train", quick: bool = False) -> dict[str, float]:
    """All figures, one process, one thread for torch (like the app's driving loop)."""
    results: dict[str, float | str] = {"track": track_name}
    results |= bench_physics(5000 if quick else 20000)
    results |= bench_lookahead(track_name, 500 if quick else 2000)
    results |= bench_frame_codec(track_name, 100 if quick else 500)
    from ndst_app.benches.render import bench_render

    results |= {f"render_{k}": v for k, v in bench_render(track_name).items()}
    results |= bench_recording(track_name, 10.0 if quick else 30.0)
    try:
        from ndst_app.benches.nn import bench_nn
    except ImportError:  # torch missing: the simulator figures still stand
        return results
    if quick:
        results |= bench_nn(train_samples=512, pb_samples=1024, feature_frames=256)
    else:
        results |= bench_nn()
    return results
