"""The photometric alignment (service.alignment) on real renders of the demo objects: a pose off
in depth and rotation is pulled onto the image, occluders do not pull, and implausible moves
are refused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from service import geometry as geo
from service.alignment import AlignmentConfig, PhotometricAlignment, align_pose, perturbed, usable_pixels
from service.metrics import add
from service.readout import confirmed_cells
from service.rendering import FIXED_LIGHTING, Renderer, SceneItem
from service.scenes import perturb, random_rotation

SIZE = 256
SEEDS = range(4)


@pytest.fixture(scope="module")
def renderer():
    with Renderer(SIZE, SIZE) as r:
        yield r


def aligned_case(catalog, renderer, seed: int):
    """A demo object rendered at a true pose (the target crop) and at an initial pose ~10 degrees
    and a few cm away (the service's one render), and a start pose as a readout leaves it: 3 %
    too far and 2 degrees off."""
    rng = np.random.default_rng(seed)
    object_id = catalog.ids()[seed % len(catalog.ids())]
    obj = catalog.get(object_id)
    true = geo.make_pose(random_rotation(rng), [0.0, 0.0, 0.7])
    f = 0.8 * SIZE * 0.7 / obj.info.diameter  # the object spans ~80 % of the crop
    K = np.array([[f, 0.0, SIZE / 2 - 0.5], [0.0, f, SIZE / 2 - 0.5], [0.0, 0.0, 1.0]])
    pose0 = perturb(true, rng, rot_sigma_deg=6.0, trans_sigma_m=(0.005, 0.005, 0.02))
    render = lambda pose: renderer.render([SceneItem(object_id, obj.mesh, pose)], K, SIZE, SIZE, lighting=FIXED_LIGHTING)
    source, target = render(pose0), render(true)
    projector = geo.CoarseFlowProjector(geo.backproject_depth(source.depth, K, pose0), source.mask, K)
    start = geo.make_pose(geo.euler_to_matrix(np.radians([2.0, 0.0, 0.0])) @ true[:3, :3], true[:3, 3] * 1.03)
    return obj, K, source, target.rgb, projector, true, start


def test_a_pose_off_in_depth_and_rotation_is_pulled_onto_the_image(demo_catalog, renderer):
    before, after = [], []
    for seed in SEEDS:
        obj, K, source, target, projector, true, start = aligned_case(demo_catalog, renderer, seed)
        aligned = align_pose(projector, source.mask, source.rgb, target, K, start, None)
        before.append(add(start, true, obj.points) / obj.info.diameter)
        after.append(add(aligned, true, obj.points) / obj.info.diameter)
        np.testing.assert_allclose(aligned[:3, :3] @ aligned[:3, :3].T, np.eye(3), atol=1e-9)
    assert min(before) > 0.02, before
    assert max(after) < 0.3 * min(before), (before, after)


def test_each_accepted_step_raises_the_correlation(demo_catalog, renderer):
    _, K, source, target, projector, _, start = aligned_case(demo_catalog, renderer, 0)
    problem = PhotometricAlignment(usable_pixels(projector, source.mask, source.rgb, None, 3000), K, target)
    _, cost_before, cost_after = problem.solve(start, iterations=1)
    _, _, cost_more = problem.solve(start, iterations=6)
    assert cost_after < cost_before
    assert cost_more <= cost_after


def explicit_jacobian(problem: PhotometricAlignment, pose: np.ndarray, cache) -> np.ndarray:
    """(3M, 6) d residual / d x, built the direct way (the solver forms only J^T J and J^T r):
    d(b / |b|) = (I - b_hat b_hat^T) P db / |b| per cell, P the per-channel centring."""
    sampled, seen_hat, inv_norm = cache
    px = problem.px
    du, dv = problem.pixel_derivatives(pose)  # (M, 6)
    d_seen = sampled[:, 3:6, None] * du[:, None, :] + sampled[:, 6:9, None] * dv[:, None, :]  # (M, 3, 6)
    d_seen = px.centred(d_seen.reshape(len(du), -1)).reshape(d_seen.shape)
    along = px.per_pixel(px.cell_sums(np.einsum("mc,mck->mk", seen_hat, d_seen)))  # (M, 6)
    J = (d_seen - seen_hat[:, :, None] * along[:, None, :]) * px.per_pixel(inv_norm)[:, None, None]
    return J.reshape(-1, 6)


def test_the_jacobian_points_where_the_cost_falls(demo_catalog, renderer):
    """The solver's analytic gradient of the cost against central differences over steps of ~0.3 px."""
    _, K, source, target, projector, _, start = aligned_case(demo_catalog, renderer, 1)
    problem = PhotometricAlignment(usable_pixels(projector, source.mask, source.rgb, None, 3000), K, target)
    residual, _, cache = problem.evaluate(start)
    analytic = 2.0 * problem.normal_equations(start, cache, residual)[1]
    steps = np.array([np.radians(0.1)] * 3 + [0.3, 0.3, 0.003])
    numeric = np.array([(problem.evaluate(perturbed(start, h * e, K))[1] - problem.evaluate(perturbed(start, -h * e, K))[1])
                        / (2 * h) for h, e in zip(steps, np.eye(6))])
    a, n = analytic * steps, numeric * steps  # compare in step units
    assert a @ n / (np.linalg.norm(a) * np.linalg.norm(n)) > 0.9, (a, n)


def test_the_normal_equations_equal_those_of_the_explicit_jacobian(demo_catalog, renderer):
    """The solver's J^T J and J^T r, formed per cell without J, against J itself; with an
    occluder, so that some cells are flat or hold a single pixel."""
    _, K, source, target, projector, _, start = aligned_case(demo_catalog, renderer, 2)
    occluded = target.copy()
    occluded[:, int(0.6 * SIZE):] = 255  # a flat white occluder: cells with no colour variation
    problem = PhotometricAlignment(usable_pixels(projector, source.mask, source.rgb, None, 3000), K, occluded)
    residual, _, cache = problem.evaluate(start)
    J = explicit_jacobian(problem, start, cache)
    H, g = problem.normal_equations(start, cache, residual)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-9, atol=1e-9 * np.abs(J.T @ J).max())
    gradient = J.T @ residual.reshape(-1)
    np.testing.assert_allclose(g, gradient, rtol=1e-9, atol=1e-9 * np.abs(gradient).max())
    assert (cache[2] == 0).any()  # the flat cells carry no gradient


