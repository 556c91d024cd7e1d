"""The loop's figures as rates over recent windows, for the Stats tab and the bench.

Counts since the start (39,782 plot updates) say nothing about now; each figure here is over
a window that slides with the wall clock: the step period's percentiles over the last 10 s,
steps behind schedule per minute, plot updates per second.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

PERIOD_WINDOW_S = 10.0  # step periods and work times: the last this many seconds
BEHIND_WINDOW_S = 60.0  # steps behind schedule: counted over the last minute
PLOT_WINDOW_S = 10.0  # plot updates per second: over the last this many seconds


def percentile(values: Iterable[float], q: float) -> float | None:
    """The q-th percentile (0-100, linear between ranks), None without values."""
    s = sorted(values)
    if not s:
        return None
    k = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


@dataclass(frozen=True)
class Rates:
    """The Stats tab's figures at one moment (None: nothing measured in the window yet)."""

    window_s: float  # the period window actually covered (shorter just after a start)
    steps: int  # steps in that window
    period_ms_p50: float | None
    period_ms_p95: float | None
    period_ms_p99: float | None
    work_ms_p50: float | None
    work_ms_p95: float | None
    behind_per_min: float  # steps that started more than a step late, per minute
    plot_updates_per_s: float  # plot data sent to the GUI, per second


class LoopStats:
    """Per-step timings and events, stamped with the wall clock (seconds, any origin)."""

    def __init__(self) -> None:
        self._steps: deque[tuple[float, float, float]] = deque()  # (t, period ms, work ms)
        self._behind: deque[float] = deque()
        self._plots: deque[tuple[float, int]] = deque()  # (t, cumulative updates)
        self._first_s: float | None = None
        self.behind_total = 0  # steps behind schedule since the start (the bench's count)

    def add_step(self, t_s: float, period_ms: float, work_ms: float) -> None:
        if self._first_s is None:
            self._first_s = t_s
        self._steps.append((t_s, period_ms, work_ms))
        self._trim(t_s)

    def add_behind(self, t_s: float) -> None:
        self.behind_total += 1
        self._behind.append(t_s)
        self._trim(t_s)

    def add_plot_count(self, t_s: float, updates_total: int) -> None:
        """The plots' cumulative update count now (sampled, e.g. once a second)."""
        self._plots.append((t_s, updates_total))
        self._trim(t_s)

    def _trim(self, now_s: float) -> None:
        while self._steps and self._steps[0][0] < now_s - PERIOD_WINDOW_S:
            self._steps.popleft()
        while self._behind and self._behind[0] < now_s - BEHIND_WINDOW_S:
            self._behind.popleft()
        # Keep one sample at or before the window's start, so the rate spans all of it.
        while len(self._plots) > 1 and self._plots[1][0] <= now_s - PLOT_WINDOW_S:
            self._plots.popleft()

    def steps_after(self, t_s: float) -> list[tuple[float, float, float]]:
        """(t, period ms, work ms) of the steps in the window that started after t_s."""
        return [step for step in self._steps if step[0] > t_s]

    def rates(self, now_s: float) -> Rates:
        self._trim(now_s)
        periods = [p for _, p, _ in self._steps]
        work = [w for _, _, w in self._steps]
        start = self._first_s if self._first_s is not None else now_s
        behind_span_s = min(BEHIND_WINDOW_S, max(now_s - start, 1.0))
        plots = 0.0
        if len(self._plots) >= 2:
            (t0, n0), (t1, n1) = self._plots[0], self._plots[-1]
            plots = (n1 - n0) / (t1 - t0) if t1 > t0 else 0.0
        return Rates(
            window_s=min(PERIOD_WINDOW_S, max(0.0, now_s - start)),
            steps=len(periods),
            period_ms_p50=percentile(periods, 50),
            period_ms_p95=percentile(periods, 95),
            period_ms_p99=percentile(periods, 99),
            work_ms_p50=percentile(work, 50),
            work_ms_p95=percentile(work, 95),
            behind_per_min=len(self._behind) * 60.0 / behind_span_s,
            plot_updates_per_s=plots,
        )
