"""Training (torch) and serving (numpy) geometry agree: the flows the network learns from are
the flows the service feeds it, and the pose update means the same on both sides."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from model_export import torch_geometry as tg
from service import geometry as geo

SIZE = 32  # crop side of the random depth maps (a multiple of the flow stride)
EXAMPLES = settings(max_examples=25, deadline=None)

unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1)


@st.composite
def poses(draw, depth=(0.3, 1.5)) -> np.ndarray:
    """Random object-to-camera poses in front of the camera (metres)."""
    q = np.asarray(draw(quaternions))
    w, x, y, z = q / np.linalg.norm(q)
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    t = [draw(st.floats(-0.1, 0.1)), draw(st.floats(-0.1, 0.1)), draw(st.floats(*depth))]
    return geo.make_pose(rot, t)


@st.composite
def crop_intrinsics(draw) -> np.ndarray:
    f = draw(st.floats(100.0, 1500.0))
    return np.array([[f * draw(st.floats(0.95, 1.05)), 0.0, draw(st.floats(10.0, 22.0))],
                     [0.0, f, draw(st.floats(10.0, 22.0))], [0.0, 0.0, 1.0]])


def depth_map(seed: int, z: float) -> np.ndarray:
    """A bumpy surface around depth ``z`` covering a random blob of the crop (0 elsewhere)."""
    rng = np.random.default_rng(seed)
    depth = z + rng.uniform(-0.05, 0.05, size=(SIZE, SIZE))
    v, u = np.mgrid[:SIZE, :SIZE]
    cx, cy, r = rng.uniform(8, 24), rng.uniform(8, 24), rng.uniform(5, 14)
    depth[(u - cx) ** 2 + (v - cy) ** 2 > r * r] = 0.0
    return depth


def t32(a: np.ndarray) -> torch.Tensor:
    """numpy -> float32 torch with a batch axis of 1."""
    return torch.from_numpy(np.asarray(a, dtype=np.float32))[None]


@EXAMPLES
@given(pose=poses(), K=crop_intrinsics(), seed=st.integers(0, 2**16))
def test_backproject_depth_agrees(pose, K, seed):
    depth = depth_map(seed, float(pose[2, 3]))
    expected = geo.backproject_depth(depth, K, pose)
    actual = tg.backproject_depth(t32(depth), t32(K), t32(pose))[0].numpy()
    np.testing.assert_allclose(actual, expected, atol=2e-6)


@EXAMPLES
@given(pose0=poses(), pose=poses(), K=crop_intrinsics(), seed=st.integers(0, 2**16))
def test_pose_to_flow_agrees(pose0, pose, K, seed):
    depth = depth_map(seed, float(pose0[2, 3]))
    mask = depth > 0
    points = geo.backproject_depth(depth, K, pose0)
    expected = geo.pose_to_flow(points, mask, K, pose)
    actual = tg.pose_to_flow(t32(points), torch.from_numpy(mask)[None], t32(K), t32(pose))[0].numpy()
    # float32 projection: the error is relative to the projected pixel coordinates (u + flow);
    # a few float32 ulps of the division by depth (hypothesis found 3.2e-5 px at scale 32 px)
    scale = SIZE + np.abs(expected).max()
    np.testing.assert_allclose(actual, expected, atol=4e-6 * scale)


@EXAMPLES
@given(seed=st.integers(0, 2**16), batch=st.integers(1, 3))
def test_downsample_flow_agrees(seed, batch):
    rng = np.random.default_rng(seed)
    flow = rng.normal(scale=20.0, size=(batch, SIZE, SIZE, 2))
    mask = np.stack([depth_map(seed + i, 1.0) > 0 for i in range(batch)])
    coarse, coarse_mask = geo.downsample_flow(flow, mask)
    coarse_t, coarse_mask_t = tg.downsample_flow(torch.from_numpy(flow.astype(np.float32)), torch.from_numpy(mask))
    np.testing.assert_allclose(coarse_t.permute(0, 2, 3, 1).numpy(), coarse, atol=1e-5)
    np.testing.assert_array_equal(coarse_mask_t.numpy(), coarse_mask)


@EXAMPLES
@given(pose=poses(), K=crop_intrinsics(), seed=st.integers(0, 2**16))
def test_source_geometry_agrees(pose, K, seed):
    depth = depth_map(seed, float(pose[2, 3]))
    expected = geo.source_geometry(depth, K, float(pose[2, 3]))
    actual = tg.source_geometry(t32(depth), t32(K), torch.tensor([pose[2, 3]], dtype=torch.float32))[0].numpy()
    np.testing.assert_allclose(actual, expected, atol=1e-5)


six_d = st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=6, max_size=6).filter(
    lambda v: np.linalg.norm(v[:3]) > 0.1 and np.linalg.norm(np.cross(v[:3], v[3:])) > 0.1 * np.linalg.norm(v[:3]))


@EXAMPLES
@given(rot6d=six_d)
def test_rotation_from_6d_agrees_and_is_a_rotation(rot6d):
    expected = geo.rotation_from_6d(np.asarray(rot6d))
    actual = tg.rotation_from_6d(t32(rot6d))[0].numpy()
    np.testing.assert_allclose(actual, expected, atol=1e-5)
    np.testing.assert_allclose(expected @ expected.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(expected) > 0


@EXAMPLES
@given(pose=poses(), rot6d=six_d, K=crop_intrinsics(),
       trans=st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-0.3, 0.3)))
def test_apply_pose_update_agrees(pose, rot6d, K, trans):
    expected = geo.apply_pose_update(pose, np.asarray(rot6d), np.asarray(trans), K)
    actual = tg.apply_pose_update(t32(pose), t32(rot6d), t32(trans), t32(K))[0].numpy()
    np.testing.assert_allclose(actual, expected, atol=1e-5)


@EXAMPLES
@given(pose=poses(), K=crop_intrinsics())
def test_identity_update_is_the_identity_in_both(pose, K):
    identity6d, zero = np.array([1.0, 0, 0, 0, 1, 0]), np.zeros(3)
    np.testing.assert_allclose(geo.apply_pose_update(pose, identity6d, zero, K), pose, atol=1e-12)
    np.testing.assert_allclose(tg.apply_pose_update(t32(pose), t32(identity6d), t32(zero), t32(K))[0].numpy(), pose,
                               atol=1e-6)


def test_batched_torch_update_matches_numpy_per_sample():
    """The batch axis carries independent samples (each with its own K_crop)."""
    rng = np.random.default_rng(0)
    pose_list = [geo.make_pose(geo.euler_to_matrix(rng.normal(size=3)), [0.01 * i, -0.02, 0.5 + 0.2 * i]) for i in range(3)]
    rot6d = rng.normal(size=(3, 6))
    trans = rng.normal(scale=[3.0, 3.0, 0.1], size=(3, 3))
    Ks = [np.array([[200.0 + 100 * i, 0, 16], [0, 210.0 + 100 * i, 15], [0, 0, 1]]) for i in range(3)]
    batched = tg.apply_pose_update(torch.tensor(np.stack(pose_list), dtype=torch.float32),
                                   torch.tensor(rot6d, dtype=torch.float32), torch.tensor(trans, dtype=torch.float32),
                                   torch.tensor(np.stack(Ks), dtype=torch.float32)).numpy()
    for i in range(3):
        np.testing.assert_allclose(batched[i], geo.apply_pose_update(pose_list[i], rot6d[i], trans[i], Ks[i]), atol=1e-5)
