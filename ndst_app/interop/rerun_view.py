"""Sessions and live drives in Rerun (rerun-sdk): the camera, the controls of the driver, the
BDM and the PB as separate series, speed and target, ax and ay, a G-G scatter, and the car's
path on a top-down map of the track.

Entity layout, the same for a recorded session (`log_session`) and a live drive (`RerunLive`):

```
camera                        the forward camera (JPEG, as recorded)
controls/{steering,throttle,brake}/{human|scripted|applied, bdm, pb}
speed/{actual,target}         m/s
accel/{ax,ay}                 m/s^2, body frame, ay left positive
gg/points, gg/grid            G-G: x = ay, y = ax (up), circles every 2 m/s^2
map/track, map/path           top-down, x east and y north (up)
training/excluded             1 where a row is excluded from training
info                          the session's metadata
```

The recorded command is named after who gave it: `human` or `scripted`, and `applied` for
an autopilot drive (what went to the car after the PB blend and the guard). Rerun's 2D views
point y down, so every 2D position is logged with y negated: maps read like maps and braking
points down in the G-G view. Timelines: `t` (seconds since the session's start) and `frame`.
"""

from __future__ import annotations

import os
import secrets
import sys
import time
import urllib.parse
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from ndst_app.data.publish import publishing_file
from ndst_app.data.session import Session
from ndst_app.interop import InteropError

__all__ = [
    "APPLICATION_ID",
    "RerunLive",
    "log_session",
    "session_blueprint",
    "view_session",
]

APPLICATION_ID = "ndst-app"
CONTROLS = ("steering", "throttle", "brake")
_COLORS: dict[str, list[int]] = {
    "human": [170, 90, 230],
    "scripted": [170, 90, 230],
    "applied": [170, 90, 230],
    "bdm": [70, 140, 245],
    "pb": [245, 135, 50],
    "actual": [90, 200, 90],
    "target": [230, 70, 70],
    "ax": [90, 170, 240],
    "ay": [240, 190, 60],
}
_PATH_COLOR = [220, 60, 120]
_GG_RADII_MPS2 = (2.0, 4.0, 6.0, 8.0)
# Marker sizes in screen points (negative radii in Rerun): a 3 km track would make a path
# drawn in metres invisible.
_POINT_UI = -2.5
_LINE_UI = -1.0
# Rows per send_columns call: bounds the memory a long session's JPEGs take at once.
_BATCH_ROWS = 2000


def _rr() -> Any:
    try:
        import rerun as rr
    except ImportError:  # rerun-sdk is a dependency, but an odd install may lack it
        raise InteropError("rerun-sdk is not installed: pip install rerun-sdk") from None
    return rr


def _who(session: Session) -> str:
    return "applied" if session.meta.source == "policy" else session.meta.source


def session_blueprint(
    who: str = "human", policy: bool = True, images: bool = True, excluded: bool = False
) -> Any:
    """The default layout: camera, map and G-G on the left, the time series on the right."""
    import rerun.blueprint as rrb

    history = rrb.VisibleTimeRange(
        "t",
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    left: list[Any] = []
    if images:
        left.append(rrb.Spatial2DView(origin="camera", name="camera"))
    left.append(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="map", name="map (top-down)", time_ranges=history),
            rrb.Spatial2DView(origin="gg", name="G-G (x: ay, up: ax)", time_ranges=history),
        )
    )
    right = [
        rrb.TimeSeriesView(origin=f"controls/{c}", name=f"{c}: {who}" + (", BDM, PB" * policy))
        for c in CONTROLS
    ]
    right.append(rrb.TimeSeriesView(origin="speed", name="speed and target (m/s)"))
    right.append(rrb.TimeSeriesView(origin="accel", name="ax, ay (m/s^2)"))
    if excluded:
        right.append(rrb.TimeSeriesView(origin="training", name="excluded from training"))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*right), column_shares=[1, 1]),
        collapse_panels=True,
    )


def _series_styles(rec: Any, who: str, policy: bool) -> None:
    rr = _rr()
    names = [who, "bdm", "pb"] if policy else [who]
    for c in CONTROLS:
        for name in names:
            rec.log(
                f"controls/{c}/{name}",
                rr.SeriesLines(names=name, colors=_COLORS[name]),
                static=True,
            )
    for name in ("actual", "target"):
        rec.log(f"speed/{name}", rr.SeriesLines(names=name, colors=_COLORS[name]), static=True)
    for name in ("ax", "ay"):
        rec.log(f"accel/{name}", rr.SeriesLines(names=name, colors=_COLORS[name]), static=True)


