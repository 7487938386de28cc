"""Pose readouts: which pose a refinement step reports.

The network's pose head regresses the update from the flow; its depth converges slowly
(on synth-v1 at N = 4 the 256² model reaches ~60 % ADD-0.1d, and ~87 % with the true depth).
The step's intermediate flow f_inter, the network's estimate of where every rendered cell
lies in the target, gives with the render's back-projected points a set of 2D-3D
correspondences; a RANSAC PnP fit to them (the readout of flow-based refiners such as PFA) is
a second estimate of the same pose.  ``flow_pnp`` reports that fit, seeded with the head's
pose, from the second step on (after one step the flow is too coarse: 22.0 against 26.8 % at
N = 1), and falls back to the head's pose when the fit fails.  The head's pose still drives the
loop (the next step's query flow), as in training: feeding the fit back measured worse
(`scripts/flow_pnp_probe.py`).  The model's manifest names its readout (``pose_readout``).
"""

from __future__ import annotations

import cv2
import numpy as np

from service import geometry as geo

READOUTS = ("head", "flow_pnp")
# RANSAC inlier threshold as a share of the crop side: 4 px at 256², 2 px at 128² (one
# coarse cell is 8 px; f_inter's L1 error is ~5-6 px at 256²).
RANSAC_THRESHOLD_CROP_FRACTION = 1.0 / 64
MIN_CORRESPONDENCES = 6
FLOW_PNP_FIRST_STEP = 2  # 1-based: the first step whose pose flow_pnp reports


def check_readout(name: str) -> str:
    if name not in READOUTS:
        raise ValueError(f"pose readout {name!r}: expected one of {', '.join(READOUTS)}")
    return name


def flow_pnp_pose(projector: geo.CoarseFlowProjector, flow_inter: np.ndarray, K_crop: np.ndarray,
                  head_pose: np.ndarray, crop_size: int) -> tuple[np.ndarray, float]:
    """The pose whose projection best fits ``flow_inter`` ((2, H/s, W/s), coarse pixels) and the
    share of the rendered cells it fits within the threshold; ``(head_pose, 0.0)`` when the fit
    fails.  RANSAC PnP seeded with ``head_pose`` (4x4 T_co), then Levenberg-Marquardt on the
    inliers.  (A trimmed LM fit from the head's pose without RANSAC costs 6 instead of 22 ms
    per object here, but scored 63.2 against 64.3 % at N = 4.)"""
    points, targets = projector.cell_correspondences(flow_inter)
    if len(points) < MIN_CORRESPONDENCES:
        return head_pose, 0.0
    rvec, _ = cv2.Rodrigues(head_pose[:3, :3])
    tvec = head_pose[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points, targets, K_crop, None, rvec, tvec, useExtrinsicGuess=True, iterationsCount=200,
        reprojectionError=RANSAC_THRESHOLD_CROP_FRACTION * crop_size, confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < MIN_CORRESPONDENCES:
        return head_pose, 0.0
    idx = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(points[idx], targets[idx], K_crop, None, rvec, tvec)
    if not np.isfinite(tvec).all() or tvec[2, 0] <= 1e-3:  # behind the camera: no pose
        return head_pose, 0.0
    return geo.make_pose(cv2.Rodrigues(rvec)[0], tvec[:, 0]), len(idx) / len(points)
