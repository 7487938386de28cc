"""Pose-error metrics (service.metrics) against hand-computed cases, with the bop_toolkit
definitions: ADD, ADD-S, MSSD, MSPD with discrete and continuous symmetries, VSD, recall."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from service import geometry as geo
from service import metrics
from service.rendering import Renderer, SceneItem

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
POSE_GT = geo.make_pose(geo.euler_to_matrix(np.radians([10.0, -20.0, 30.0])), [0.02, -0.01, 0.6])


def rot_z(angle_rad: float) -> np.ndarray:
    return geo.euler_to_matrix(np.array([0.0, 0.0, angle_rad]))


def box_points(extents=(0.1, 0.06, 0.04), n: int = 2000, seed: int = 0) -> np.ndarray:
    mesh = trimesh.creation.box(extents=extents)
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points)


def circle_points(radius: float = 0.05, n: int = 3600) -> np.ndarray:
    """Points on a circle in the object's xy-plane (a ring: continuous symmetry about z)."""
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n)])


def with_translation(pose: np.ndarray, delta) -> np.ndarray:
    moved = pose.copy()
    moved[:3, 3] += delta
    return moved


# ----------------------------------------------------------------------------- ADD / ADD-S


def test_translation_error_of_1cm_gives_add_of_1cm() -> None:
    points = box_points()
    est = with_translation(POSE_GT, [0.006, 0.0, 0.008])  # |delta| = 1 cm
    assert metrics.add(est, POSE_GT, points) == pytest.approx(0.01, rel=1e-9)
    assert metrics.add(POSE_GT, POSE_GT, points) == 0.0
    # ADD-S can only be smaller: each point's nearest neighbour is at most its partner
    assert metrics.adds(est, POSE_GT, points) <= 0.01 + 1e-12


def test_add_of_a_rotation_of_a_ring() -> None:
    """Rotating a ring of radius r by theta about its axis moves each point by 2 r sin(theta/2),
    but maps the ring onto itself: ADD-S is ~0."""
    points = circle_points(radius=0.05)
    theta = np.radians(40.0)
    est = POSE_GT @ geo.make_pose(rot_z(theta), np.zeros(3))
    assert metrics.add(est, POSE_GT, points) == pytest.approx(2 * 0.05 * np.sin(theta / 2), rel=1e-9)
    assert metrics.adds(est, POSE_GT, points) < 0.05 * 2 * np.pi / 3600  # under the point spacing


def test_adds_is_the_mean_nearest_neighbour_distance() -> None:
    """Two points 10 cm apart, estimate shifted 4 cm along their line: each gt point's nearest
    estimated point is 4 cm away (ADD-S 0.04); then shifted 6 cm: 6 cm and 4 cm."""
    points = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]])
    pose = geo.make_pose(np.eye(3), [0.0, 0.0, 0.5])
    assert metrics.adds(with_translation(pose, [0.04, 0, 0]), pose, points) == pytest.approx(0.04)
    assert metrics.adds(with_translation(pose, [0.06, 0, 0]), pose, points) == pytest.approx(0.05)
    assert metrics.add(with_translation(pose, [0.06, 0, 0]), pose, points) == pytest.approx(0.06)


def test_add_or_adds_picks_by_symmetry() -> None:
    points = circle_points()
    est = POSE_GT @ geo.make_pose(rot_z(1.0), np.zeros(3))
    assert metrics.add_or_adds(est, POSE_GT, points, symmetric=False) == metrics.add(est, POSE_GT, points)
    assert metrics.add_or_adds(est, POSE_GT, points, symmetric=True) == metrics.adds(est, POSE_GT, points)


@settings(max_examples=30)
@given(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(0.0, np.pi))
def test_adds_never_exceeds_add_and_both_vanish_at_the_truth(dx: float, dy: float, dz: float, angle: float) -> None:
    points = box_points(n=300)
    est = with_translation(POSE_GT @ geo.make_pose(rot_z(angle), np.zeros(3)), [dx, dy, dz])
    assert metrics.adds(est, POSE_GT, points) <= metrics.add(est, POSE_GT, points) + 1e-12
    assert metrics.add(POSE_GT, POSE_GT, points) == metrics.adds(POSE_GT, POSE_GT, points) == 0.0


