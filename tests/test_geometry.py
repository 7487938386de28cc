"""The geometry core (service.geometry): SE(3), crop and K_crop, back-projection, pose-to-flow,
the pose-update parameterisation and the coarse flow reduction.

Frames: poses are object-to-camera, OpenCV camera (x right, y down, z forward), metres;
pixel centres at integer coordinates."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from service import geometry as geo
from service.rendering import Lighting, Renderer, SceneItem

# ----------------------------------------------------------------------------- strategies

finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def rotations(draw: st.DrawFn) -> np.ndarray:
    """Uniform-ish rotations from a normalised quaternion (w, x, y, z)."""
    q = np.array(draw(st.lists(st.floats(-1.0, 1.0, **finite), min_size=4, max_size=4)))
    assume(np.linalg.norm(q) > 0.1)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@st.composite
def poses(draw: st.DrawFn, min_z: float = 0.3, max_z: float = 2.0) -> np.ndarray:
    """Object-to-camera poses in front of the camera (metres)."""
    xy = draw(st.lists(st.floats(-0.3, 0.3, **finite), min_size=2, max_size=2))
    z = draw(st.floats(min_z, max_z, **finite))
    return geo.make_pose(draw(rotations()), [*xy, z])


@st.composite
def intrinsics(draw: st.DrawFn) -> np.ndarray:
    fx = draw(st.floats(200.0, 2000.0, **finite))
    fy = fx * draw(st.floats(0.9, 1.1, **finite))
    cx = draw(st.floats(100.0, 540.0, **finite))
    cy = draw(st.floats(100.0, 380.0, **finite))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def object_points(seed: int, n: int = 200, radius: float = 0.08) -> np.ndarray:
    """A cloud of object-frame points within ``radius`` metres of the origin."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-radius, radius, size=(n, 3))


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def renderer():
    with Renderer(128, 128) as r:
        yield r


def textured_box(extents=(0.08, 0.06, 0.04)) -> trimesh.Trimesh:
    """A subdivided box with smoothly varying vertex colours (a few cm wavelength), so rendered
    pixels have texture that interpolates well."""
    box = trimesh.creation.box(extents=extents)
    for _ in range(4):
        box = box.subdivide()
    x, y, z = box.vertices.T * 2 * np.pi / 0.03  # phase at a 3 cm wavelength
    colours = np.stack([128 + 100 * np.sin(x + 0.5 * y), 128 + 100 * np.sin(y + 0.7 * z + 1.0),
                        128 + 100 * np.sin(z + 0.3 * x + 2.0), np.full_like(x, 255)], axis=1)
    box.visual.vertex_colors = colours.astype(np.uint8)
    return box


# Ambient light only: a surface point has the same colour at every pose, so the colours of a
# render follow its geometry exactly (a directional light would shade rotated faces differently).
AMBIENT_ONLY = Lighting(ambient=1.0, directional=0.0)

K_CROP = np.array([[300.0, 0.0, 63.5], [0.0, 300.0, 63.5], [0.0, 0.0, 1.0]])

# ----------------------------------------------------------------------------- SE(3)