def _log_gg_grid(rec: Any) -> None:
    rr = _rr()
    a = np.linspace(0.0, 2.0 * np.pi, 97)
    circles = [np.stack([r * np.cos(a), r * np.sin(a)], 1) for r in _GG_RADII_MPS2]
    r = _GG_RADII_MPS2[-1]
    axes = [np.array([[-r, 0.0], [r, 0.0]]), np.array([[0.0, -r], [0.0, r]])]
    rec.log(
        "gg/grid",
        rr.LineStrips2D(circles + axes, colors=[128, 128, 128], radii=_LINE_UI),
        static=True,
    )


def _log_track(rec: Any, track_name: str) -> bool:
    """Draw the track's centreline and edges; False if the track does not load."""
    from ndst_app.sim.track import TrackError, load_track

    rr = _rr()
    try:
        track = load_track(track_name)
    except (TrackError, OSError, ValueError):
        return False
    s = track.sample(2.0)[0]
    s = np.minimum(s, track.length_m - 1e-9)
    strips = []
    for offset in (0.0, track.half_width_m, -track.half_width_m):
        x, y, _ = track.pose_at(s, offset)
        strips.append(np.stack([x, -y], 1))
    rec.log(
        "map/track",
        rr.LineStrips2D(strips, colors=[[110, 110, 110], [200, 200, 200], [200, 200, 200]]),
        static=True,
    )
    return True


def log_session(session: Session, rec: Any, images: bool = True) -> dict[str, int]:
    """Log a whole session into the recording stream `rec`; returns rows logged per entity."""
    rr = _rr()
    n = len(session)
    who = _who(session)
    policy = session.policy_columns
    col = session.column
    t = np.asarray(col("t_s"), dtype=np.float64)
    frames = np.asarray(col("frame"), dtype=np.int64)
    counts: dict[str, int] = {}

    meta = session.meta
    rec.log(
        "info",
        rr.TextDocument(
            "\n".join(
                [
                    f"# {meta.driver}/{meta.session_id}",
                    f"- track: {meta.track}",
                    f"- source: {meta.source}, {meta.control_hz:g} Hz, {n} rows, "
                    f"{meta.duration_s:.1f} s, {'complete' if meta.complete else 'incomplete'}",
                    f"- telemetry only: {meta.telemetry_only}",
                    f"- excluded ranges (s): {list(meta.excluded) or 'none'}"
                    + (" -- whole session excluded" if meta.excluded_all else ""),
                ]
            ),
            media_type="text/markdown",
        ),
        static=True,
    )
    _series_styles(rec, who, policy)
    _log_gg_grid(rec)
    _log_track(rec, meta.track)
    if n == 0:
        return counts

    x, y = col("x_m"), col("y_m")
    rec.log(
        "map/path_full",
        rr.LineStrips2D([np.stack([x, -y], 1)], colors=[120, 160, 220], radii=_LINE_UI),
        static=True,
    )
    series: dict[str, np.ndarray] = {}
    for c in CONTROLS:
        series[f"controls/{c}/{who}"] = col(c)
        if policy:
            series[f"controls/{c}/bdm"] = col(f"bdm_{c}")
            series[f"controls/{c}/pb"] = col(f"pb_{c}")
    series["speed/actual"] = col("speed_mps")
    series["speed/target"] = col("target_speed_mps")
    series["accel/ax"] = col("ax_mps2")
    series["accel/ay"] = col("ay_mps2")
    if meta.excluded or meta.excluded_all:
        series["training/excluded"] = (~session.training_mask()).astype(np.float64)
    # A column that was never known (the baseline's PB outputs, an import's station) is noise.
    series = {k: v for k, v in series.items() if np.isfinite(v).any()}

    for start in range(0, n, _BATCH_ROWS):
        sl = slice(start, min(n, start + _BATCH_ROWS))
        idx = [
            rr.TimeColumn("t", duration=t[sl]),
            rr.TimeColumn("frame", sequence=frames[sl]),
        ]
        for path, values in series.items():
            v = np.asarray(values[sl], dtype=np.float64)
            rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=v))
            counts[path] = counts.get(path, 0) + len(v)
        gg = np.stack([col("ay_mps2")[sl], -col("ax_mps2")[sl]], 1)
        rec.send_columns("gg/points", indexes=idx, columns=rr.Points2D.columns(positions=gg))
        pos = np.stack([x[sl], -y[sl]], 1)
        rec.send_columns("map/path", indexes=idx, columns=rr.Points2D.columns(positions=pos))
        counts["gg/points"] = counts.get("gg/points", 0) + len(gg)
        counts["map/path"] = counts.get("map/path", 0) + len(pos)
        if images and session.has_images():
            files = [(i, session.image_path(i)) for i in range(sl.start, sl.stop)]
            keep = [i for i, f in files if f is not None]
            if keep:
                blobs = [f.read_bytes() for _, f in files if f is not None]
                rec.send_columns(
                    "camera",
                    indexes=[
                        rr.TimeColumn("t", duration=t[keep]),
                        rr.TimeColumn("frame", sequence=frames[keep]),
                    ],
                    columns=rr.EncodedImage.columns(
                        blob=blobs, media_type=["image/jpeg"] * len(blobs)
                    ),
                )
                counts["camera"] = counts.get("camera", 0) + len(blobs)
    for path in ("gg/points", "map/path"):
        rec.log(path, rr.Points2D.from_fields(radii=_POINT_UI, colors=_PATH_COLOR), static=True)
    return counts