# ----------------------------------------------------------------------------- symmetries

BOX_DIAMETER = float(np.linalg.norm([0.1, 0.06, 0.04]))
FLIP_Z = geo.make_pose(rot_z(np.pi), np.zeros(3))  # a box's 180-degree symmetry about z


def test_discrete_symmetry_gives_zero_mssd_and_mspd_but_not_zero_add() -> None:
    points = box_points()
    symmetries = metrics.symmetry_transforms(discrete=[FLIP_Z], diameter=BOX_DIAMETER)
    assert len(symmetries) == 2
    est = POSE_GT @ FLIP_Z
    assert metrics.add(est, POSE_GT, points) > 0.03
    assert metrics.adds(est, POSE_GT, points) < 0.003
    assert metrics.mssd(est, POSE_GT, points, symmetries) == pytest.approx(0.0, abs=1e-12)
    assert metrics.mspd(est, POSE_GT, points, K, symmetries) == pytest.approx(0.0, abs=1e-9)
    # without the symmetry, MSSD is the largest point displacement: the box's xy half-diagonal x2
    no_sym = [np.eye(4)]
    expected = np.linalg.norm(geo.transform_points(est, points) - geo.transform_points(POSE_GT, points), axis=1).max()
    assert metrics.mssd(est, POSE_GT, points, no_sym) == pytest.approx(expected)
    assert expected == pytest.approx(np.hypot(0.1, 0.06), rel=0.05)


def test_continuous_symmetry_gives_near_zero_mssd_at_any_angle() -> None:
    """A cylinder turned about its axis by an angle between the discretisation samples: MSSD is
    bounded by the discretisation step (bop_toolkit: a point at the diameter's distance moves
    at most max_sym_disc_step * diameter between samples)."""
    radius, height = 0.04, 0.1
    cylinder = trimesh.creation.cylinder(radius=radius, height=height, sections=256)
    points = np.asarray(trimesh.sample.sample_surface(cylinder, 2000, seed=1)[0])
    diameter = float(np.hypot(2 * radius, height))
    symmetries = metrics.symmetry_transforms(continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}], diameter=diameter)
    assert len(symmetries) == int(np.ceil(np.pi / 0.01))
    est = POSE_GT @ geo.make_pose(rot_z(np.radians(37.3)), np.zeros(3))
    assert metrics.add(est, POSE_GT, points) > 0.01
    assert metrics.mssd(est, POSE_GT, points, symmetries) <= 0.01 * diameter
    assert metrics.mspd(est, POSE_GT, points, K, symmetries) < 0.01 * diameter * K[0, 0] / 0.5
    # a translation is not a symmetry: MSSD of a 1 cm shift is 1 cm
    shifted = with_translation(POSE_GT, [0.0, 0.01, 0.0])
    assert metrics.mssd(shifted, POSE_GT, points, symmetries) == pytest.approx(0.01, rel=1e-6)