@given(poses(), poses(), st.integers(0, 2**16))
def test_invert_and_compose_are_consistent(a: np.ndarray, b: np.ndarray, seed: int) -> None:
    points = object_points(seed, 20)
    np.testing.assert_allclose(geo.invert_pose(a) @ a, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(geo.invert_pose(geo.invert_pose(a)), a, atol=1e-12)
    # composing transforms = applying them in turn
    np.testing.assert_allclose(geo.transform_points(a @ b, points),
                               geo.transform_points(a, geo.transform_points(b, points)), atol=1e-12)
    np.testing.assert_allclose(geo.invert_pose(a @ b), geo.invert_pose(b) @ geo.invert_pose(a), atol=1e-12)


def test_invert_pose_handles_batches() -> None:
    rng = np.random.default_rng(0)
    batch = np.stack([geo.make_pose(geo.euler_to_matrix(rng.normal(size=3)), rng.normal(size=3)) for _ in range(5)])
    inv = geo.invert_pose(batch.reshape(5, 1, 4, 4)).reshape(5, 4, 4)
    for pose, pose_inv in zip(batch, inv):
        np.testing.assert_allclose(pose_inv, np.linalg.inv(pose), atol=1e-12)


@given(rotations(), st.floats(1e-4, 179.0, **finite))
def test_rotation_angle_of_a_known_rotation(rotation: np.ndarray, angle_deg: float) -> None:
    rz = geo.euler_to_matrix(np.array([0.0, 0.0, np.radians(angle_deg)]))
    assert geo.rotation_angle_deg(rotation, rotation @ rz) == pytest.approx(angle_deg, abs=1e-6)


@given(rotations(), st.integers(0, 2**16))
def test_orthonormalize_repairs_a_slightly_wrong_rotation(rotation: np.ndarray, seed: int) -> None:
    noisy = rotation + np.random.default_rng(seed).normal(scale=1e-4, size=(3, 3))
    fixed = geo.orthonormalize(noisy)
    np.testing.assert_allclose(fixed @ fixed.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(fixed) == pytest.approx(1.0)
    assert geo.rotation_angle_deg(fixed, rotation) < 0.05


six_d = st.lists(st.floats(-10.0, 10.0, **finite), min_size=6, max_size=6).map(np.array)


@given(six_d)
def test_rotation_from_6d_is_a_rotation(rot6d: np.ndarray) -> None:
    a1, a2 = rot6d[:3], rot6d[3:]
    assume(np.linalg.norm(a1) > 1e-2 and np.linalg.norm(np.cross(a1, a2)) > 1e-2 * np.linalg.norm(a2) + 1e-3)
    rotation = geo.rotation_from_6d(rot6d)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    # the first column is the direction of a1, the second lies in the plane of a1 and a2
    np.testing.assert_allclose(rotation[:, 0], a1 / np.linalg.norm(a1), atol=1e-9)
    assert abs(np.dot(np.cross(a1, a2), rotation[:, 1])) < 1e-6 * np.linalg.norm(np.cross(a1, a2))


@given(rotations())
def test_rotation_from_6d_inverts_the_first_two_columns(rotation: np.ndarray) -> None:
    rot6d = np.concatenate([rotation[:, 0], rotation[:, 1]])
    np.testing.assert_allclose(geo.rotation_from_6d(rot6d), rotation, atol=1e-9)
    batch = np.stack([rot6d, rot6d]).reshape(2, 1, 6)
    assert geo.rotation_from_6d(batch).shape == (2, 1, 3, 3)


# ----------------------------------------------------------------------------- crop


@settings(max_examples=60)
@given(intrinsics(), poses(min_z=0.4), st.integers(0, 2**16), st.sampled_from([64, 128, 256]),
       st.floats(1.0, 1.5, **finite))
def test_crop_intrinsics_equal_projection_then_crop(K: np.ndarray, pose: np.ndarray, seed: int, size: int,
                                                    scale: float) -> None:
    points = object_points(seed)
    crop = geo.compute_crop(K, pose, points, size, scale=scale)
    cam = geo.transform_points(pose, points)
    uv = geo.project_points(K, cam)
    uv_then_crop = (np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ crop.affine.T)[:, :2]
    np.testing.assert_allclose(geo.project_points(crop.K_crop, cam), uv_then_crop, atol=1e-6)
    np.testing.assert_allclose(crop.K_crop, crop.affine @ K)
    # the crop is square, contains every projected point, and the bbox is centred
    x0, y0, x1, y1 = crop.box_xyxy
    assert x1 - x0 == pytest.approx(y1 - y0)
    assert (uv_then_crop >= -0.5 - 1e-6).all() and (uv_then_crop <= size - 0.5 + 1e-6).all()
    lo, hi = uv_then_crop.min(axis=0), uv_then_crop.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, [(size - 1) / 2] * 2, atol=1e-6)
    assert np.max(hi - lo) == pytest.approx(size / scale, rel=1e-6)


@pytest.mark.parametrize("side_px, size", [(50.0, 128), (200.0, 128), (128.0, 128)])
def test_warp_to_crop_moves_image_content_by_the_affine(side_px: float, size: int) -> None:
    """A smooth blob drawn at a sub-pixel spot lands at ``affine @ spot`` in the crop."""
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    spot = np.array([301.3, 252.7])
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    image = (255 * np.exp(-((u - spot[0]) ** 2 + (v - spot[1]) ** 2) / (2 * 4.0**2))).astype(np.float32)
    # a crop whose box is side_px wide around the spot: crop two points at that distance
    z = 1.0
    points_cam = np.array([[spot[0] - side_px / 2, spot[1] - side_px / 2], [spot[0] + side_px / 2, spot[1] + side_px / 2]])
    points_obj = np.column_stack([(points_cam - K[:2, 2]) / 500.0 * z, [z, z]])
    crop = geo.compute_crop(K, np.eye(4), points_obj, size, scale=1.0)
    warped = geo.warp_to_crop(image, crop).astype(np.float64)
    vv, uu = np.mgrid[0:size, 0:size]
    centroid = np.array([(uu * warped).sum(), (vv * warped).sum()]) / warped.sum()
    expected = (crop.affine @ np.array([*spot, 1.0]))[:2]
    np.testing.assert_allclose(centroid, expected, atol=0.05)


def test_render_with_k_crop_matches_the_cropped_full_render(demo_catalog) -> None:
    """Rendering with K_crop and cropping a full-image render agree (the pixel conventions of
    renderer and crop are the same)."""
    obj = demo_catalog.get("3")
    K = np.array([[572.4, 0.0, 319.5], [0.0, 572.4, 239.5], [0.0, 0.0, 1.0]])
    pose = geo.make_pose(geo.euler_to_matrix(np.radians([20.0, -30.0, 10.0])), [0.05, -0.03, 0.6])
    crop = geo.compute_crop(K, pose, obj.points, 128)
    with Renderer(640, 480) as full_renderer:
        full = full_renderer.render([SceneItem("3", obj.mesh, pose)], K)
        direct = full_renderer.render([SceneItem("3", obj.mesh, pose)], crop.K_crop, 128, 128)
    cropped_mask = geo.warp_to_crop(full.mask.astype(np.float32), crop) > 0.5
    iou = (cropped_mask & direct.mask).sum() / (cropped_mask | direct.mask).sum()
    assert iou > 0.97

    def centroid(mask: np.ndarray) -> np.ndarray:
        v, u = np.nonzero(mask)
        return np.array([u.mean(), v.mean()])

    np.testing.assert_allclose(centroid(cropped_mask), centroid(direct.mask), atol=0.2)


# ----------------------------------------------------------------------------- back-projection


@settings(max_examples=60)
@given(intrinsics(), poses(), st.integers(0, 2**16))
def test_backprojection_round_trips_to_the_pixel_grid(K: np.ndarray, pose: np.ndarray, seed: int) -> None:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.2, 3.0, size=(6, 7))
    depth[rng.random(depth.shape) < 0.3] = 0.0  # background pixels
    points = geo.backproject_depth(depth, K, pose)
    on = depth > 0
    assert (points[~on] == 0).all()
    cam = geo.transform_points(pose, points[on])
    np.testing.assert_allclose(cam[:, 2], depth[on], rtol=1e-9)
    np.testing.assert_allclose(geo.project_points(K, cam), geo.pixel_grid(6, 7)[on], atol=1e-6)


