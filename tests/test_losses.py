"""The training loss: point matching in 0.1 d units and its symmetry handling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model_export.bop import MAX_TRAINING_SYMMETRIES, training_symmetries
from model_export.losses import disentangled_point_matching, nearest_symmetric_pose
from service import geometry as geo
from service.catalog import ObjectInfo


def _pose(angles_deg, t) -> torch.Tensor:
    return torch.from_numpy(geo.make_pose(geo.euler_to_matrix(np.radians(angles_deg)), t)).float()


def _flip_z() -> torch.Tensor:
    """A 180° turn about the object's z axis: the symmetry of a box-like object."""
    s = torch.eye(4)
    s[0, 0] = s[1, 1] = -1.0
    return s


POINTS = torch.from_numpy(np.random.default_rng(0).uniform(-0.05, 0.05, (1, 500, 3))).float()
DIAMETER = torch.tensor([0.17])


def test_point_matching_is_zero_at_the_truth_and_one_at_a_tenth_of_the_diameter_shift():
    gt = _pose([10.0, 20.0, 30.0], [0.0, 0.0, 0.8])[None]
    assert float(disentangled_point_matching(gt, gt, POINTS, DIAMETER)) < 1e-5
    shifted = gt.clone()
    shifted[0, 0, 3] += 0.1 * float(DIAMETER)  # x shift of 0.1 d: only the image-plane term sees it
    np.testing.assert_allclose(float(disentangled_point_matching(shifted, gt, POINTS, DIAMETER)), 1.0, rtol=1e-3)


def test_the_symmetric_equivalent_nearest_the_initial_pose_is_the_target():
    gt = _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.8])[None]
    symmetries = torch.stack([torch.eye(4), _flip_z()])[None]  # (1, 2, 4, 4)
    near_flip = gt @ _flip_z() @ _pose([3.0, -2.0, 5.0], [0.002, 0.0, 0.0])  # starts by the flipped copy
    chosen = nearest_symmetric_pose(near_flip, gt, POINTS, symmetries)
    torch.testing.assert_close(chosen, gt @ _flip_z())
    near_truth = gt @ _pose([3.0, -2.0, 5.0], [0.002, 0.0, 0.0])
    torch.testing.assert_close(nearest_symmetric_pose(near_truth, gt, POINTS, symmetries), gt)
    # a prediction on the flipped copy costs nothing against the chosen target, a lot against gt
    flipped = gt @ _flip_z()
    assert float(disentangled_point_matching(flipped, chosen, POINTS, DIAMETER)) < 1e-5
    assert float(disentangled_point_matching(flipped, gt, POINTS, DIAMETER)) > 3.0


def test_training_symmetries_of_bop_objects_are_padded_and_start_with_the_identity():
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # end over end (180° about x): a can's discrete symmetry
    mesh = Path("unused.ply")
    none = ObjectInfo("1", "plain", 0.1, (), (), mesh)
    discrete = ObjectInfo("2", "box", 0.1, (flip,), (), mesh)
    both = ObjectInfo("3", "can", 0.1, (flip,), ({"axis": np.array([0.0, 0.0, 1.0]), "offset": np.zeros(3)},), mesh)
    for info, distinct in ((none, 1), (discrete, 2), (both, 64)):
        syms = training_symmetries(info)
        assert syms.shape == (MAX_TRAINING_SYMMETRIES, 4, 4) and syms.dtype == np.float32
        np.testing.assert_allclose(syms[0], np.eye(4))
        assert len(np.unique(syms.round(5), axis=0)) == distinct
        np.testing.assert_allclose(syms[:, :3, :3] @ syms[:, :3, :3].transpose(0, 2, 1),
                                   np.broadcast_to(np.eye(3), (MAX_TRAINING_SYMMETRIES, 3, 3)), atol=1e-5)
