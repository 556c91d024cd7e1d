"""The report's figures, after the paper's: G-G diagrams, speed and controls against
distance, accelerations along the track, and the PBs' training curves.

matplotlib with the Agg backend only (no display). Every figure is written at a fixed size
in pixels (no tight bounding box), so the report can state it and a test can check it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from ndst_app.analysis.metrics import (  # noqa: E402
    TARGET_FRACTION,
    convex_hull,
    curve_exit_spans,
    gg_area,
)
from ndst_app.reproduce.figure_base import (  # noqa: E402
    DPI,
    ROAD_TYPES,
    DriveData,
    FigureInfo,
    drive_data,
    new_figure,
    no_data,
    save_figure,
)
from ndst_app.sim.track import Track  # noqa: E402

__all__ = [
    "DPI",
    "ROAD_TYPES",
    "DriveData",
    "FigureInfo",
    "curve_exit_stations",
    "curve_exits",
    "drive_data",
    "gg_grid",
    "speed_along_track",
    "speed_and_controls",
    "track_view",
    "training_curves",
]

# ----------------------------------------------------------------------------- G-G


def _gg_limit(drives: Sequence[DriveData]) -> float:
    values = [np.abs(d.ax_mps2) for d in drives] + [np.abs(d.ay_mps2) for d in drives]
    flat = np.concatenate(values) if values else np.zeros(0)
    flat = flat[np.isfinite(flat)]
    top = float(np.percentile(flat, 99.9)) if len(flat) else 0.0
    return max(3.0, math.ceil(top + 0.5))


def gg_grid(
    out_dir: Path,
    file: str,
    title: str,
    caption: str,
    drives: Sequence[DriveData],
    roads: Sequence[str] = ROAD_TYPES,
    width_px: int = 1200,
    row_px: int = 380,
) -> FigureInfo:
    """One row per drive, one column per road type: ay across, ax up, hull and its area."""
    height = max(1, len(drives)) * row_px + 60
    fig, axes = new_figure(width_px, height, max(1, len(drives)), len(roads))
    lim = _gg_limit(drives)
    for i, d in enumerate(drives):
        for j, road in enumerate(roads):
            ax = axes[i][j]
            m = d.road_mask(road) & np.isfinite(d.ax_mps2) & np.isfinite(d.ay_mps2)
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
            for r in range(2, int(lim) + 1, 2):
                ax.add_patch(plt.Circle((0, 0), r, fill=False, color="0.85", lw=0.6))
            ax.axhline(0, color="0.8", lw=0.5)
            ax.axvline(0, color="0.8", lw=0.5)
            if i == len(drives) - 1:
                ax.set_xlabel("ay, m/s² (left +)")
            if j == 0:
                ax.set_ylabel(f"{d.name}\nax, m/s²")
            if i == 0:
                ax.set_title(road)
            if not np.any(m):
                no_data(ax)
                continue
            ay, axx = d.ay_mps2[m], d.ax_mps2[m]
            ax.scatter(ay, axx, s=1.5, color=d.color, alpha=0.25, rasterized=True, lw=0)
            hull = convex_hull(np.column_stack([ay, axx]))
            if len(hull) >= 3:
                closed = np.vstack([hull, hull[:1]])
                ax.plot(closed[:, 0], closed[:, 1], color=d.color, lw=1.0)
            area = gg_area(axx, ay)
            ax.text(
                0.03,
                0.95,
                f"area {area:.1f}\nn={int(np.sum(m))}",
                transform=ax.transAxes,
                va="top",
                fontsize=8,
            )
    if not drives:
        for ax in axes[0]:
            no_data(ax)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.09, right=0.98, top=1 - 80 / height, bottom=60 / height, wspace=0.15)
    return save_figure(fig, out_dir, file, title, caption)


# ----------------------------------------------------------------------------- speed and controls


def reach_distance(progress: np.ndarray, speed: np.ndarray, target: np.ndarray, origin: int):
    """Progress where speed first reaches 95 % of the target from row `origin` on (or None)."""
    if origin >= len(speed):
        return None
    goal = TARGET_FRACTION * float(target[origin])
    hits = np.flatnonzero(speed[origin:] >= goal)
    return float(progress[origin + int(hits[0])]) if len(hits) and goal > 0 else None


def speed_and_controls(
    out_dir: Path,
    file: str,
    title: str,
    caption: str,
    drives: Sequence[DriveData],
    paper_marks: Mapping[str, float] | None = None,
    width_px: int = 1400,
    height_px: int = 900,
) -> FigureInfo:
    """Speed (with the target), throttle and brake against distance; each drive's distance
    to the target marked by a vertical line in its colour, the paper's as grey dots."""
    fig, axes = new_figure(
        width_px, height_px, 3, 1, sharex=True, gridspec_kw={"height_ratios": [2.2, 1, 1]}
    )
    sp, th, br = axes[0][0], axes[1][0], axes[2][0]
    for d in drives:
        if not len(d):
            continue
        x = d.progress_m - d.progress_m[0]
        sp.plot(x, d.speed_mps, color=d.color, ls=d.linestyle, lw=1.2, label=d.name)
        th.plot(x, d.throttle, color=d.color, ls=d.linestyle, lw=0.9)
        br.plot(x, d.brake, color=d.color, ls=d.linestyle, lw=0.9)
        still = np.flatnonzero(d.speed_mps < 0.5)
        origin = int(still[0]) if len(still) else 0
        reach = reach_distance(x, d.speed_mps, d.target_mps, origin)
        if reach is not None:
            sp.axvline(reach, color=d.color, ls=":", lw=1.0)
            sp.annotate(
                f"{reach - x[origin]:.0f} m",
                (reach, 2 + 2.5 * drives.index(d)),
                color=d.color,
                fontsize=8,
                rotation=90,
                ha="right",
            )
    if drives and len(drives[0]):
        x0 = drives[0].progress_m - drives[0].progress_m[0]
        sp.plot(x0, drives[0].target_mps, color="0.4", ls="--", lw=0.8, label="target")
    for label, dist in (paper_marks or {}).items():
        sp.axvline(dist, color="0.6", ls=(0, (1, 3)), lw=1.2)
        sp.text(
            dist,
            sp.get_ylim()[1] * 0.97,
            f"paper {label}: {dist:.0f} m ",
            color="0.4",
            fontsize=8,
            va="top",
            ha="right",
            rotation=90,
        )
    sp.set_ylabel("speed, m/s")
    th.set_ylabel("throttle")
    br.set_ylabel("brake")
    br.set_xlabel("distance, m")
    th.set_ylim(-0.05, 1.05)
    br.set_ylim(-0.05, 1.05)
    if any(len(d) for d in drives):
        sp.legend(loc="lower right", fontsize=8)
    else:
        no_data(sp)
    for ax in (sp, th, br):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.93, hspace=0.08)
    return save_figure(fig, out_dir, file, title, caption)