def test_pixel_grid_is_u_then_v() -> None:
    grid = geo.pixel_grid(2, 3)
    assert grid.shape == (2, 3, 2)
    assert tuple(grid[1, 2]) == (2.0, 1.0)


# ----------------------------------------------------------------------------- pose-to-flow


def _render_points(renderer: Renderer, key: str, mesh: trimesh.Trimesh, pose: np.ndarray):
    """Render ``mesh`` (cached in the renderer under ``key``) and back-project its depth."""
    rendered = renderer.render([SceneItem(key, mesh, pose)], K_CROP, lighting=AMBIENT_ONLY)
    return rendered, geo.backproject_depth(rendered.depth, K_CROP, pose)


def test_pose_to_flow_is_zero_at_the_rendered_pose(renderer: Renderer, demo_catalog) -> None:
    obj = demo_catalog.get("1")
    pose0 = geo.make_pose(geo.euler_to_matrix(np.radians([30.0, 10.0, -20.0])), [0.0, 0.0, 0.7])
    rendered, points = _render_points(renderer, "demo-1", obj.mesh, pose0)
    assert rendered.mask.sum() > 500
    flow = geo.pose_to_flow(points, rendered.mask, K_CROP, pose0)
    assert np.abs(flow).max() < 1e-3  # float32 depth: ~1e-7 relative
    assert (flow[~rendered.mask] == 0).all()


