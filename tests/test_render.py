"""The forward camera and the road meshes it draws."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from ndst_app.sim.render import Renderer
from ndst_app.sim.road_mesh import DASH_M, LINE_WIDTH_M, road_meshes
from ndst_app.sim.track import Track, load_track


@pytest.fixture(scope="module")
def track() -> Track:
    return load_track("circuit-train")


@pytest.fixture(scope="module")
def renderer(track: Track) -> Iterator[Renderer]:
    with Renderer(track) as r:
        yield r


def _pose(track: Track, station_m: float, offset_m: float) -> tuple[float, float, float]:
    x, y, h = track.pose_at(station_m, offset_m)
    return float(x), float(y), float(h)


def _area(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i], :2].astype(float) for i in range(3))
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    assert (cross > 0).all(), "triangles must be counter-clockwise seen from above"
    return float(0.5 * cross.sum())


def test_shapes_and_dtype(renderer: Renderer, track: Track) -> None:
    img = renderer.render(*_pose(track, 100.0, track.lane_offset_m))
    assert img.shape == (160, 320, 3) and img.dtype == np.uint8
    small = renderer.render(*_pose(track, 100.0, track.lane_offset_m), 200, 66)
    assert small.shape == (66, 200, 3) and small.dtype == np.uint8


def test_deterministic_across_history(renderer: Renderer, track: Track) -> None:
    pose = _pose(track, 1660.0, track.lane_offset_m)
    first = renderer.render(*pose)
    assert np.array_equal(first, renderer.render(*pose))
    # Far-away poses swap the road chunks that exist as bodies; coming back must not matter.
    for s in (100.0, 900.0, 2500.0):
        renderer.render(*_pose(track, s, 3.0))
    assert np.array_equal(first, renderer.render(*pose))


def test_road_markings_and_sky_visible(renderer: Renderer, track: Track) -> None:
    img = renderer.render(*_pose(track, 100.0, track.lane_offset_m)).astype(int)
    lower = img[85:160, 40:280]
    hi, lo = lower.max(axis=-1), lower.min(axis=-1)
    grey = (hi - lo < 16) & (hi > 50) & (hi < 140)
    greenish = (lower[..., 1] > lower[..., 0] + 20) & (lower[..., 1] > lower[..., 2] + 20)
    bright = (hi > 170) & ~greenish
    assert grey.mean() > 0.6
    assert bright.sum() > 50
    top = img[:10]
    assert (top[..., 2] > top[..., 0] + 40).all() and (top[..., 2] > 180).all()


def test_leaving_the_road_changes_the_image(renderer: Renderer, track: Track) -> None:
    on = renderer.render(*_pose(track, 100.0, track.lane_offset_m)).astype(int)
    near = renderer.render(*_pose(track, 100.5, track.lane_offset_m)).astype(int)
    off = renderer.render(*_pose(track, 100.0, -track.half_width_m - 20.0)).astype(int)
    assert np.abs(on - off).mean() > 3.0 * np.abs(on - near).mean()


def test_close_twice(track: Track) -> None:
    r = Renderer(track)
    r.close()
    r.close()
    with pytest.raises(RuntimeError):
        r.render(0.0, 0.0, 0.0)


def test_road_meshes_valid(track: Track) -> None:
    meshes = road_meshes(track, spacing_m=2.0, chunk_m=500.0)
    assert set(meshes) == {"surface", "edge_lines", "centre_dashes"}
    n_chunks = {len(v) for v in meshes.values()}
    assert n_chunks == {int(np.ceil(track.length_m / 500.0))}
    for kind, chunks in meshes.items():
        for m in chunks:
            assert m.vertices.dtype == np.float32 and m.vertices.shape[1] == 3
            assert m.faces.dtype == np.int32 and m.faces.shape[1] == 3
            assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
            assert (m.uvs is None) or (m.uvs.shape == (len(m.vertices), 2))
            assert len(m.color_rgba) == 4
            if kind != "surface":
                assert (m.vertices[:, 2] > 0).all(), "markings sit above the asphalt"
    surface = meshes["surface"]
    # Chunks join end to end (the strip's first and last vertex pairs) and close the loop.
    ends = [(m.vertices[:2].mean(axis=0), m.vertices[-2:].mean(axis=0)) for m in surface]
    for (_, end), (start, _) in zip(ends[:-1], ends[1:], strict=True):
        np.testing.assert_allclose(end, start, atol=1e-3)
    np.testing.assert_allclose(ends[0][0][:2], _pose(track, 0.0, 0.0)[:2], atol=1e-3)
    np.testing.assert_allclose(ends[-1][1], ends[0][0], atol=0.5)
    area = sum(_area(m.vertices, m.faces) for m in surface)
    assert area == pytest.approx(track.length_m * track.road_width_m, rel=2e-3)
    lines = sum(_area(m.vertices, m.faces) for m in meshes["edge_lines"])
    assert lines == pytest.approx(2 * track.length_m * LINE_WIDTH_M, rel=2e-2)
    dash_area = sum(_area(m.vertices, m.faces) for m in meshes["centre_dashes"])
    n_dashes = dash_area / (DASH_M * LINE_WIDTH_M)
    assert abs(n_dashes - track.length_m / 10.0) < 2.0
    # No triangle edge longer than the spacing along the road (straights are subdivided too).
    v = surface[0].vertices.astype(float)
    steps = np.linalg.norm(v[2::2] - v[:-2:2], axis=1)
    assert steps.max() <= 2.0 + 1e-3


def test_road_meshes_open_track() -> None:
    straight = load_track("straight-10km")
    meshes = road_meshes(straight, spacing_m=5.0, chunk_m=300.0)
    area = sum(_area(m.vertices, m.faces) for m in meshes["surface"])
    assert area == pytest.approx(straight.length_m * straight.road_width_m, rel=1e-4)
