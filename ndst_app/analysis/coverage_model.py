"""What a coverage report is: its configuration (speed bands, phases, minimums) and the
result (`Coverage`: seconds per band and phase, launches, curve approaches, the gaps).
ndst_app/analysis/coverage.py counts it."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["PHASES", "Coverage", "CoverageConfig", "band_labels"]

PHASES: tuple[str, ...] = ("accelerating", "cruising", "braking")


@dataclass(frozen=True)
class CoverageConfig:
    """What counts as covered. Defaults suit the paper's tracks (targets up to 30 m/s)."""

    # Band edges, increasing; below the first is standstill (not a band), at or above the
    # last falls in no band.
    speed_bands_mps: tuple[float, ...] = (0.5, 8.0, 15.0, 22.0, 28.0, 60.0)
    # Where the speed is not held, the phase is read from ax averaged over this centred
    # window (within one drive; 0 = each row's own ax).
    phase_window_s: float = 2.0
    # Averaged ax (or a held speed's trend) above this is accelerating, below its negative
    # braking, in between cruising. Low on purpose: style A accelerates at 0.04-0.08 m/s^2
    # from 25 to 30 m/s, and a scripted cruise's averaged ax stays near 0.02.
    accel_threshold_mps2: float = 0.03
    # The speed is held where, over this centred window, it stays within hold_range_mps ...
    hold_window_s: float = 4.0
    # ... of its own range (max - min): a keyboard driver's throttle pulses (about 1 s of
    # key, then coasting) make a sawtooth of about this much.
    hold_range_mps: float = 1.5
    # A held speed's phase is the sign of its least-squares trend over this centred window:
    # long enough that pulses of a few seconds average out, short enough to follow a
    # driver's change of mind. 0 = a held speed is always cruising.
    trend_window_s: float = 12.0
    # A (band, phase) cell with less time than this is a gap.
    min_seconds_per_cell: float = 10.0
    # Launches needed: a standstill followed, in the same drive, by reaching launch_speed_mps.
    min_launches: int = 3
    # Curve approaches needed: entries from a straight into an arc of the track.
    min_curve_approaches: int = 4
    # Rows per second of arrays given to coverage_of_arrays (sessions use their own meta).
    control_hz: float = 20.0
    # The speed that ends a launch (the paper's style shows between standstill and here).
    launch_speed_mps: float = 8.0

    def __post_init__(self) -> None:
        edges = self.speed_bands_mps
        if len(edges) < 2 or not all(math.isfinite(e) for e in edges):
            raise ValueError(f"CoverageConfig: speed_bands_mps needs >= 2 finite edges: {edges}")
        if edges[0] <= 0 or any(b <= a for a, b in zip(edges, edges[1:], strict=False)):
            raise ValueError(
                f"CoverageConfig: speed_bands_mps must be positive and increasing: {edges}"
            )
        windows = (self.phase_window_s, self.hold_window_s, self.trend_window_s)
        if not (
            self.accel_threshold_mps2 >= 0
            and self.min_seconds_per_cell >= 0
            and self.hold_range_mps >= 0
            and all(math.isfinite(w) and w >= 0 for w in windows)
        ):
            raise ValueError(
                "CoverageConfig: accel_threshold_mps2, min_seconds_per_cell, hold_range_mps, "
                "phase_window_s, hold_window_s and trend_window_s must be finite and >= 0"
            )
        if self.min_launches < 0 or self.min_curve_approaches < 0:
            raise ValueError("CoverageConfig: min_launches and min_curve_approaches must be >= 0")
        if not (math.isfinite(self.control_hz) and self.control_hz > 0):
            raise ValueError(f"CoverageConfig: control_hz must be > 0, got {self.control_hz}")
        if not self.launch_speed_mps > edges[0]:
            raise ValueError(
                f"CoverageConfig: launch_speed_mps ({self.launch_speed_mps}) must exceed the "
                f"standstill speed ({edges[0]})"
            )

    @property
    def standstill_mps(self) -> float:
        return self.speed_bands_mps[0]


def fmt_num(x: float) -> str:
    return f"{x:g}"


def band_labels(cfg: CoverageConfig) -> list[str]:
    """The band labels in speed order: "0.5-8", "8-15", ..."""
    e = cfg.speed_bands_mps
    return [f"{fmt_num(a)}-{fmt_num(b)}" for a, b in zip(e, e[1:], strict=False)]


def floor_tenth(x: float) -> str:
    # Rounded down, so that 9.96 s never reads as the "10 s" it falls short of.
    return fmt_num(math.floor(x * 10 + 1e-9) / 10)


@dataclass(frozen=True)
class Coverage:
    """What the data covers. Seconds count rows times the control period."""

    cells: dict[str, dict[str, float]]  # band label -> phase -> seconds
    standstill_s: float  # time below the first band edge
    launches: int  # standstills followed by reaching launch_speed_mps in the same drive
    curve_approaches: int  # forward entries into arcs; 0 where the track is unknown
    total_s: float  # all rows counted, including those in no cell
    gaps: list[str]  # human-readable, one per cell or count below its minimum
    notes: list[str] = field(default_factory=list)  # remarks that are not gaps (unknown track)
    config: CoverageConfig = field(default_factory=CoverageConfig)  # the minimums applied
    # Rows the caller left out (personalize's excursions off the road), seconds: not counted.
    left_out_s: float = 0.0

    def ok(self) -> bool:
        """Whether no gap was found."""
        return not self.gaps

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (fresh copies of the containers)."""
        return {
            "cells": {band: dict(phases) for band, phases in self.cells.items()},
            "standstill_s": self.standstill_s,
            "launches": self.launches,
            "curve_approaches": self.curve_approaches,
            "total_s": self.total_s,
            "gaps": list(self.gaps),
            "notes": list(self.notes),
            "left_out_s": self.left_out_s,
            "ok": self.ok(),
            "config": {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self.config).items()
            },
        }

    def table(self) -> str:
        """A text table (rows bands, columns phases, seconds; * marks a gap), then the gaps."""
        cfg = self.config
        width = max([len("band m/s")] + [len(b) for b in self.cells])
        cols = [max(len(p), 8) for p in PHASES]
        lines = [
            "  ".join(
                [
                    f"{'band m/s':<{width}}",
                    *(f"{p:>{w}}" for p, w in zip(PHASES, cols, strict=True)),
                ]
            )
        ]
        for band, phases in self.cells.items():
            cells = []
            for p, w in zip(PHASES, cols, strict=True):
                s = phases.get(p, 0.0)
                mark = "*" if s < cfg.min_seconds_per_cell else " "
                cells.append(f"{s:>{w - 1}.1f}{mark}")
            lines.append("  ".join([f"{band:<{width}}", *cells]).rstrip())
        lines.append(f"* below {fmt_num(cfg.min_seconds_per_cell)} s")
        lines.append(
            f"standstill {self.standstill_s:.1f} s, "
            f"launches {self.launches} (need {cfg.min_launches}), "
            f"curve approaches {self.curve_approaches} (need {cfg.min_curve_approaches}), "
            f"total {self.total_s:.1f} s"
        )
        if self.gaps:
            lines.append(f"gaps ({len(self.gaps)}):")
            lines.extend(f"  - {g}" for g in self.gaps)
        else:
            lines.append("no gaps")
        if self.notes:
            lines.append("notes:")
            lines.extend(f"  - {n}" for n in self.notes)
        return "\n".join(lines)
