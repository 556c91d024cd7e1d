"""The forward camera: pybullet's tiny software renderer looking at the road meshes.

Only the image comes from pybullet (physics is numpy, see vehicle.py). Each Renderer owns a
DIRECT client with a textured ground, the road chunks from road_mesh.py and nothing else.
The tiny renderer transforms every triangle of every body each frame, so on a 15 km track only
the chunks near the camera exist as bodies; the rest are only visual shapes, turned into bodies
when the camera comes near. The image is a pure function of the pose: the visible set and
the ground's position are computed from the pose alone, and no randomness happens per frame.
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from dataclasses import replace
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np
import pybullet as p

from ndst_app.config import CameraConfig
from ndst_app.sim.road_mesh import Mesh, road_meshes
from ndst_app.sim.track import Track

CHUNK_M = 250.0  # road chunk length: small enough that culling leaves little work
GROUND_Z_M = -0.05  # below the asphalt, so the road never fights the grass for a pixel
GRASS_PERIOD_M = 16.0  # one repeat of the grass texture
SKY_TOP_RGB = (96, 146, 214)
SKY_HORIZON_RGB = (196, 214, 232)
# Fixed light with no specular term: flat surfaces then look the same from every pose.
_LIGHT = {
    "lightDirection": [0.3, 0.2, 1.0],
    "lightColor": [1.0, 1.0, 1.0],
    "lightAmbientCoeff": 0.55,
    "lightDiffuseCoeff": 0.45,
    "lightSpecularCoeff": 0.0,
    "shadow": 0,
}


def _noise_texture(size: int, base_rgb: tuple[int, int, int], seed: int, amp: float) -> np.ndarray:
    """Tileable multi-scale noise around a base colour (blurred in the Fourier domain, which
    wraps around, so the texture repeats without seams)."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(size)
    f2 = f[:, None] ** 2 + f[None, :] ** 2
    acc = np.zeros((size, size))
    for sigma_px, weight in ((12.0, 0.5), (4.0, 0.3), (1.0, 0.2)):
        white = np.fft.fft2(rng.standard_normal((size, size)))
        n = np.fft.ifft2(white * np.exp(-2.0 * (np.pi * sigma_px) ** 2 * f2)).real
        acc += weight * n / n.std()
    acc /= acc.std()
    rgb = np.asarray(base_rgb, float) * (1.0 + amp * acc[..., None])
    return np.clip(rgb, 0, 255).astype(np.uint8)


