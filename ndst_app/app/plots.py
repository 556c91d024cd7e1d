"""Live plots: speed and target against time (or distance in A/B), and the G-G diagram.

The data side is plain numpy (unit-tested); `PlotsView` owns the viser uPlot handles. uPlot
wants one shared, ascending x array per chart, so several traces in one chart share the
union of their x values with NaN where a trace has no point (uPlot skips NaN points and
ignores them when ranging). A drive's G-G cloud only grows, so points are kept once per small
cell: a ten-minute drive stays a few hundred points and a 10 Hz refresh stays cheap.

The G-G diagram is read in m/s^2 on both axes, with grey friction rings at 0.25 g steps (the
car's grip ends near 0.8 g) and one cloud per driver: you and the autopilot apart in a drive,
A, B and your own drive in an A/B. PB switches are marked on the speed plot.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

COLOR_LIVE = "#1c7ed6"
COLOR_A = "#1c7ed6"  # baseline
COLOR_B = "#e8590c"  # personalized
COLOR_HUMAN = "#2f9e44"  # the driver's own recorded drive
COLOR_TARGET = "#868e96"
COLOR_AHEAD = "#1864ab"  # a guided take's targets still to come
COLOR_NOW = "#e03131"
COLOR_AUTOPILOT = "#ae3ec9"
COLOR_RINGS = "#adb5bd"
COLOR_PB_ON = "#2f9e44"
COLOR_PB_OFF = "#212529"
GG_RANGE_MPS2 = 10.0  # both G-G axes span +-this (the car's limit is about 8 m/s^2)
G_MPS2 = 9.81
RINGS_G = (0.25, 0.5, 0.75, 1.0)  # friction rings drawn on the G-G diagram
# Speed axes are fixed, not auto-ranged: uPlot cannot auto-range series holding NaN.
SPEED_RANGE_MPS = (0.0, 40.0)
PADDING = (12, 16, 0, 0)  # top, right, bottom, left px: room for the top tick label


class TimeWindow:
    """The last `window_s` of (t, speed, target), appended at the plot rate."""

    def __init__(self, window_s: float, rate_hz: float) -> None:
        self.window_s = window_s
        n = max(2, math.ceil(window_s * rate_hz) + 2)
        self._t: deque[float] = deque(maxlen=n)
        self._v: deque[float] = deque(maxlen=n)
        self._target: deque[float] = deque(maxlen=n)
        self._mark: deque[float] = deque(maxlen=n)  # 1 PB switched on, 0 off, NaN neither

    def clear(self) -> None:
        self._t.clear()
        self._v.clear()
        self._target.clear()
        self._mark.clear()

    def append(self, t_s: float, speed_mps: float, target_mps: float) -> None:
        if self._t and t_s < self._t[-1]:
            self.clear()  # a reset world restarts its clock
        self._t.append(t_s)
        self._v.append(speed_mps)
        self._target.append(target_mps)
        self._mark.append(math.nan)

    def mark_pb(self, on: bool) -> None:
        """The PB was switched on (or off) at the newest sample."""
        if self._mark:
            self._mark[-1] = 1.0 if on else 0.0

    def __len__(self) -> int:
        return len(self._t)

    def data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.fromiter(self._t, float, len(self._t))
        keep = t >= (t[-1] - self.window_s) if len(t) else np.zeros(0, bool)
        v = np.fromiter(self._v, float, len(self._v))
        g = np.fromiter(self._target, float, len(self._target))
        return t[keep], v[keep], g[keep]

    def pb_marks(self) -> tuple[np.ndarray, np.ndarray]:
        """(speed where the PB was switched on, where off), NaN elsewhere, aligned with data()."""
        t, v, _ = self.data()
        m = np.fromiter(self._mark, float, len(self._mark))[len(self._mark) - len(t) :]
        return np.where(m == 1.0, v, np.nan), np.where(m == 0.0, v, np.nan)


class SourceClouds:
    """A drive's G-G cloud per driver: the person and the autopilot apart."""

    SOURCES = ("you", "autopilot")

    def __init__(self, quantum_mps2: float) -> None:
        self.clouds = {k: GGCloud(quantum_mps2) for k in self.SOURCES}

    def add(self, source: str, ay_mps2: float, ax_mps2: float) -> bool:
        return self.clouds[source].add(ay_mps2, ax_mps2)

    def clear(self) -> None:
        for c in self.clouds.values():
            c.clear()

    def __len__(self) -> int:
        return sum(len(c) for c in self.clouds.values())


