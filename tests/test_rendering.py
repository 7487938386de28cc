"""The offscreen renderer (service.rendering): exact depth, masks and colours, thread
ownership of GL contexts, and the bound on uploaded meshes."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
import trimesh

from service import geometry as geo
from service.rendering import Lighting, Renderer, RendererPool, SceneItem

K = np.array([[400.0, 0.0, 63.5], [0.0, 410.0, 61.0], [0.0, 0.0, 1.0]])
EXTENTS = np.array([0.1033, 0.0817, 0.0611])  # metres; edges fall between pixel centres


@pytest.fixture(scope="module")
def renderer():
    with Renderer(128, 128) as r:
        yield r


def coloured_box(extents=EXTENTS, rgb=(200, 60, 40)) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    box.visual.vertex_colors = np.array([*rgb, 255], dtype=np.uint8)
    return box


def analytic_box_depth(extents: np.ndarray, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Ray-cast a box centred at the object origin: depth (camera z, metres) of the first hit
    of each pixel-centre ray, 0 where the ray misses (slab method)."""
    rays_cam = np.concatenate([geo.pixel_grid(height, width), np.ones((height, width, 1))], axis=-1) @ np.linalg.inv(K).T
    inv = geo.invert_pose(pose)
    origin = inv[:3, 3]
    directions = rays_cam @ inv[:3, :3].T  # object frame; camera z of the ray = its parameter
    half = extents / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - origin) / directions
        t2 = (half - origin) / directions
    t_near = np.minimum(t1, t2).max(axis=-1)
    t_far = np.maximum(t1, t2).min(axis=-1)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, 0.0)  # rays have z = 1 in the camera frame: t is the depth


def silhouette_band(mask: np.ndarray) -> np.ndarray:
    """Pixels within one pixel of the silhouette's edge (where rasterisation may differ)."""
    kernel = np.ones((3, 3), np.uint8)
    m = mask.astype(np.uint8)
    return (cv2.dilate(m, kernel) - cv2.erode(m, kernel)).astype(bool)


# ----------------------------------------------------------------------------- depth


@pytest.mark.parametrize("euler_deg, translation", [
    ((0.0, 0.0, 0.0), (0.004, -0.003, 0.5)),  # fronto-parallel
    ((20.0, 30.0, 0.0), (-0.01, 0.006, 0.45)),  # tilted: three faces visible
    ((-35.0, 10.0, 50.0), (0.0, 0.0, 0.6)),
])
def test_depth_equals_the_analytic_depth_of_a_box(renderer: Renderer, euler_deg, translation) -> None:
    pose = geo.make_pose(geo.euler_to_matrix(np.radians(euler_deg)), translation)
    rendered = renderer.render([SceneItem("box", coloured_box(), pose)], K)
    expected = analytic_box_depth(EXTENTS, pose, K, 128, 128)
    assert rendered.depth.shape == (128, 128) and rendered.depth.dtype == np.float32
    analytic_mask = expected > 0
    both = rendered.mask & analytic_mask
    assert both.sum() > 2000
    assert np.abs(rendered.depth[both] - expected[both]).max() <= 1e-3  # the bound: 1 mm
    assert np.abs(rendered.depth[both] - expected[both]).mean() < 1e-4
    # masks agree except on the one-pixel band along the silhouette
    disagree = rendered.mask ^ analytic_mask
    assert not (disagree & ~silhouette_band(analytic_mask)).any()
    assert disagree.sum() <= 0.02 * analytic_mask.sum()


def test_fronto_parallel_face_is_at_its_exact_depth(renderer: Renderer) -> None:
    pose = geo.make_pose(np.eye(3), [0.0, 0.0, 0.5])
    rendered = renderer.render([SceneItem("box", coloured_box(), pose)], K)
    front = 0.5 - EXTENTS[2] / 2
    np.testing.assert_allclose(rendered.depth[rendered.mask], front, atol=1e-5)
    # pixel-centre coverage: columns |u - cx| < fx * w / (2 z), rows likewise
    cols = np.abs(np.arange(128) - K[0, 2]) < K[0, 0] * EXTENTS[0] / 2 / front
    rows = np.abs(np.arange(128) - K[1, 2]) < K[1, 1] * EXTENTS[1] / 2 / front
    np.testing.assert_array_equal(rendered.mask, rows[:, None] & cols[None, :])


