"""The 3D view: the road from the same meshes as the camera image, the cars, a chase camera.

The scene is shared by every tab; the camera is each tab's own (a watcher may orbit while the
driver chases). The chase camera sits behind the car along a smoothed heading, so the view
does not shake with every steering correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ndst_app.config import VehicleConfig
from ndst_app.sim.road_mesh import road_meshes
from ndst_app.sim.track import Track

GRASS_RGB = (88, 140, 62)
SKY_TOP_RGB = (74, 134, 200)  # the zenith of the 3D view's sky (a screen-space gradient)
SKY_HORIZON_RGB = (214, 230, 244)  # the sky just above the horizon
HAZE_RGB = (132, 168, 112)  # below the horizon, past the end of the ground mesh
CAR_RGB = (214, 48, 49)  # the car being driven (human, autopilot, or B in A/B)
GHOST_RGB = (20, 100, 230)  # A (the baseline) in A/B
# A is drawn a little larger and half see-through: where the two cars overlap (they start on
# the same spot) B shows inside A instead of the two boxes flickering into each other.
GHOST_OPACITY = 0.6
GHOST_SCALE = 1.06
LABEL_HEIGHTS_M = (2.6, 3.5)  # B's and A's labels, one above the other when the cars meet
# The browser's depth buffer is coarser than pybullet's: lift the markings a little more.
MARKING_LIFT_M = {"surface": 0.0, "edge_lines": 0.04, "centre_dashes": 0.07}


@dataclass(frozen=True)
class ChaseConfig:
    """Where the chase camera sits relative to the car."""

    behind_m: float = 11.0  # distance behind the car
    height_m: float = 4.5  # above the road
    look_ahead_m: float = 8.0  # the point looked at, ahead of the car
    heading_smoothing: float = 0.25  # share of the heading error taken per update


def yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    """wxyz of a rotation about +z."""
    return (math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0))


def chase_pose(
    x_m: float, y_m: float, yaw_rad: float, cfg: ChaseConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, look-at point) behind a car at this pose."""
    fwd = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    car = np.array([x_m, y_m, 0.0])
    position = car - cfg.behind_m * fwd + np.array([0.0, 0.0, cfg.height_m])
    look_at = car + cfg.look_ahead_m * fwd + np.array([0.0, 0.0, 1.0])
    return position, look_at


def sky_gradient(height_px: int = 256) -> np.ndarray:
    """The 3D view's background: sky from the top to the middle, grass-coloured haze below
    (where the ground mesh ends before the horizon), instead of viser's white."""
    t = np.linspace(0.0, 1.0, height_px)[:, None]
    top, horizon, haze = (np.array(c, float) for c in (SKY_TOP_RGB, SKY_HORIZON_RGB, HAZE_RGB))
    upper = top + (horizon - top) * np.clip(t / 0.5, 0.0, 1.0)
    rows = np.where(t < 0.5, upper, haze)
    return np.repeat(rows[:, None, :], 4, axis=1).astype(np.uint8)