def friction_rings(rings_g: Sequence[float] = RINGS_G, per_ring: int = 72) -> tuple:
    """(ay, ax) dots on circles of these radii in g, as m/s^2: the rings of the G-G diagram."""
    theta = np.linspace(0.0, 2.0 * np.pi, per_ring, endpoint=False)
    r = np.repeat(np.asarray(rings_g, float) * G_MPS2, per_ring)
    th = np.tile(theta, len(rings_g))
    return r * np.sin(th), r * np.cos(th)


class GGCloud:
    """A drive's (ay, ax) points, one per cell of `quantum_mps2`."""

    def __init__(self, quantum_mps2: float) -> None:
        if quantum_mps2 <= 0:
            raise ValueError("quantum_mps2 must be > 0")
        self.quantum = quantum_mps2
        self._cells: set[tuple[int, int]] = set()
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    def clear(self) -> None:
        self._cells.clear()
        self._cache = None

    def add(self, ay_mps2: float, ax_mps2: float) -> bool:
        """Add a point; True if it fell in a new cell."""
        if not (math.isfinite(ay_mps2) and math.isfinite(ax_mps2)):
            return False
        cell = (round(ay_mps2 / self.quantum), round(ax_mps2 / self.quantum))
        if cell in self._cells:
            return False
        self._cells.add(cell)
        self._cache = None
        return True

    def add_many(self, ay: np.ndarray, ax: np.ndarray) -> None:
        ok = np.isfinite(ay) & np.isfinite(ax)
        cells = np.stack([np.round(ay[ok] / self.quantum), np.round(ax[ok] / self.quantum)], 1)
        self._cells.update(map(tuple, cells.astype(int).tolist()))
        self._cache = None

    def __len__(self) -> int:
        return len(self._cells)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """(ay, ax) cell centres sorted by ay."""
        if self._cache is None:
            if self._cells:
                arr = np.array(sorted(self._cells), dtype=float) * self.quantum
                self._cache = (arr[:, 0], arr[:, 1])
            else:
                self._cache = (np.zeros(0), np.zeros(0))
        return self._cache


def shared_x_data(series: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, ...]:
    """uPlot data (x, y1, y2, ...) for scatter series with their own x values.

    x is the sorted union of all series' x; each y is NaN where its series has no point.
    Series keep their own duplicates (two points at the same ay are two entries).
    """
    xs = [np.asarray(x, float) for x, _ in series]
    total = sum(len(x) for x in xs)
    if total == 0:
        # uPlot needs at least one x; one NaN point per series draws nothing.
        return (np.zeros(1),) + tuple(np.full(1, np.nan) for _ in series)
    x_all = np.concatenate(xs)
    owner = np.concatenate([np.full(len(x), i) for i, x in enumerate(xs)])
    y_all = np.concatenate([np.asarray(y, float) for _, y in series])
    order = np.argsort(x_all, kind="stable")
    x_sorted = x_all[order]
    out = [x_sorted]
    for i in range(len(series)):
        y = np.full(total, np.nan)
        mine = owner[order] == i
        y[mine] = y_all[order][mine]
        out.append(y)
    return tuple(out)


def speed_plot_data(
    window: TimeWindow, ahead: tuple[np.ndarray, np.ndarray] | None
) -> tuple[np.ndarray, ...]:
    """uPlot data (t, speed, target, target ahead, PB on, PB off) of the live speed plot."""
    t, v, g, a = speed_with_ahead(window.data(), ahead)
    on, off = window.pb_marks()
    pad = np.full(len(t) - len(on), np.nan)
    return t, v, g, a, np.concatenate([on, pad]), np.concatenate([off, pad])


def speed_with_ahead(
    past: tuple[np.ndarray, np.ndarray, np.ndarray],
    ahead: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, ...]:
    """uPlot data (t, speed, target, target ahead): the window, then the targets to come at
    later times (NaN where a series has no point)."""
    t, v, g = past
    if ahead is None or not len(t):
        return t, v, g, np.full(len(t), np.nan)
    ta, ga = (np.asarray(a, float) for a in ahead)
    later = ta > t[-1]
    ta, ga = ta[later], ga[later]
    pad = np.full(len(ta), np.nan)
    # The line ahead starts at the newest target, so that it joins the one behind.
    first = np.full(len(t), np.nan)
    first[-1] = g[-1]
    return (
        np.concatenate([t, ta]),
        np.concatenate([v, pad]),
        np.concatenate([g, pad]),
        np.concatenate([first, ga]),
    )