# ----------------------------------------------------------------------------- mask and colour


def test_mask_and_colour_sanity(renderer: Renderer) -> None:
    pose = geo.make_pose(np.eye(3), [0.0, 0.0, 0.5])
    rendered = renderer.render([SceneItem("box", coloured_box(rgb=(200, 60, 40)), pose)], K)
    assert rendered.rgb.shape == (128, 128, 3) and rendered.rgb.dtype == np.uint8
    np.testing.assert_array_equal(rendered.mask, rendered.depth > 0)
    assert (rendered.rgb[~rendered.mask] == 0).all()  # black background
    face = rendered.rgb[rendered.mask].astype(float)
    assert (face[:, 0] > face[:, 1] + 50).all() and (face[:, 0] > face[:, 2] + 50).all()  # red stays red
    assert face.std(axis=0).max() < 2.0  # a flat face under a directional light is uniform

    darker = renderer.render([SceneItem("box", coloured_box(), pose)], K,
                             lighting=Lighting(ambient=0.3, directional=0.5))
    assert darker.rgb[rendered.mask, 0].mean() < rendered.rgb[rendered.mask, 0].mean() - 20
    depth_only = renderer.render([SceneItem("box", coloured_box(), pose)], K, depth_only=True)
    np.testing.assert_array_equal(depth_only.depth, rendered.depth)
    assert (depth_only.rgb == 0).all()


def test_nearer_object_occludes_and_empty_scene_is_empty(renderer: Renderer) -> None:
    far = SceneItem("far", coloured_box(rgb=(0, 0, 200)), geo.make_pose(np.eye(3), [0.0, 0.0, 0.8]))
    near = SceneItem("near", coloured_box(extents=(0.02, 0.02, 0.02), rgb=(0, 200, 0)),
                     geo.make_pose(np.eye(3), [0.0, 0.0, 0.4]))
    rendered = renderer.render([far, near], K)
    centre = rendered.depth[61, 63]
    assert centre == pytest.approx(0.39, abs=1e-5)
    assert rendered.rgb[61, 63, 1] > rendered.rgb[61, 63, 2]
    assert rendered.depth[61, 45] == pytest.approx(0.8 - EXTENTS[2] / 2, abs=1e-5)
    assert not renderer.render([], K).mask.any()


def test_one_context_serves_smaller_and_larger_sizes(renderer: Renderer) -> None:
    pose = geo.make_pose(geo.euler_to_matrix(np.radians([10.0, 20.0, 5.0])), [0.0, 0.0, 0.5])
    item = SceneItem("box", coloured_box(), pose)
    full = renderer.render([item], K)
    small = renderer.render([item], K, width=80, height=60)
    assert small.depth.shape == (60, 80)
    np.testing.assert_array_equal(small.depth, full.depth[:60, :80])
    large = renderer.render([item], K, width=160, height=144)
    expected = analytic_box_depth(EXTENTS, pose, K, 160, 144)
    both = large.mask & (expected > 0)
    assert np.abs(large.depth[both] - expected[both]).max() <= 1e-3


def test_instances_of_one_mesh_are_drawn_only_when_requested(renderer: Renderer) -> None:
    box = coloured_box(extents=(0.03, 0.03, 0.03))
    left = SceneItem("cube", box, geo.make_pose(np.eye(3), [-0.05, 0.0, 0.5]))
    right = SceneItem("cube", box, geo.make_pose(np.eye(3), [0.05, 0.0, 0.5]))
    alone_before = renderer.render([left], K)
    both = renderer.render([left, right], K)
    alone_after = renderer.render([left], K)
    assert both.mask.sum() == pytest.approx(2 * alone_before.mask.sum(), rel=0.02)
    np.testing.assert_array_equal(alone_after.depth, alone_before.depth)
    np.testing.assert_array_equal(alone_after.rgb, alone_before.rgb)


