"""How often each training row is shown to the PB per epoch: rare situations more often.

A five-minute take is mostly cruising at middling speed. The few seconds near the driver's
top speed, the launch from standstill and the braking before a tight curve are a small share
of the rows, so the MSE hardly weighs them and the PB answers there with the average of
everything else (on a gentle driver: levelling off well below the speed the take reached).
Rows are put into bands by situation (speed band x pedal phase x road ahead) here;
`nn.balance` then repeats the rows of rare bands in each training epoch.

Only numpy: runs without torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BalanceConfig:
    """The bands rows are balanced over."""

    # Speed band edges: standing, launch, town, country road, fast road, top speed.
    speed_edges_mps: tuple[float, ...] = (0.5, 8.0, 15.0, 22.0, 28.0)
    # Signed intended pedal (throttle - brake): braking below, accelerating above, else holding.
    pedal_edges: tuple[float, ...] = (-0.05, 0.05)
    # Sharpest |curvature| in the road ahead: straight, a long arc (R > 250 m), a curve.
    curvature_edges_per_m: tuple[float, ...] = (1.0 / 1000.0, 1.0 / 250.0)

    def __post_init__(self) -> None:
        for name in ("speed_edges_mps", "pedal_edges", "curvature_edges_per_m"):
            edges = np.asarray(getattr(self, name), float)
            if edges.ndim != 1 or not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
                raise ValueError(f"BalanceConfig.{name} must be increasing finite numbers")


def band_ids(
    speed_mps: np.ndarray,
    pedal: np.ndarray,
    curvature_ahead_per_m: np.ndarray,
    cfg: BalanceConfig = BalanceConfig(),
) -> np.ndarray:
    """One integer band id per row (speed band x pedal phase x road ahead)."""
    v = np.digitize(np.nan_to_num(np.asarray(speed_mps, float)), cfg.speed_edges_mps)
    p = np.digitize(np.nan_to_num(np.asarray(pedal, float)), cfg.pedal_edges)
    k = np.digitize(np.nan_to_num(np.abs(curvature_ahead_per_m)), cfg.curvature_edges_per_m)
    n_p, n_k = len(cfg.pedal_edges) + 1, len(cfg.curvature_edges_per_m) + 1
    return (v * n_p + p) * n_k + k