def _check_display() -> None:
    # The native viewer needs a screen; failing here beats a viewer that silently never opens.
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise InteropError(
            "no display for the Rerun viewer here: use --save FILE.rrd (then `rerun FILE.rrd` "
            "where there is a screen) or --web to serve it to a browser"
        )


def web_viewer_url(grpc_uri: str, web_port: int) -> str:
    """The address that opens Rerun's web viewer connected to `grpc_uri`."""
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_uri, safe='')}"


def view_session(
    session_path: Path | str,
    save: Path | str | None = None,
    web_port: int | None = None,
    images: bool = True,
    open_browser: bool = True,
    serve_s: float | None = None,
    log: Any = print,
) -> dict[str, int]:
    """Show a session in Rerun: save an .rrd (`save`), serve the web viewer (`web_port`,
    for `serve_s` seconds or until Ctrl-C), or else spawn the native viewer."""
    session = Session.open(session_path)
    if images and session.has_images():
        session.check_frames()
    if save is None:
        return _show(session, web_port, images, open_browser, serve_s, log)
    save = Path(save)
    if save.suffix != ".rrd":
        raise InteropError(f"--save wants a .rrd file name, got {save}")
    # Written under a temporary name: an interrupted save leaves no .rrd that looks whole.
    with publishing_file(save, "--save") as tmp:
        return _show(session, None, images, open_browser, serve_s, log, save=tmp)


def _show(
    session: Session,
    web_port: int | None,
    images: bool,
    open_browser: bool,
    serve_s: float | None,
    log: Any,
    save: Path | None = None,
) -> dict[str, int]:
    rr = _rr()
    meta = session.meta
    blueprint = session_blueprint(
        _who(session),
        session.policy_columns,
        images and session.has_images(),
        bool(meta.excluded or meta.excluded_all),
    )
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{meta.driver}/{meta.session_id}")
    rec.send_recording_name(f"{meta.driver}/{meta.session_id}")
    if save is not None:
        rec.save(save, default_blueprint=blueprint)
    elif web_port is not None:
        uri = rec.serve_grpc(default_blueprint=blueprint)
    else:
        _check_display()
        rec.spawn(default_blueprint=blueprint)
    counts = log_session(session, rec, images=images)
    rec.flush()
    if web_port is not None and save is None:
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=uri)
        log(f"Rerun web viewer: {web_viewer_url(uri, web_port)} (Ctrl-C stops it)")
        deadline = None if serve_s is None else time.monotonic() + serve_s
        try:
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
    rec.disconnect()
    return counts


def _value(obj: Any, name: str, default: float = float("nan")) -> float:
    v = obj.get(name, default) if isinstance(obj, Mapping) else getattr(obj, name, default)
    return float(v) if v is not None else default


def _control(c: Any) -> tuple[float, float, float] | None:
    if c is None:
        return None
    if isinstance(c, Sequence) and not isinstance(c, str):
        s, t, b = c
        return float(s), float(t), float(b)
    return _value(c, "steering"), _value(c, "throttle"), _value(c, "brake")


