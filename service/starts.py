"""Multi-start refinement: more starting poses per object, and the pick among their results.

Why: below 0.4 visible the single-start failures barely move from their start (median
rotation error 26.7 -> 23.0 degrees at N = 4, ``docs/results/occluded_failures_256.txt``): the
refinement is local.  Refining also from the initial pose turned out of plane and keeping the
pose that most starts converge to is a coarse global search that needs no new network; the
score alone picks worse (``scripts/multi_start_probe.py``, ``docs/results/multi_start_probe_256.txt``).

Frames: poses are 4x4 object-to-camera; a start turns the initial rotation about a camera axis
through the object's origin and keeps its translation, so every start shares the initial
pose's crop.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from service import metrics

START_TURN_DEG = 20.0  # the out-of-plane turn of the extra starts (the training noise is N(0, 15 deg) per axis)
# (camera axis, sign) of the extra starts, in the order they are added: +x, -x, +y, -y
_TURNS = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0))
MAX_STARTS = 1 + len(_TURNS)
AGREEMENT_DIAMETERS = 0.1  # two results agree when ADD(-S) between them is below this share of the diameter


def start_poses(initial_pose: np.ndarray, count: int) -> list[np.ndarray]:
    """``count`` (1..MAX_STARTS) starting poses: ``initial_pose`` first, then the turned ones."""
    if not 1 <= count <= MAX_STARTS:
        raise ValueError(f"starts {count} must be in 1..{MAX_STARTS}")
    out = [initial_pose.copy()]
    for axis, sign in _TURNS[:count - 1]:
        rotvec = np.zeros(3)
        rotvec[axis] = sign * np.deg2rad(START_TURN_DEG)
        turned = initial_pose.copy()
        turned[:3, :3] = cv2.Rodrigues(rotvec)[0] @ initial_pose[:3, :3]
        out.append(turned)
    return out


def consensus_pick(poses: Sequence[np.ndarray], scores: Sequence[float], points: np.ndarray, diameter: float,
                   symmetric: bool) -> int:
    """The index of the result the most results agree with (itself included; ADD(-S) between
    the two poses on ``points`` (N, 3) below AGREEMENT_DIAMETERS x ``diameter``), ties broken
    by the higher score: where the starts converge to one pose, that pose."""
    radius = AGREEMENT_DIAMETERS * diameter
    votes = [sum(metrics.add_or_adds(p, q, points, symmetric) < radius for q in poses) for p in poses]
    return max(range(len(poses)), key=lambda k: (votes[k], scores[k]))