class SceneView:
    """Road, ground and cars in viser's shared scene."""

    def __init__(self, scene, vehicle: VehicleConfig, chase: ChaseConfig | None = None) -> None:
        self.scene = scene
        self.vehicle = vehicle
        self.chase = chase or ChaseConfig()
        self._road: list = []
        self._cars: list = []
        self._smoothed_yaw: float | None = None
        self.track: Track | None = None
        scene.set_background_image(sky_gradient(), format="png")

    # -- road ---------------------------------------------------------------------------
    def show_track(self, track: Track) -> None:
        for h in self._road:
            h.remove()
        self._road = []
        self.track = track
        meshes = road_meshes(track, spacing_m=2.0, chunk_m=500.0)
        xy = np.concatenate([m.vertices[:, :2] for m in meshes["surface"]])
        lo, hi = xy.min(axis=0) - 400.0, xy.max(axis=0) + 400.0
        ground = np.array(
            [
                [lo[0], lo[1], -0.05],
                [hi[0], lo[1], -0.05],
                [hi[0], hi[1], -0.05],
                [lo[0], hi[1], -0.05],
            ],
            dtype=np.float32,
        )
        self._road.append(
            self.scene.add_mesh_simple(
                "/world/ground",
                ground,
                np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32),
                color=GRASS_RGB,
                flat_shading=True,
                cast_shadow=False,
                receive_shadow=False,
            )
        )
        for kind, chunks in meshes.items():
            for i, m in enumerate(chunks):
                if not len(m.faces):
                    continue
                rgb = tuple(int(255 * c) for c in m.color_rgba[:3])
                self._road.append(
                    self.scene.add_mesh_simple(
                        f"/world/road/{kind}/{i}",
                        m.vertices,
                        m.faces,
                        color=rgb,
                        flat_shading=True,
                        side="double",
                        cast_shadow=False,
                        receive_shadow=False,
                        position=(0.0, 0.0, MARKING_LIFT_M[kind]),
                    )
                )
        # The start line, across the whole road at station 0.
        x, y, h = (float(v) for v in track.pose_at(0.0))
        self._road.append(
            self.scene.add_box(
                "/world/start_line",
                color=(245, 245, 245),
                dimensions=(0.6, track.road_width_m, 0.02),
                position=(x, y, 0.09),
                wxyz=yaw_quaternion(h),
                cast_shadow=False,
                receive_shadow=False,
            )
        )

    def overview(self) -> tuple[np.ndarray, np.ndarray]:
        """A camera pose that shows the whole track from above (for orbiting tabs)."""
        assert self.track is not None
        _, x, y, _, _ = self.track.sample(20.0)
        centre = np.array([(x.min() + x.max()) / 2, (y.min() + y.max()) / 2, 0.0])
        span = max(x.max() - x.min(), y.max() - y.min(), 100.0)
        return centre + np.array([0.0, -0.6 * span, 0.9 * span]), centre

    # -- cars ---------------------------------------------------------------------------
    def set_cars(self, labels: list[str] | None, ghost_index: int | None = None) -> None:
        """One car per label (None: a single car without a label); the ghost is translucent."""
        for h in self._cars:
            h.remove()  # its body, cabin and label go with it
        self._cars = []
        v = self.vehicle
        for i, label in enumerate(labels or [None]):
            ghost = i == ghost_index
            rgb = GHOST_RGB if ghost else CAR_RGB
            opacity = GHOST_OPACITY if ghost else None
            k = GHOST_SCALE if ghost else 1.0
            frame = self.scene.add_frame(f"/cars/{i}", show_axes=False)
            self.scene.add_box(
                f"/cars/{i}/body",
                color=rgb,
                dimensions=(v.length_m * k, v.width_m * k, 0.8 * k),
                position=(0.0, 0.0, 0.55),
                opacity=opacity,
                cast_shadow=False,
            )
            self.scene.add_box(
                f"/cars/{i}/cabin",
                color=tuple(int(c * 0.6) for c in rgb),
                dimensions=(v.length_m * 0.5 * k, v.width_m * 0.9 * k, 0.6 * k),
                position=(-0.3, 0.0, 1.25),
                opacity=opacity,
                cast_shadow=False,
            )
            self._cars.append(frame)
            if label:
                height = LABEL_HEIGHTS_M[min(i, len(LABEL_HEIGHTS_M) - 1)]
                self.scene.add_label(f"/cars/{i}/label", label, position=(0.0, 0.0, height))
        self._smoothed_yaw = None

    def update_cars(self, poses: list[tuple[float, float, float]]) -> None:
        for frame, (x, y, yaw) in zip(self._cars, poses, strict=False):
            frame.position = (x, y, 0.0)
            frame.wxyz = yaw_quaternion(yaw)

    def chase_camera(self, x_m: float, y_m: float, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """The chase camera's pose for the followed car, heading smoothed across calls."""
        if self._smoothed_yaw is None:
            self._smoothed_yaw = yaw_rad
        err = (yaw_rad - self._smoothed_yaw + math.pi) % (2 * math.pi) - math.pi
        self._smoothed_yaw += self.chase.heading_smoothing * err
        return chase_pose(x_m, y_m, self._smoothed_yaw, self.chase)

    def reset_camera_smoothing(self) -> None:
        self._smoothed_yaw = None