# ----------------------------------------------------------------------------- threads


def _jobs(catalog) -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(7)
    jobs = []
    for object_id in catalog.ids():
        for _ in range(2):
            rotation = geo.euler_to_matrix(rng.uniform(-np.pi, np.pi, size=3))
            jobs.append((object_id, geo.make_pose(rotation, [rng.normal(scale=0.02), rng.normal(scale=0.02), 0.5])))
    return jobs


def _render_jobs(renderer: Renderer, catalog, jobs) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for object_id, pose in jobs:
        rendered = renderer.render([SceneItem(object_id, catalog.get(object_id).mesh, pose)], K, 96, 96)
        out.append((rendered.rgb, rendered.depth))
    return out


def test_threads_rendering_at_once_match_single_threaded_output(demo_catalog) -> None:
    """Four threads, each with its own renderer from one pool, render the same jobs at the
    same time (in different orders); every result equals the single-threaded one bit for bit."""
    jobs = _jobs(demo_catalog)
    with Renderer(96, 96) as single:
        reference = _render_jobs(single, demo_catalog, jobs)

    pool = RendererPool(96, 96)
    num_threads = 4
    start = threading.Barrier(num_threads)
    results: dict[int, list] = {}
    renderers: dict[int, Renderer] = {}
    errors: list[BaseException] = []

    def work(index: int) -> None:
        try:
            renderer = pool.get()
            assert pool.get() is renderer  # one renderer per thread, kept
            renderers[index] = renderer
            order = np.random.default_rng(index).permutation(len(jobs))
            start.wait(timeout=60)
            rendered = _render_jobs(renderer, demo_catalog, [jobs[i] for i in order])
            results[index] = [None] * len(jobs)
            for i, out in zip(order, rendered):
                results[index][i] = out
        except BaseException as exc:  # surfaced in the main thread below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(num_threads)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not errors, errors
        assert len({id(r) for r in renderers.values()}) == num_threads == pool.count
        for index in range(num_threads):
            for (rgb, depth), (ref_rgb, ref_depth) in zip(results[index], reference):
                np.testing.assert_array_equal(depth, ref_depth)
                np.testing.assert_array_equal(rgb, ref_rgb)
    finally:
        pool.close()
    assert pool.count == 0


# ----------------------------------------------------------------------------- mesh cache


def test_uploaded_meshes_stay_within_the_bound() -> None:
    boxes = [coloured_box(extents=(0.02 + 0.005 * i, 0.03, 0.03)) for i in range(10)]
    pose = geo.make_pose(np.eye(3), [0.0, 0.0, 0.5])
    with Renderer(64, 64, max_meshes=3) as renderer:
        first = renderer.render([SceneItem(0, boxes[0], pose)], K)
        for i, box in enumerate(boxes):
            renderer.render([SceneItem(i, box, pose)], K)
            assert renderer.cached_meshes <= 3
        for _ in range(20):  # repeated renders of cached meshes add nothing
            renderer.render([SceneItem(9, boxes[9], pose)], K)
        assert renderer.cached_meshes == 3
        assert renderer.renders == 31
        # an evicted mesh is uploaded again and renders as before
        again = renderer.render([SceneItem(0, boxes[0], pose)], K)
        np.testing.assert_array_equal(again.depth, first.depth)


def test_a_render_with_more_meshes_than_the_bound_draws_them_all() -> None:
    """Eviction never drops a mesh the current render needs (it would vanish silently)."""
    cube = coloured_box(extents=(0.03, 0.03, 0.03))
    items = [SceneItem(f"cube-{i}", cube, geo.make_pose(np.eye(3), [(i - 1) * 0.06, 0.0, 0.5])) for i in range(3)]
    with Renderer(128, 128, max_meshes=2) as bounded, Renderer(128, 128) as roomy:
        np.testing.assert_array_equal(bounded.render(items, K).depth, roomy.render(items, K).depth)
        bounded.render([items[0]], K)
        assert bounded.cached_meshes <= 3
        bounded.render([SceneItem("other", cube, items[0].pose)], K)
        assert bounded.cached_meshes == 2  # back within the bound once a render allows it
