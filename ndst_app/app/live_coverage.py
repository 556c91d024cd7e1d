"""Coverage while recording: the driver's saved sessions plus the take being recorded.

The saved part is computed once per change (in the background), the take is recomputed from
its rows about once a second, and the two are summed cell by cell. The minimums come from the
same CoverageConfig that Personalize applies, and the take's excursions off the road are left
out by the same rule (`analysis.training_rows.excursion_rows`), so "covered" here means
covered there. An excursion also takes back the seconds that led to it, as Personalize does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ndst_app.analysis.coverage import (
    PHASES,
    Coverage,
    CoverageConfig,
    band_labels,
    coverage_of_arrays,
)
from ndst_app.analysis.metrics import DEFAULT_WHEEL_TRACK_M, off_road_mask
from ndst_app.analysis.training_rows import IntentConfig, excursion_rows
from ndst_app.sim.track import Track


@dataclass(frozen=True)
class CoverageView:
    """Summed coverage and what is still missing, ready to show."""

    cells: dict[str, dict[str, float]]  # band -> phase -> seconds
    launches: int
    curve_approaches: int
    total_s: float
    missing: list[str]  # human-readable, most useful first
    config: CoverageConfig
    left_out_s: float = 0.0  # excursions off the road (with their margins): not counted

    @property
    def ok(self) -> bool:
        return not self.missing


def merge(parts: Sequence[Coverage], cfg: CoverageConfig | None = None) -> CoverageView:
    """Sum coverages (same config) and list what is below the minimums."""
    cfg = cfg or (parts[0].config if parts else CoverageConfig())
    cells = {band: {p: 0.0 for p in PHASES} for band in band_labels(cfg)}
    for c in parts:
        for band, phases in c.cells.items():
            for p, s in phases.items():
                cells.setdefault(band, {q: 0.0 for q in PHASES})[p] += s
    launches = sum(c.launches for c in parts)
    curves = sum(c.curve_approaches for c in parts)
    total = sum(c.total_s for c in parts)
    left_out_s = sum(c.left_out_s for c in parts)
    need = cfg.min_seconds_per_cell
    missing = []
    if launches < cfg.min_launches:
        missing.append(f"launches from standstill: {launches} of {cfg.min_launches}")
    if curves < cfg.min_curve_approaches:
        missing.append(f"curve approaches: {curves} of {cfg.min_curve_approaches}")
    # Emptiest cells first: those are what the next lap should be about.
    short = sorted(
        ((s, band, p) for band, phases in cells.items() for p, s in phases.items() if s < need),
        key=lambda t: t[0],
    )
    missing += [f"{p} at {band} m/s: {s:.1f} of {need:g} s" for s, band, p in short]
    return CoverageView(
        cells={b: {p: round(s, 3) for p, s in ph.items()} for b, ph in cells.items()},
        launches=launches,
        curve_approaches=curves,
        total_s=round(total, 3),
        missing=missing,
        config=cfg,
        left_out_s=round(left_out_s, 3),
    )


class LiveCoverage:
    """Rows of the current take, and the coverage of the saved sessions.

    `excursions`: the margins of an excursion off the road (Personalize's `IntentConfig`);
    None counts every row, as Personalize does with `leave_out_excursions` off.
    """

    def __init__(
        self,
        cfg: CoverageConfig | None = None,
        excursions: IntentConfig | None = None,
        wheel_track_m: float = DEFAULT_WHEEL_TRACK_M,
    ) -> None:
        self.cfg = cfg or CoverageConfig()
        self.excursions = excursions
        self.wheel_track_m = wheel_track_m
        self.saved: Coverage | None = None
        self._segment_id = 0
        self.clear_take()

    def clear_take(self) -> None:
        self._speed: list[float] = []
        self._ax: list[float] = []
        self._station: list[float] = []
        self._offset: list[float] = []
        self._t: list[float] = []
        self._segment: list[int] = []

    def add_row(
        self,
        speed_mps: float,
        ax_mps2: float,
        station_m: float,
        lateral_offset_m: float = 0.0,
        t_s: float = 0.0,
    ) -> None:
        """One recorded row (`t_s`, the session's time, places the excursions' margins)."""
        self._speed.append(speed_mps)
        self._ax.append(ax_mps2)
        self._station.append(station_m)
        self._offset.append(lateral_offset_m)
        self._t.append(t_s)
        self._segment.append(self._segment_id)

    def break_segment(self) -> None:
        """A pause or a jump: launches and curve entries are not pieced together across it."""
        self._segment_id += 1

    @property
    def take_rows(self) -> int:
        return len(self._speed)

    def take(self, track: Track | None) -> Coverage:
        left_out = None
        if self.excursions is not None and track is not None and self._speed:
            off = off_road_mask(np.asarray(self._offset), track, self.wheel_track_m)
            c = self.excursions
            left_out = excursion_rows(
                np.asarray(self._t), off, c.excursion_before_s, c.excursion_after_s
            )
        return coverage_of_arrays(
            np.asarray(self._speed),
            np.asarray(self._ax),
            np.asarray(self._station),
            track,
            self.cfg,
            segment_ids=np.asarray(self._segment),
            left_out=left_out,
        )

    def view(self, track: Track | None) -> CoverageView:
        parts = [c for c in (self.saved,) if c is not None]
        if self._speed:
            parts.append(self.take(track))
        return merge(parts, self.cfg)