class DistanceTrace:
    """Speed (and target) against distance driven, on a fixed grid (for A/B overlays)."""

    def __init__(self, step_m: float, length_m: float) -> None:
        self.step_m = step_m
        self.n = max(2, math.ceil(length_m / step_m) + 1)
        self.speed = np.full(self.n, np.nan)
        self.target = np.full(self.n, np.nan)

    def record(self, progress_m: float, speed_mps: float, target_mps: float) -> None:
        i = round(progress_m / self.step_m)
        if 0 <= i < self.n:
            self.speed[i] = speed_mps
            self.target[i] = target_mps

    def fill_from(self, progress_m: np.ndarray, speed_mps: np.ndarray) -> None:
        """A whole recorded drive at once (the human reference): the mean speed per bin."""
        i = np.round(np.asarray(progress_m, float) / self.step_m)
        ok = np.isfinite(i) & (i >= 0) & (i < self.n) & np.isfinite(speed_mps)
        idx = i[ok].astype(int)
        sums = np.bincount(idx, weights=np.asarray(speed_mps, float)[ok], minlength=self.n)
        counts = np.bincount(idx, minlength=self.n)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.speed = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)

    @property
    def x(self) -> np.ndarray:
        return self.step_m * np.arange(self.n)

    def reached(self) -> int:
        """Number of grid points up to the furthest one with data."""
        idx = np.flatnonzero(np.isfinite(self.speed))
        return int(idx[-1]) + 1 if len(idx) else 0


# ----------------------------------------------------------------------------- viser side


def _line(
    label: str, color: str, width: float = 2.0, dash: tuple[float, ...] = (), spans: bool = False
) -> dict:
    s = {"label": label, "stroke": color, "width": width, "points": {"show": False}}
    if dash:
        s["dash"] = dash
    if spans:
        s["spanGaps"] = True  # other series' x values between this one's points are no gap
    return s


def _dots(label: str, color: str, size: float = 3.0) -> dict:
    # No line: G-G points are not a path (x is sorted by ay, not by time). A dash of zero
    # length draws nothing, while the width still gives the legend its coloured marker.
    return {
        "label": label,
        "stroke": color,
        "width": 2,
        "dash": (0, 100000),
        "points": {"show": True, "size": size, "stroke": color, "fill": color, "width": 0},
    }


GG_AXES = (
    {"label": f"ay m/s² (left +); rings {', '.join(f'{r:g}' for r in RINGS_G)} g"},
    {"label": "ax m/s² (1 g = 9.81)"},
)

# viser 1.1.1 computes a uPlot chart's axes when its scales change or it is resized; the G-G
# scales are fixed, so a chart laid out before its panel had a size would keep no ticks at
# all. This page script redraws a chart whose axes found no tick spacing (private hook: the
# chart registry viser keeps for its own tests; viser is pinned).
AXES_FIX_JS = r"""
(function () {
  if (window.__ndstAxesFix) return;
  window.__ndstAxesFix = setInterval(() => {
    const reg = (window.__viserTestpoints || {}).uplots || {};
    for (const k of Object.keys(reg)) {
      const c = reg[k].chart;
      if (!c || !c.bbox || c.bbox.width <= 0) continue;
      if (c.axes.some((a) => a.show && (!a._found || !a._found[1]))) c.redraw(false, true);
    }
  }, 500);
})();
"""


@dataclass
class _Plot:
    handle: object
    n_series: int
    updates: int = 0