def test_an_occluder_does_not_pull_the_fit_to_the_confirmed_cells(demo_catalog, renderer):
    """Noise pasted over the right 40 % of the target: the cells it hides are not confirmed, so
    the alignment on the rest still finds the pose."""
    obj, K, source, target, projector, true, start = aligned_case(demo_catalog, renderer, 2)
    occluded = target.copy()
    occluded[:, int(0.6 * SIZE):] = np.random.default_rng(7).integers(0, 256, (SIZE, SIZE - int(0.6 * SIZE), 3))
    flow = projector.coarse_flow(true).transpose(2, 0, 1)
    cells = confirmed_cells(projector, flow, source.rgb, occluded)
    assert 0.3 < cells.mean() < 0.9
    aligned = align_pose(projector, source.mask, source.rgb, occluded, K, start, cells)
    assert add(aligned, true, obj.points) < 0.3 * add(start, true, obj.points)


def test_a_move_past_the_limits_or_too_few_pixels_keep_the_pose(demo_catalog, renderer):
    _, K, source, target, projector, _, start = aligned_case(demo_catalog, renderer, 3)
    tight = replace(AlignmentConfig(), max_log_depth=1e-4)  # the alignment must move ~3 % in depth
    np.testing.assert_array_equal(align_pose(projector, source.mask, source.rgb, target, K, start, None, tight), start)
    two = np.zeros(int(projector.coarse_mask.sum()), dtype=bool)
    two[:2] = True
    np.testing.assert_array_equal(align_pose(projector, source.mask, source.rgb, target, K, start, two), start)
    assert not np.array_equal(align_pose(projector, source.mask, source.rgb, target, K, start, None), start)