class Renderer:
    """Renders the forward camera image of a car at a pose on one track."""

    def __init__(self, track: Track, camera: CameraConfig | None = None) -> None:
        self.track = track
        self.camera = camera or CameraConfig()
        self._client: int | None = p.connect(p.DIRECT)
        self._proj: dict[tuple[int, int], tuple[list[float], np.ndarray]] = {}
        with tempfile.TemporaryDirectory() as tmp:
            grass = self._texture(Path(tmp) / "grass.png", (62, 112, 42), 1, 0.22)
            asphalt = self._texture(Path(tmp) / "asphalt.png", (255, 255, 255), 2, 0.05)
        self._ground = self._make_ground(grass)
        meshes = road_meshes(track, spacing_m=2.0, chunk_m=CHUNK_M)
        # One visual shape per mesh, created once; bodies are made from them on demand.
        self._chunk_shapes: list[list[int]] = []
        centres, radii = [], []
        for parts in zip(*meshes.values(), strict=True):
            self._chunk_shapes.append([self._shape(m) for m in parts if len(m.faces)])
            xy = np.concatenate([m.vertices[:, :2] for m in parts]).astype(float)
            lo, hi = xy.min(axis=0), xy.max(axis=0)
            centres.append((lo + hi) / 2.0)
            radii.append(float(np.linalg.norm(hi - lo)) / 2.0)
        self._centres = np.asarray(centres)
        self._radii = np.asarray(radii)
        self._asphalt = asphalt
        self._bodies: list[int] = []
        self._visible: tuple[int, ...] = ()

    # -- building -------------------------------------------------------------------------
    def _texture(self, path: Path, rgb: tuple[int, int, int], seed: int, amp: float) -> int:
        cv2.imwrite(str(path), _noise_texture(256, rgb, seed, amp)[..., ::-1])
        return p.loadTexture(str(path), physicsClientId=self._client)

    def _shape(self, mesh: Mesh) -> int:
        kwargs = {} if mesh.uvs is None else {"uvs": mesh.uvs}
        return p.createVisualShape(
            p.GEOM_MESH,
            vertices=mesh.vertices,
            indices=mesh.faces.ravel(),
            normals=np.tile(np.float32([0.0, 0.0, 1.0]), (len(mesh.vertices), 1)),
            rgbaColor=list(mesh.color_rgba),
            physicsClientId=self._client,
            **kwargs,
        )

    def _make_ground(self, texture: int) -> int:
        # The square follows the camera (snapped to the texture), so it only has to reach past
        # the far plane. A coarse grid rather than one quad: the same cost per frame (measured)
        # and no kilometre-long triangles for the near-plane clipping.
        n = 8
        half = self.camera.far_m + 4.0 * GRASS_PERIOD_M
        g = np.linspace(-half, half, n + 1)
        gx, gy = np.meshgrid(g, g, indexing="xy")
        verts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, GROUND_Z_M)], axis=1)
        uvs = verts[:, :2] / GRASS_PERIOD_M
        i = (np.arange(n)[None, :] + (n + 1) * np.arange(n)[:, None]).ravel()
        faces = np.concatenate(
            [np.stack([i, i + 1, i + n + 2], 1), np.stack([i, i + n + 2, i + n + 1], 1)]
        )
        shape = p.createVisualShape(
            p.GEOM_MESH,
            vertices=verts,
            indices=faces.ravel(),
            uvs=uvs,
            normals=np.tile([0.0, 0.0, 1.0], (len(verts), 1)),
            physicsClientId=self._client,
        )
        body = p.createMultiBody(0, -1, shape, physicsClientId=self._client)
        p.changeVisualShape(
            body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=self._client
        )
        return body

    # -- culling --------------------------------------------------------------------------
    def _show(self, eye: np.ndarray, forward: np.ndarray) -> None:
        """Make bodies of exactly the chunks that can be in view from this eye position."""
        d = self._centres - eye
        dist = np.hypot(d[:, 0], d[:, 1])
        near = dist - self._radii < self.camera.far_m
        ahead = d @ forward > -self._radii - self.camera.near_m
        visible = tuple(np.flatnonzero(near & ahead).tolist())
        if visible == self._visible:
            return
        # Rebuild all in chunk order, so the draw order too depends on the pose alone.
        for b in self._bodies:
            p.removeBody(b, physicsClientId=self._client)
        self._bodies = []
        for c in visible:
            for k, shape in enumerate(self._chunk_shapes[c]):
                body = p.createMultiBody(0, -1, shape, physicsClientId=self._client)
                if k == 0:  # the surface comes first in each chunk
                    p.changeVisualShape(
                        body, -1, textureUniqueId=self._asphalt, physicsClientId=self._client
                    )
                self._bodies.append(body)
        self._visible = visible

    # -- rendering ------------------------------------------------------------------------
    def _projection(self, w: int, h: int) -> tuple[list[float], np.ndarray]:
        """Projection matrix (hfov kept, vertical fov from the aspect) and the sky image."""
        if (w, h) not in self._proj:
            cam = replace(self.camera, width_px=w, height_px=h)
            proj = p.computeProjectionMatrixFOV(cam.vfov_deg, w / h, cam.near_m, cam.far_m)
            t = np.clip(np.arange(h, dtype=np.float32) / max(cam.horizon_row_px, 1.0), 0, 1)
            top, hor = np.float32(SKY_TOP_RGB), np.float32(SKY_HORIZON_RGB)
            rows = (top + (hor - top) * np.sqrt(t)[:, None]).round().astype(np.uint8)
            sky = np.ascontiguousarray(np.broadcast_to(rows[:, None, :], (h, w, 3)))
            self._proj[(w, h)] = (list(proj), sky)
        return self._proj[(w, h)]

    def render(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        width_px: int | None = None,
        height_px: int | None = None,
    ) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of the camera on a car whose centre of gravity is here."""
        if self._client is None:
            raise RuntimeError("Renderer is closed")
        cam = self.camera
        w = int(width_px or cam.width_px)
        h = int(height_px or cam.height_px)
        fwd = np.array([math.cos(yaw_rad), math.sin(yaw_rad)])
        eye = np.array([x_m, y_m]) + cam.forward_m * fwd
        self._show(eye, fwd)
        # Snap the ground to whole texture repeats: it follows the car, the grass stays put.
        gx, gy = np.round(eye / GRASS_PERIOD_M) * GRASS_PERIOD_M
        p.resetBasePositionAndOrientation(
            self._ground, [gx, gy, 0.0], [0, 0, 0, 1], physicsClientId=self._client
        )
        pitch = cam.pitch_down_rad
        target = [
            eye[0] + math.cos(pitch) * fwd[0],
            eye[1] + math.cos(pitch) * fwd[1],
            cam.height_m - math.sin(pitch),
        ]
        view = p.computeViewMatrix([eye[0], eye[1], cam.height_m], target, [0, 0, 1])
        proj, sky = self._projection(w, h)
        _, _, rgba, depth, _ = p.getCameraImage(
            w,
            h,
            view,
            proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self._client,
            **_LIGHT,
        )
        rgb = np.asarray(rgba, np.uint8).reshape(h, w, 4)[:, :, :3]
        # Nothing drawn there: the depth buffer is still at the far plane.
        empty = np.asarray(depth).reshape(h, w) >= 1.0
        return np.where(empty[:, :, None], sky, rgb)

    # -- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        if self._client is not None:
            p.disconnect(physicsClientId=self._client)
            self._client = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        # Interpreter shutdown may already have torn pybullet down; nothing left to free then.
        with contextlib.suppress(Exception):
            self.close()
