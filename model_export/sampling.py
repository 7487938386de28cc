"""Random draws every synthetic generator shares: rotations, the initial-pose noise of SCFlow
and CosyPose, and the stored form of a scene's depth.

Kept apart from the generators so that each generator (``synth`` for v1, ``synth_v2``) imports
them without importing another generator.
"""

from __future__ import annotations

import numpy as np

from service.geometry import euler_to_matrix, make_pose


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed 3x3 rotation (from a normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def sample_initial_pose(pose_gt: np.ndarray, rng: np.random.Generator, cfg) -> np.ndarray:
    """Perturb the ground truth like SCFlow/CosyPose: Euler noise in the camera frame about the
    object's centre (rejected beyond ``cfg.rot_noise_max_deg``), Gaussian translation noise.
    ``cfg`` is any generator config with ``rot_noise_deg``, ``rot_noise_max_deg`` and
    ``trans_noise_m`` (x, y, z standard deviations in metres)."""
    while True:
        angles = rng.normal(scale=np.radians(cfg.rot_noise_deg), size=3)
        r_noise = euler_to_matrix(angles)
        angle = np.degrees(np.arccos(np.clip((np.trace(r_noise) - 1) / 2, -1, 1)))
        if angle <= cfg.rot_noise_max_deg:
            break
    t = pose_gt[:3, 3] + rng.normal(scale=cfg.trans_noise_m)
    t[2] = max(t[2], 0.1)
    return make_pose(r_noise @ pose_gt[:3, :3], t)


# Full-image sets (synth-v1, synth-v2, the sweep sets) also store the scene's depth, occluders
# included, for VSD: uint16 in SCENE_DEPTH_UNIT_M (0.1 mm, up to 6.5 m; 0 = no surface).
SCENE_DEPTH_KEY = "scene_depth"
SCENE_DEPTH_UNIT_M = 1e-4


def encode_scene_depth(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.round(depth_m / SCENE_DEPTH_UNIT_M), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def decode_scene_depth(depth: np.ndarray) -> np.ndarray:
    """Stored scene depth -> metres (float32, 0 = no surface)."""
    return depth.astype(np.float32) * np.float32(SCENE_DEPTH_UNIT_M)