def test_symmetry_transforms_follow_bop_toolkit() -> None:
    offset = np.array([0.0, 0.01, 0.0])
    symmetries = metrics.symmetry_transforms(discrete=[FLIP_Z], continuous=[{"axis": [0, 0, 2], "offset": offset}],
                                             diameter=0.1, max_discretisation_step=0.1)
    steps = int(np.ceil(np.pi / 0.1))
    assert len(symmetries) == 2 * steps  # discrete (identity + flip) x continuous samples
    np.testing.assert_allclose(symmetries[0], np.eye(4))
    on_axis = np.array([0.0, 0.01, 0.123])  # a point on the axis through the offset
    for sym in symmetries[:steps]:  # the continuous ones fix their axis
        np.testing.assert_allclose(sym[:3, :3] @ sym[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(sym[:3, :3]) == pytest.approx(1.0)
        np.testing.assert_allclose(geo.transform_points(sym, on_axis[None])[0], on_axis, atol=1e-12)
    angles = sorted(geo.rotation_angle_deg(np.eye(3), s[:3, :3]) for s in symmetries[:steps])
    assert max(np.diff(angles)) <= 360.0 / steps + 1e-6


def test_mspd_of_a_translation_parallel_to_the_image_plane() -> None:
    """Points all at depth z shifted by dx: every projection moves by f*dx/z pixels."""
    points = np.column_stack([np.random.default_rng(0).uniform(-0.05, 0.05, size=(50, 2)), np.zeros(50)])
    pose = geo.make_pose(np.eye(3), [0.0, 0.0, 0.5])
    est = with_translation(pose, [0.002, 0.0, 0.0])
    assert metrics.mspd(est, pose, points, K, [np.eye(4)]) == pytest.approx(500.0 * 0.002 / 0.5)


# ----------------------------------------------------------------------------- VSD


def square_depth(x0: int, x1: int, depth: float, shape=(40, 40)) -> np.ndarray:
    image = np.zeros(shape)
    image[10:20, x0:x1] = depth
    return image


def test_vsd_is_zero_for_a_perfect_estimate_and_one_for_a_miss() -> None:
    gt = square_depth(10, 20, 0.5)
    assert metrics.vsd(gt, gt, gt, delta=0.015, taus=[0.01, 0.05]) == [0.0, 0.0]
    miss = square_depth(25, 35, 0.5)
    assert metrics.vsd(miss, gt, gt, delta=0.015, taus=[0.01, 0.05]) == [1.0, 1.0]


def test_vsd_of_partly_overlapping_squares() -> None:
    """gt and estimate 10x10 squares overlapping by half: union 150 px, intersection 50 px, so
    VSD = 1 - 50/150 when the depths agree within tau, and 1 when they do not."""
    gt = square_depth(10, 20, 0.5)
    est = square_depth(15, 25, 0.52)  # 2 cm behind
    test = gt.copy()  # the scene is the object in front of an empty background (depth 0)
    errors = metrics.vsd(est, gt, test, delta=0.015, taus=[0.01, 0.03])
    assert errors == pytest.approx([1.0, 1.0 - 50 / 150])


def test_vsd_ignores_discrepancy_hidden_by_an_occluder() -> None:
    """An occluder covers the right half of the object in the scene.  The estimate differs only
    there, so VSD (which compares visible surface only) is 0; a visible difference counts."""
    gt = square_depth(10, 20, 0.5)
    test = gt.copy()
    test[10:20, 15:20] = 0.3  # occluder in front
    est_hidden_error = gt.copy()
    est_hidden_error[10:20, 15:20] = 0.6  # wrong, but only where nobody can see it
    assert metrics.vsd(est_hidden_error, gt, test, delta=0.015, taus=[0.01]) == [0.0]
    est_visible_error = gt.copy()
    est_visible_error[10:20, 10:12] = 0.6  # 20 visible pixels 10 cm off
    (error,) = metrics.vsd(est_visible_error, gt, test, delta=0.015, taus=[0.05])
    # visible gt: 50 px.  The wrong 20 px lie behind the scene surface by more than delta, but
    # the estimate's visibility includes gt's visible region (bop19), so they are compared and
    # count as discrepant: 20 of the 50 union pixels
    assert error == pytest.approx(20 / 50)


def test_vsd_uses_delta_for_visibility() -> None:
    """An estimate 1 cm behind the scene surface is visible with delta = 1.5 cm (BOP's default)
    but hidden with delta = 0.5 cm, where it only counts inside gt's visible region."""
    gt = square_depth(10, 20, 0.5)
    test = gt.copy()
    est = square_depth(15, 25, 0.51)
    visible_delta = metrics.vsd(est, gt, test, delta=0.015, taus=[0.05])[0]
    hidden_delta = metrics.vsd(est, gt, test, delta=0.005, taus=[0.05])[0]
    assert visible_delta == pytest.approx(1 - 50 / 150)
    # with the small delta, est pixels outside gt (x in 20..25) lie in front of an empty
    # background (depth 0 = visible), so the union is unchanged
    assert hidden_delta == pytest.approx(1 - 50 / 150)
    test_with_wall = test.copy()
    test_with_wall[10:20, 20:25] = 0.5  # a wall 1 cm in front of est, outside gt
    assert metrics.vsd(est, gt, test_with_wall, delta=0.005, taus=[0.05])[0] == pytest.approx(1 - 50 / 100)
    assert metrics.vsd(est, gt, test_with_wall, delta=0.015, taus=[0.05])[0] == pytest.approx(1 - 50 / 150)


def test_vsd_on_two_rendered_depth_maps() -> None:
    """A box rendered at the true pose and 1 cm further away: where both are visible the
    depths differ by exactly 1 cm, so VSD is 1 for tau below 1 cm and 1 - IoU above it."""
    box = trimesh.creation.box(extents=(0.08, 0.06, 0.04))
    pose_gt = geo.make_pose(np.eye(3), [0.0, 0.0, 0.5])
    pose_est = with_translation(pose_gt, [0.0, 0.0, 0.01])
    K_small = np.array([[500.0, 0.0, 63.5], [0.0, 500.0, 63.5], [0.0, 0.0, 1.0]])
    with Renderer(128, 128) as renderer:
        depth_gt = renderer.render([SceneItem("box", box, pose_gt)], K_small, depth_only=True).depth.astype(np.float64)
        depth_est = renderer.render([SceneItem("box", box, pose_est)], K_small, depth_only=True).depth.astype(np.float64)
    # the further box is smaller: its silhouette lies inside gt's, so IoU = |est| / |gt|
    m_gt, m_est = depth_gt > 0, depth_est > 0
    assert not (m_est & ~m_gt).any()
    iou = m_est.sum() / m_gt.sum()
    # analytic pixel-centre counts of the two front faces (at 0.48 and 0.49 m)
    count = lambda z: (2 * np.floor(500 * 0.04 / z + 0.5)) * (2 * np.floor(500 * 0.03 / z + 0.5))
    assert iou == pytest.approx(count(0.49) / count(0.48), abs=1e-9)
    errors = metrics.vsd(depth_est, depth_gt, depth_gt, delta=0.015, taus=[0.005, 0.015])
    assert errors == pytest.approx([1.0, 1.0 - iou])


def test_vsd_compares_distances_when_given_the_intrinsics() -> None:
    """bop_toolkit compares distances from the camera centre, not depths: off-axis pixels of
    a fronto-parallel plane 1 cm further away differ by more than 1 cm."""
    K_grid = np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 1.0]])
    depth = np.full((1, 11), 0.5)
    distance = metrics.depth_to_distance(depth, K_grid)
    assert distance[0, 0] == pytest.approx(0.5)
    assert distance[0, 10] == pytest.approx(0.5 * np.sqrt(2.0))  # u - cx = fx: 45 degrees off axis
    further = depth + 0.01
    # tau = 1.2 cm: depth differences (1 cm) pass everywhere; distance differences exceed it
    # where sqrt(1 + (u/10)^2) > 1.2, i.e. u >= 7 (4 of 11 pixels)
    assert metrics.vsd(further, depth, depth, delta=0.015, taus=[0.012]) == [0.0]
    assert metrics.vsd(further, depth, depth, delta=0.015, taus=[0.012], K=K_grid) == pytest.approx([4 / 11])


# ----------------------------------------------------------------------------- recall


def test_recall_is_the_mean_fraction_below_each_threshold() -> None:
    errors = [0.1, 0.2, 0.3, 0.4]
    assert metrics.recall(errors, [0.25]) == 0.5
    assert metrics.recall(errors, [0.15, 0.35]) == pytest.approx((0.25 + 0.75) / 2)
    assert metrics.recall(errors, [0.2]) == 0.25  # strictly below, as bop_toolkit
    assert np.isnan(metrics.recall([], [0.1]))


def test_bop_threshold_grids() -> None:
    np.testing.assert_allclose(metrics.BOP_MSSD_THRESHOLDS, np.arange(1, 11) * 0.05)
    np.testing.assert_allclose(metrics.BOP_MSPD_THRESHOLDS, np.arange(1, 11) * 5)
    np.testing.assert_allclose(metrics.BOP_VSD_TAUS, np.arange(1, 11) * 0.05)
    assert len(metrics.BOP_VSD_THRESHOLDS) == 10