def curve_exit_stations(track: Track) -> list[float]:
    """Stations where an arc hands over to a straight (the metrics' curve exits)."""
    return [exit_m for exit_m, _ in curve_exit_spans(track)]


def curve_exits(
    out_dir: Path,
    file: str,
    title: str,
    caption: str,
    drives: Sequence[DriveData],
    track: Track,
    max_exits: int = 4,
    window_m: tuple[float, float] = (-300.0, 400.0),
    paper_marks: Mapping[str, float] | None = None,
    width_px: int = 1400,
    height_px: int = 900,
) -> FigureInfo:
    """Speed, throttle and brake around each curve exit the drives passed (distance 0 is the
    exit), each drive's distance back to 95 % of the target marked."""
    exits = [e for e in curve_exit_stations(track) if _passed(drives, e)][:max_exits]
    ncols = max(1, len(exits))
    fig, axes = new_figure(
        width_px,
        height_px,
        3,
        ncols,
        sharex=True,
        sharey="row",
        gridspec_kw={"height_ratios": [2.2, 1, 1]},
    )
    for j, e in enumerate(exits):
        sp, th, br = axes[0][j], axes[1][j], axes[2][j]
        for k, d in enumerate(drives):
            rel = d.along_m - e
            m = (rel >= window_m[0]) & (rel <= window_m[1])
            if not np.any(m):
                continue
            sp.plot(
                rel[m],
                d.speed_mps[m],
                color=d.color,
                ls=d.linestyle,
                lw=1.2,
                label=d.name if j == 0 else None,
            )
            th.plot(rel[m], d.throttle[m], color=d.color, ls=d.linestyle, lw=0.9)
            br.plot(rel[m], d.brake[m], color=d.color, ls=d.linestyle, lw=0.9)
            after = np.flatnonzero(rel >= 0)
            if len(after):
                i0 = int(after[0])
                reach = reach_distance(rel, d.speed_mps, d.target_mps, i0)
                if reach is not None and reach <= window_m[1]:
                    sp.axvline(reach, color=d.color, ls=":", lw=1.0)
                    sp.annotate(
                        f"{reach:.0f} m",
                        (reach, 5 + 1.6 * k),
                        color=d.color,
                        fontsize=7,
                        rotation=90,
                        ha="right",
                    )
        sp.axvline(0, color="0.3", lw=0.8)
        for label, dist in (paper_marks or {}).items():
            sp.axvline(dist, color="0.6", ls=(0, (1, 3)), lw=1.2)
            sp.text(dist, 1, f" paper {label}", color="0.4", fontsize=7, rotation=90)
        sp.set_title(f"exit at {e:.0f} m")
        br.set_xlabel("distance from the curve exit, m")
        for ax in (sp, th, br):
            ax.grid(alpha=0.3)
    if not exits:
        no_data(axes[0][0], "no curve exit in these drives")
    axes[0][0].set_ylabel("speed, m/s")
    axes[1][0].set_ylabel("throttle")
    axes[2][0].set_ylabel("brake")
    axes[1][0].set_ylim(-0.05, 1.05)
    axes[2][0].set_ylim(-0.05, 1.05)
    if exits and axes[0][0].get_legend_handles_labels()[0]:
        axes[0][0].legend(loc="lower right", fontsize=7)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.92, hspace=0.08, wspace=0.05)
    return save_figure(fig, out_dir, file, title, caption)