class PlotsView:
    """The four uPlot charts (live speed and G-G; A/B speed and G-G) and their refreshes."""

    def __init__(self, gui) -> None:  # gui: viser GuiApi, inside the container to fill
        gg_scales = {
            "x": {"time": False, "range": (-GG_RANGE_MPS2, GG_RANGE_MPS2)},
            "y": {"range": (-GG_RANGE_MPS2, GG_RANGE_MPS2)},
        }
        self._rings = friction_rings()
        rings = _dots("friction rings", COLOR_RINGS, 1.5)

        def empty(n: int) -> tuple[np.ndarray, ...]:
            return (np.zeros(1),) + tuple(np.full(1, np.nan) for _ in range(n - 1))

        self.live_speed = _Plot(
            gui.add_uplot(
                empty(6),
                (
                    {"label": "t s"},
                    _line("speed", COLOR_LIVE, spans=True),
                    _line("target", COLOR_TARGET, 1.5, (6, 4), spans=True),
                    _line("target ahead", COLOR_AHEAD, 2.0, (2, 3)),
                    _dots("PB on", COLOR_PB_ON, 11.0),
                    _dots("PB off", COLOR_PB_OFF, 11.0),
                ),
                title="Speed, last minute (m/s)",
                scales={"x": {"time": False}, "y": {"range": SPEED_RANGE_MPS}},
                axes=({"label": "t s"}, {"label": "m/s"}),
                aspect=2.2,  # with the G-G's 1.15, both legends fit a 1280x800 window
                padding=PADDING,
            ),
            6,
        )
        self.live_gg = _Plot(
            gui.add_uplot(
                empty(5),
                (
                    {"label": "ay"},
                    rings,
                    _dots("you", COLOR_LIVE, 3.0),
                    _dots("autopilot", COLOR_AUTOPILOT, 3.0),
                    _dots("now", COLOR_NOW, 9.0),
                ),
                title="G-G diagram of this drive",
                scales=gg_scales,
                axes=GG_AXES,
                aspect=1.15,
                padding=PADDING,
            ),
            5,
        )
        self.ab_speed = _Plot(
            gui.add_uplot(
                empty(5),
                (
                    {"label": "distance m"},
                    _line("A baseline", COLOR_A),
                    _line("B personal", COLOR_B),
                    _line("you", COLOR_HUMAN, 1.5),
                    _line("target", COLOR_TARGET, 1.5, (6, 4)),
                ),
                title="A/B: speed against distance (m/s)",
                scales={"x": {"time": False}, "y": {"range": SPEED_RANGE_MPS}},
                axes=({"label": "distance m"}, {"label": "m/s"}),
                aspect=2.2,
                padding=PADDING,
                visible=False,
            ),
            5,
        )
        self.ab_gg = _Plot(
            gui.add_uplot(
                empty(5),
                (
                    {"label": "ay"},
                    rings,
                    _dots("A baseline", COLOR_A),
                    _dots("B personal", COLOR_B),
                    _dots("you", COLOR_HUMAN, 2.0),
                ),
                title="A/B: G-G diagrams",
                scales=gg_scales,
                axes=GG_AXES,
                aspect=1.15,
                padding=PADDING,
                visible=False,
            ),
            5,
        )

    def show_ab(self, ab: bool) -> None:
        for p in (self.live_speed, self.live_gg):
            p.handle.visible = not ab
        for p in (self.ab_speed, self.ab_gg):
            p.handle.visible = ab

    @staticmethod
    def _set(plot: _Plot, data: tuple[np.ndarray, ...]) -> None:
        assert len(data) == plot.n_series
        plot.handle.data = data
        plot.updates += 1

    def update_live(
        self,
        window: TimeWindow,
        clouds: SourceClouds,
        now: tuple[float, float],
        ahead: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """`ahead`: a guided take's targets to come (times, targets), drawn after the past."""
        if len(window):
            self._set(self.live_speed, speed_plot_data(window, ahead))
        series = [self._rings] + [clouds.clouds[k].points() for k in SourceClouds.SOURCES]
        series.append((np.array([now[0]]), np.array([now[1]])))
        self._set(self.live_gg, shared_x_data(series))

    def update_ab(
        self,
        a: DistanceTrace,
        b: DistanceTrace,
        human: DistanceTrace | None,
        clouds: Sequence[GGCloud],
    ) -> None:
        n = max(a.reached(), b.reached(), 2)
        target = np.where(np.isfinite(b.target), b.target, a.target)
        ref = human.speed[:n] if human is not None else np.full(n, np.nan)
        if len(ref) < n:
            ref = np.concatenate([ref, np.full(n - len(ref), np.nan)])
        self._set(self.ab_speed, (a.x[:n], a.speed[:n], b.speed[:n], ref, target[:n]))
        self._set(self.ab_gg, shared_x_data([self._rings] + [c.points() for c in clouds]))

    @property
    def updates(self) -> int:
        return sum(p.updates for p in (self.live_speed, self.live_gg, self.ab_speed, self.ab_gg))