def test_pose_to_flow_of_an_in_plane_translation_is_the_analytic_shift(renderer: Renderer) -> None:
    """A fronto-parallel box moved parallel to the image plane: the flow is f*dx/z everywhere,
    and the render at the new pose is the old render shifted by exactly that."""
    box = textured_box(extents=(0.1033, 0.0817, 0.04))  # edges away from pixel centres
    z_front = 0.6
    pose0 = geo.make_pose(np.eye(3), [0.0, 0.0, z_front + 0.02])
    shift_px = np.array([5.0, -3.0])
    pose1 = pose0.copy()
    pose1[:2, 3] += shift_px * z_front / K_CROP[0, 0]
    rendered0, points = _render_points(renderer, "flat-box", box, pose0)
    flow = geo.pose_to_flow(points, rendered0.mask, K_CROP, pose1)
    np.testing.assert_allclose(flow[rendered0.mask], np.broadcast_to(shift_px, flow[rendered0.mask].shape), atol=1e-3)

    rendered1 = renderer.render([SceneItem("flat-box", box, pose1)], K_CROP, lighting=AMBIENT_ONLY)
    dx, dy = shift_px.astype(int)
    shifted = np.zeros_like(rendered0.mask)
    shifted[max(dy, 0):128 + min(dy, 0), max(dx, 0):128 + min(dx, 0)] = \
        rendered0.mask[max(-dy, 0):128 + min(-dy, 0), max(-dx, 0):128 + min(-dx, 0)]
    assert (shifted == rendered1.mask).all()
    # the texture moved with it
    moved_back = np.roll(np.roll(rendered1.rgb, -dy, axis=0), -dx, axis=1)
    interior = cv2.erode(rendered0.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert np.abs(moved_back[interior].astype(int) - rendered0.rgb[interior].astype(int)).max() <= 2


def test_pose_to_flow_matches_rendered_features_at_a_known_motion(renderer: Renderer) -> None:
    """Render a textured object at P0 and at P1 (rotation and translation): every render
    pixel u, followed along pose_to_flow(P1), lands on the same surface point in the P1
    render: same depth and same colour."""
    box = textured_box()
    pose0 = geo.make_pose(geo.euler_to_matrix(np.radians([25.0, -35.0, 10.0])), [0.0, 0.0, 0.55])
    pose1 = geo.make_pose(geo.euler_to_matrix(np.radians([4.0, 3.0, -2.0])) @ pose0[:3, :3],
                          pose0[:3, 3] + [0.006, -0.004, 0.01])
    rendered0, points = _render_points(renderer, "box", box, pose0)
    rendered1 = renderer.render([SceneItem("box", box, pose1)], K_CROP, lighting=AMBIENT_ONLY)
    flow = geo.pose_to_flow(points, rendered0.mask, K_CROP, pose1)
    assert np.linalg.norm(flow[rendered0.mask], axis=-1).mean() > 3.0  # a real motion

    interior0 = cv2.erode(rendered0.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    target = (geo.pixel_grid(128, 128) + flow).astype(np.float32)
    depth_at_target = cv2.remap(rendered1.depth, target[..., 0], target[..., 1], cv2.INTER_LINEAR)
    depth_expected = geo.transform_points(pose1, points[interior0])[:, 2]
    depth_error = np.abs(depth_at_target[interior0] - depth_expected)
    # a few pixels turn away from the camera (self-occlusion at P1); all others agree to < 1 mm
    assert np.mean(depth_error < 1e-3) > 0.98

    rgb_at_target = cv2.remap(rendered1.rgb, target[..., 0], target[..., 1], cv2.INTER_LINEAR)
    colour_error = np.abs(rgb_at_target[interior0].astype(float) - rendered0.rgb[interior0]).mean()
    colour_error_without_flow = np.abs(rendered1.rgb[interior0].astype(float) - rendered0.rgb[interior0]).mean()
    assert colour_error < 3.0 and colour_error < 0.1 * colour_error_without_flow  # grey levels


# ----------------------------------------------------------------------------- flow reduction


def test_downsample_flow_averages_over_the_object_only() -> None:
    flow = np.zeros((16, 16, 2), dtype=np.float32)
    mask = np.zeros((16, 16), dtype=bool)
    # block (0, 0): full mask, constant flow (8, -16) -> (1, -2) coarse pixels
    flow[:8, :8] = (8.0, -16.0)
    mask[:8, :8] = True
    # block (0, 1): left half on the object with flow 16, right half off it with garbage
    flow[:8, 8:12] = (16.0, 0.0)
    flow[:8, 12:16] = (1000.0, 1000.0)
    mask[:8, 8:12] = True
    # block (1, 0): one object pixel; block (1, 1): none
    flow[12, 3] = (-24.0, 8.0)
    mask[12, 3] = True
    coarse, coarse_mask = geo.downsample_flow(flow, mask)
    assert coarse.shape == (2, 2, 2) and coarse.dtype == np.float32
    np.testing.assert_allclose(coarse[0, 0], (1.0, -2.0))
    np.testing.assert_allclose(coarse[0, 1], (2.0, 0.0))
    np.testing.assert_allclose(coarse[1, 0], (-3.0, 1.0))
    np.testing.assert_allclose(coarse[1, 1], (0.0, 0.0))
    assert coarse_mask.tolist() == [[True, True], [True, False]]


def test_downsample_flow_batches_like_single_items() -> None:
    rng = np.random.default_rng(0)
    flow = rng.normal(size=(3, 32, 24, 2)).astype(np.float32)
    mask = rng.random((3, 32, 24)) < 0.5
    coarse, coarse_mask = geo.downsample_flow(flow, mask, stride=4)
    assert coarse.shape == (3, 8, 6, 2)
    for i in range(3):
        single, single_mask = geo.downsample_flow(flow[i], mask[i], stride=4)
        np.testing.assert_allclose(coarse[i], single, rtol=1e-6)
        np.testing.assert_array_equal(coarse_mask[i], single_mask)


@pytest.mark.parametrize("stride", [8, 4])
def test_coarse_flow_projector_equals_the_dense_projection_downsampled(renderer: Renderer, demo_catalog,
                                                                       stride: int) -> None:
    """The serving loop's sparse projector gives the same coarse flow and coarse mask as
    pose_to_flow followed by downsample_flow, for poses near and far from the rendered one."""
    obj = demo_catalog.get("2")
    pose0 = geo.make_pose(geo.euler_to_matrix(np.radians([-20.0, 40.0, 15.0])), [0.01, -0.02, 0.6])
    rendered, points = _render_points(renderer, "demo-2", obj.mesh, pose0)
    projector = geo.CoarseFlowProjector(points, rendered.mask, K_CROP, stride)
    for angles, shift in (([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), ([3.0, -5.0, 8.0], [0.01, 0.005, -0.03]),
                          ([25.0, 10.0, -30.0], [-0.04, 0.02, 0.1])):
        pose = geo.make_pose(geo.euler_to_matrix(np.radians(angles)) @ pose0[:3, :3], pose0[:3, 3] + shift)
        expected, expected_mask = geo.downsample_flow(geo.pose_to_flow(points, rendered.mask, K_CROP, pose),
                                                      rendered.mask, stride)
        actual = projector.coarse_flow(pose)
        assert actual.shape == expected.shape and actual.dtype == np.float32
        np.testing.assert_allclose(actual, expected, atol=1e-4)
        np.testing.assert_array_equal(projector.coarse_mask, expected_mask)


# ----------------------------------------------------------------------------- pose update

IDENTITY_6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


@given(poses(), intrinsics())
def test_identity_update_leaves_the_pose_unchanged(pose: np.ndarray, K: np.ndarray) -> None:
    np.testing.assert_allclose(geo.apply_pose_update(pose, IDENTITY_6D, np.zeros(3), K), pose, atol=1e-12)


@given(poses(), intrinsics(), rotations(), st.floats(-20, 20, **finite), st.floats(-20, 20, **finite),
       st.floats(-0.3, 0.3, **finite))
def test_pose_update_moves_the_projected_centre_by_the_pixel_update(
        pose: np.ndarray, K: np.ndarray, rot_delta: np.ndarray, vx: float, vy: float, log_vz: float) -> None:
    """(v_x, v_y) are crop pixels of the projected object origin; v_z scales depth; the rotation
    is applied in the camera frame (left-multiplied)."""
    rot6d = np.concatenate([rot_delta[:, 0], rot_delta[:, 1]])
    updated = geo.apply_pose_update(pose, rot6d, np.array([vx, vy, log_vz]), K)
    centre_before = geo.project_points(K, pose[:3, 3][None])[0]
    centre_after = geo.project_points(K, updated[:3, 3][None])[0]
    np.testing.assert_allclose(centre_after - centre_before, [vx, vy], atol=1e-6)
    assert updated[2, 3] == pytest.approx(pose[2, 3] * np.exp(log_vz))
    np.testing.assert_allclose(updated[:3, :3], rot_delta @ pose[:3, :3], atol=1e-9)


def test_source_geometry_is_mask_and_relative_depth() -> None:
    depth = np.zeros((8, 8), dtype=np.float32)
    depth[2:4, 2:4] = 0.55
    K = np.array([[100.0, 0, 3.5], [0, 100.0, 3.5], [0, 0, 1]])
    geometry = geo.source_geometry(depth, K, t_z=0.5)
    assert geometry.shape == (2, 8, 8) and geometry.dtype == np.float32
    np.testing.assert_array_equal(geometry[0], depth > 0)
    # (0.55 - 0.5) * 100 / (0.5 * 8) = 1.25 crop widths of relief
    np.testing.assert_allclose(geometry[1][depth > 0], 1.25, rtol=1e-5)
    assert (geometry[1][depth == 0] == 0).all()
