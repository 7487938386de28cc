"""Pose-error metrics with the bop_toolkit definitions (numpy + scipy).

All poses are 4x4 object-to-camera; model points and distances are in the same unit (metres
in this project).  Symmetries are 4x4 object-frame transforms from
:func:`symmetry_transforms`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from service.geometry import project_points, transform_points


def add(pose_est: np.ndarray, pose_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD: mean distance between corresponding model points."""
    return float(np.linalg.norm(transform_points(pose_est, points) - transform_points(pose_gt, points), axis=1).mean())


def adds(pose_est: np.ndarray, pose_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD-S: mean distance from each ground-truth point to its nearest estimated point."""
    est = transform_points(pose_est, points)
    gt = transform_points(pose_gt, points)
    dist, _ = cKDTree(est).query(gt, k=1)
    return float(dist.mean())


def add_or_adds(pose_est: np.ndarray, pose_gt: np.ndarray, points: np.ndarray, symmetric: bool) -> float:
    """ADD(-S): ADD-S for symmetric objects, ADD otherwise (the LINEMOD convention)."""
    return adds(pose_est, pose_gt, points) if symmetric else add(pose_est, pose_gt, points)


def symmetry_transforms(
    discrete: Sequence[np.ndarray] = (),
    continuous: Sequence[dict] = (),
    diameter: float = 1.0,
    max_discretisation_step: float = 0.01,
) -> list[np.ndarray]:
    """All symmetry transforms of an object, identity included (bop_toolkit semantics).

    ``discrete``: 4x4 matrices (translation in the points' unit).  ``continuous``: dicts with
    ``axis`` (3,) and ``offset`` (3,), discretised so that a point at the diameter's distance
    moves at most ``max_discretisation_step * diameter`` between samples.  Discrete and
    continuous symmetries are combined.
    """
    discrete_all = [np.eye(4)] + [np.asarray(t, dtype=np.float64).reshape(4, 4) for t in discrete]
    continuous_all = [np.eye(4)]
    for sym in continuous:
        axis = np.asarray(sym["axis"], dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(sym.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64)
        steps = int(np.ceil(np.pi / max_discretisation_step))  # arc of the diameter's radius
        for i in range(1, steps):
            angle = 2.0 * np.pi * i / steps
            rot = _axis_angle(axis, angle)
            t = np.eye(4)
            t[:3, :3] = rot
            t[:3, 3] = offset - rot @ offset
            continuous_all.append(t)
    return [c @ d for d in discrete_all for c in continuous_all]


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def mssd(pose_est: np.ndarray, pose_gt: np.ndarray, points: np.ndarray, symmetries: Sequence[np.ndarray]) -> float:
    """Maximum Symmetry-aware Surface Distance: min over symmetries of the max point distance."""
    est = transform_points(pose_est, points)
    return float(min(np.linalg.norm(est - transform_points(pose_gt @ s, points), axis=1).max() for s in symmetries))


def mspd(pose_est: np.ndarray, pose_gt: np.ndarray, points: np.ndarray, K: np.ndarray,
         symmetries: Sequence[np.ndarray]) -> float:
    """Maximum Symmetry-aware Projection Distance in pixels (scale by 640/width for BOP)."""
    est = project_points(K, transform_points(pose_est, points))
    return float(min(np.linalg.norm(est - project_points(K, transform_points(pose_gt @ s, points)), axis=1).max()
                     for s in symmetries))


def vsd(depth_est: np.ndarray, depth_gt: np.ndarray, depth_test: np.ndarray, delta: float, taus: Sequence[float],
        visib_gt: np.ndarray | None = None, K: np.ndarray | None = None) -> list[float]:
    """Visible Surface Discrepancy for each tau (bop_toolkit's normalised-by-union form).

    ``depth_est``/``depth_gt``: renders of the object at the estimated / true pose (0 = none);
    ``depth_test``: the test image's depth.  Visibility masks follow bop_toolkit (bop19):
    visible where the render is in front of the scene or within ``delta`` of it, or where the
    scene has no depth; the estimate is also visible wherever it covers gt's visible region.
    With ``K`` the three maps are converted to distances from the camera centre first, as
    bop_toolkit does; without it they are compared as given.
    """
    if K is not None:
        depth_est, depth_gt, depth_test = (depth_to_distance(d, K) for d in (depth_est, depth_gt, depth_test))
    if visib_gt is None:
        visib_gt = _visibility(depth_test, depth_gt, delta, None)
    visib_est = _visibility(depth_test, depth_est, delta, visib_gt)
    union = np.logical_or(visib_gt, visib_est)
    inter = np.logical_and(visib_gt, visib_est)
    union_count = union.sum()
    if union_count == 0:
        return [1.0 for _ in taus]
    diff = np.abs(depth_est[inter] - depth_gt[inter])
    return [float((union_count - (diff < tau).sum()) / union_count) for tau in taus]


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth along the optical axis (H, W) -> distance from the camera centre (0 stays 0)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(x * x + y * y + 1.0)


def _visibility(depth_test: np.ndarray, depth_model: np.ndarray, delta: float, visib_gt: np.ndarray | None) -> np.ndarray:
    valid = depth_model > 0
    if visib_gt is None:
        return valid & ((depth_test == 0) | (depth_model - depth_test <= delta))
    # estimated-pose visibility: also visible where it overlaps the gt visible region
    return valid & ((depth_test == 0) | (depth_model - depth_test <= delta) | visib_gt)


def recall(errors: Sequence[float], thresholds: Sequence[float]) -> float:
    """Mean over thresholds of the fraction of errors below each (BOP's AR of one error)."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    return float(np.mean([(e < t).mean() for t in thresholds]))


BOP_MSSD_THRESHOLDS = tuple(np.arange(0.05, 0.51, 0.05))  # times the diameter
BOP_MSPD_THRESHOLDS = tuple(np.arange(5, 51, 5))  # pixels at 640 px width
BOP_VSD_TAUS = tuple(np.arange(0.05, 0.51, 0.05))  # times the diameter
BOP_VSD_THRESHOLDS = tuple(np.arange(0.05, 0.51, 0.05))