class RerunLive:
    """Log a drive to Rerun while it happens: the app's "Log to Rerun" switch.

    `RerunLive(spawn=True)` opens the native viewer, `save_path=` writes an .rrd,
    `web_port=` serves Rerun's web viewer (its address is in `url`). Call `log_step` once a
    control step from the driving loop (about 0.5 ms; 1 ms with a 320x160 frame, which is
    JPEG-encoded every `image_every` steps), then `close()`. Thread-safe like rerun's
    RecordingStream; errors in logging never propagate into the driving loop (they are
    counted in `errors`).
    """

    def __init__(
        self,
        application_id: str = APPLICATION_ID,
        *,
        spawn: bool = True,
        save_path: Path | str | None = None,
        web_port: int | None = None,
        recording_name: str | None = None,
        track: str | None = None,
        who: str = "human",
        policy: bool = True,
        image_every: int = 1,
        jpeg_quality: int = 80,
    ) -> None:
        rr = _rr()
        self._rr = rr
        self.who = who
        self.image_every = max(1, int(image_every))
        self._jpeg = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        self._steps = 0
        self.errors = 0
        self.url: str | None = None
        name = recording_name or f"live {time.strftime('%Y-%m-%d %H:%M:%S')}"
        self.rec = rr.RecordingStream(application_id, recording_id=f"live-{secrets.token_hex(4)}")
        self.rec.send_recording_name(name)
        blueprint = session_blueprint(who, policy, images=True)
        if save_path is not None:
            Path(save_path).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(save_path, default_blueprint=blueprint)
        elif web_port is not None:
            uri = self.rec.serve_grpc(default_blueprint=blueprint)
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
            self.url = web_viewer_url(uri, web_port)
        elif spawn:
            _check_display()
            self.rec.spawn(default_blueprint=blueprint)
        else:
            raise InteropError("RerunLive needs spawn=True, a save_path or a web_port")
        _series_styles(self.rec, who, policy)
        _log_gg_grid(self.rec)
        for path in ("gg/points", "map/path"):
            self.rec.log(
                path, rr.Points2D.from_fields(radii=_POINT_UI, colors=_PATH_COLOR), static=True
            )
        if track is not None:
            _log_track(self.rec, track)

    def log_track(self, track: str) -> bool:
        """Draw a track (a bundled name or a path) on the map; False if it does not load."""
        return _log_track(self.rec, track)

    def log_step(
        self,
        t_s: float,
        obs: Any,
        control: Any,
        bdm: Any = None,
        pb: Any = None,
        image: np.ndarray | None = None,
    ) -> None:
        """One control step. `obs`: an Observation or a dict with speed_mps,
        target_speed_mps, ax_mps2, ay_mps2, x_m, y_m; `control`, `bdm`, `pb`: a Control, a
        dict or a (steering, throttle, brake) tuple; `image`: RGB uint8 (H, W, 3)."""
        try:
            self._log_step(t_s, obs, control, bdm, pb, image)
        except Exception:
            self.errors += 1  # a viewer problem must never stop the car

    def _log_step(
        self, t_s: float, obs: Any, control: Any, bdm: Any, pb: Any, image: np.ndarray | None
    ) -> None:
        rr, rec = self._rr, self.rec
        if image is not None and (
            image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3
        ):
            raise ValueError(f"image must be RGB uint8 (H, W, 3), got {image.dtype} {image.shape}")
        rec.set_time("t", duration=float(t_s))
        rec.set_time("frame", sequence=self._steps)
        for who, c in ((self.who, control), ("bdm", bdm), ("pb", pb)):
            values = _control(c)
            if values is None:
                continue
            for name, v in zip(CONTROLS, values, strict=True):
                rec.log(f"controls/{name}/{who}", rr.Scalars(v))
        ax, ay = _value(obs, "ax_mps2"), _value(obs, "ay_mps2")
        rec.log("speed/actual", rr.Scalars(_value(obs, "speed_mps")))
        rec.log("speed/target", rr.Scalars(_value(obs, "target_speed_mps")))
        rec.log("accel/ax", rr.Scalars(ax))
        rec.log("accel/ay", rr.Scalars(ay))
        rec.log("gg/points", rr.Points2D([[ay, -ax]]))
        rec.log("map/path", rr.Points2D([[_value(obs, "x_m"), -_value(obs, "y_m")]]))
        if image is not None and self._steps % self.image_every == 0:
            bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".jpg", bgr, self._jpeg)
            if ok:
                rec.log("camera", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
        self._steps += 1

    def close(self) -> None:
        """Flush and let go of the viewer or file (the viewer itself stays open)."""
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()

    def __enter__(self) -> RerunLive:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