def _passed(drives: Sequence[DriveData], station: float) -> bool:
    return any(len(d) and np.any(d.along_m >= station + 20) for d in drives)


def speed_along_track(
    out_dir: Path,
    file: str,
    title: str,
    caption: str,
    drives: Sequence[DriveData],
    track: Track,
    width_px: int = 1400,
    height_px: int = 500,
) -> FigureInfo:
    """Speed against station with the curves shaded (left blue, right red)."""
    fig, axes = new_figure(width_px, height_px, 1, 1)
    ax = axes[0][0]
    end = max((float(np.max(d.along_m)) for d in drives if len(d)), default=track.length_m)
    for p in track.pieces:
        if p.kind == "arc" and p.start_station_m < end:
            color = "tab:blue" if p.curvature_1pm > 0 else "tab:red"
            ax.axvspan(p.start_station_m, p.start_station_m + p.length_m, color=color, alpha=0.08)
    for d in drives:
        if len(d):
            ax.plot(d.along_m, d.speed_mps, color=d.color, ls=d.linestyle, lw=1.1, label=d.name)
    if drives and len(drives[0]):
        ax.plot(
            drives[0].along_m, drives[0].target_mps, color="0.4", ls="--", lw=0.8, label="target"
        )
        ax.legend(loc="lower right", fontsize=8)
    else:
        no_data(ax)
    ax.set_xlabel("station, m (shaded: left curves blue, right curves red)")
    ax.set_ylabel("speed, m/s")
    ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.88, bottom=0.12)
    return save_figure(fig, out_dir, file, title, caption)


# ----------------------------------------------------------------------------- track view


def track_view(
    out_dir: Path,
    file: str,
    title: str,
    caption: str,
    panels: Sequence[DriveData],
    track: Track | None,
    width_px: int = 1400,
    height_px: int = 700,
) -> FigureInfo:
    """The car's path seen from above, coloured by longitudinal acceleration (the paper
    showed the same in 3D); one panel per drive, one colour scale for all. `track` is drawn
    under panels whose drive does not name its own."""
    n = max(1, len(panels))
    fig, axes = new_figure(width_px, height_px, 1, n)
    values = [d.ax_mps2[np.isfinite(d.ax_mps2)] for d in panels if len(d)]
    flat = np.concatenate(values) if values else np.zeros(0)
    lim = max(0.5, float(np.percentile(np.abs(flat), 99))) if len(flat) else 1.0
    norm = plt.Normalize(-lim, lim)
    mappable = None
    for ax, d in zip(axes[0], panels, strict=False):
        road = d.track or track  # each panel on its own road when it knows it
        if road is not None:
            _, x, y, _, _ = road.sample(5.0)
            ax.plot(x, y, color="0.8", lw=2.5, solid_capstyle="round", zorder=0)
        ax.set_aspect("equal")
        ax.set_title(d.name, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        if len(d) < 2:
            no_data(ax)
            continue
        pts = np.column_stack([d.x_m, d.y_m])
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        # A jump between pooled sessions is not a path: leave it out.
        keep = np.hypot(*(segs[:, 1] - segs[:, 0]).T) < 10.0
        # Red braking, blue accelerating, yellow cruising: visible on the grey road.
        lc = LineCollection(segs[keep], cmap="RdYlBu", norm=norm, linewidths=3.0)
        lc.set_array(d.ax_mps2[:-1][keep])
        ax.add_collection(lc)
        ax.autoscale_view()
        mappable = lc
    if not panels:
        no_data(axes[0][0])
    if mappable is not None:
        bar = fig.colorbar(mappable, ax=list(axes[0]), shrink=0.8, pad=0.02)
        bar.set_label("ax, m/s² (blue: accelerating, yellow: cruising, red: braking)")
    fig.suptitle(title)
    return save_figure(fig, out_dir, file, title, caption)


# ----------------------------------------------------------------------------- training


def training_curves(
    out_dir: Path,
    file: str,
    title: str,
    caption: str,
    histories: Mapping[str, Sequence[Mapping[str, Any]]],
    colors: Mapping[str, str] | None = None,
    width_px: int = 1000,
    height_px: int = 500,
) -> FigureInfo:
    """Training and validation loss (scaled-action MSE) per epoch, log scale."""
    fig, axes = new_figure(width_px, height_px, 1, 1)
    ax = axes[0][0]
    drawn = False
    for name, history in histories.items():
        epochs = [h["epoch"] for h in history]
        if not epochs:
            continue
        color = (colors or {}).get(name)
        ax.plot(
            epochs,
            [h["train_loss"] for h in history],
            color=color,
            ls="--",
            marker=".",
            label=f"{name} train",
        )
        ax.plot(
            epochs,
            [h["val_loss"] for h in history],
            color=color,
            marker="o",
            label=f"{name} validation",
        )
        drawn = True
    if drawn:
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        no_data(ax, "no training history")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (MSE on scaled actions)")
    ax.grid(alpha=0.3, which="both")
    fig.suptitle(title)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.9, bottom=0.12)
    return save_figure(fig, out_dir, file, title, caption)
