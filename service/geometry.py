"""Geometry core shared by training and serving (numpy, pure functions).

Conventions (see README "Conventions"):

* Camera frame is OpenCV's: x right, y down, z forward.
* A pose is a 4x4 object-to-camera transform ``T_co`` (rotation row-major, translation in
  metres): ``X_cam = R @ X_obj + t``.
* Intrinsics ``K`` are 3x3 in pixels, pixel centres at integer coordinates.
* Flow is defined from the *rendered* image (at the initial pose P0) to the *target* crop, in
  crop pixels: a render pixel ``u`` corresponds to target pixel ``u + flow(u)``.
* The network works at 1/8 of the crop resolution.  Full-resolution flow is reduced to that
  grid by a *masked* 8x8 average (mean over the object's pixels in each block, 0 where the
  block has none) and divided by 8.  ``model_export.torch_geometry`` does the same in torch and
  a test proves they agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLOW_STRIDE = 8  # feature-map stride of the network: flows at 1/8 resolution


# ----------------------------------------------------------------------------- SE(3)


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a 3-vector translation."""
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    pose[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (or a batch ``(..., 4, 4)``)."""
    rot = pose[..., :3, :3]
    trans = pose[..., :3, 3]
    inv = np.zeros_like(pose)
    inv[..., :3, :3] = np.swapaxes(rot, -1, -2)
    inv[..., :3, 3] = -np.einsum("...ji,...j->...i", rot, trans)
    inv[..., 3, 3] = 1.0
    return inv


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to ``(N, 3)`` points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def project_points(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection of ``(N, 3)`` camera-frame points to ``(N, 2)`` pixels."""
    uvw = points_cam @ K.T
    z = np.where(np.abs(uvw[:, 2:3]) < 1e-12, 1e-12, uvw[:, 2:3])
    return uvw[:, :2] / z


def rotation_angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, in degrees.

    atan2 of the sine (from the skew part) and cosine (from the trace) stays accurate for
    tiny angles, where arccos of the trace alone loses ~sqrt(eps) to rounding."""
    rel = rot_a.T @ rot_b
    sin = np.linalg.norm([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]]) / 2.0
    cos = (np.trace(rel) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(sin, cos)))


def euler_to_matrix(angles_rad: np.ndarray) -> np.ndarray:
    """Rotation from intrinsic-free x-y-z Euler angles: ``Rz @ Ry @ Rx``."""
    ax, ay, az = angles_rad
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def orthonormalize(rotation: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), used to clean slightly non-orthonormal client input."""
    u, _, vt = np.linalg.svd(rotation)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def rotation_from_6d(rot6d: np.ndarray) -> np.ndarray:
    """Gram-Schmidt of the 6D representation (Zhou et al.): the two first *columns* of R.

    ``rot6d`` is ``(..., 6)`` = (a1, a2); returns ``(..., 3, 3)``.
    """
    a1, a2 = rot6d[..., 0:3], rot6d[..., 3:6]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True).clip(1e-8)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True).clip(1e-8)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


# ----------------------------------------------------------------------------- crop


@dataclass(frozen=True)
class Crop:
    """A square crop of the camera image resized to ``size`` x ``size`` pixels.

    ``affine`` (3x3) maps original pixel coordinates to crop pixel coordinates; because it is
    a scale plus shift, ``K_crop = affine @ K`` and poses are unchanged by cropping.
    """

    affine: np.ndarray
    K_crop: np.ndarray
    size: int
    box_xyxy: tuple[float, float, float, float]  # crop box in original pixel-edge coordinates


def compute_crop(
    K: np.ndarray,
    pose: np.ndarray,
    points_obj: np.ndarray,
    size: int,
    scale: float = 1.2,
    min_side_px: float = 8.0,
) -> Crop:
    """Square crop around ``points_obj`` (object frame, metres) projected at ``pose``.

    The box is centred on the projected points' bounding box and its side is the bbox's
    longer side times ``scale`` (CosyPose/SCFlow practice: 1.1-1.4 random in training, fixed
    at inference).
    """
    uv = project_points(K, transform_points(pose, points_obj))
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    centre = (lo + hi) / 2.0 + 0.5  # to pixel-edge coordinates
    side = max(float(np.max(hi - lo)) * scale, min_side_px)
    x0, y0 = centre - side / 2.0
    a = size / side
    # crop pixel j has its centre at edge coordinate x0 + (j + 0.5) / a; pixel u at u + 0.5
    affine = np.array(
        [[a, 0.0, (0.5 - x0) * a - 0.5], [0.0, a, (0.5 - y0) * a - 0.5], [0.0, 0.0, 1.0]]
    )
    return Crop(affine=affine, K_crop=affine @ K, size=size, box_xyxy=(x0, y0, x0 + side, y0 + side))


def warp_to_crop(image: np.ndarray, crop: Crop, interpolation: int | None = None) -> np.ndarray:
    """Resample ``image`` (H, W[, C]) into the crop; pixels outside the image become 0."""
    import cv2  # noqa: PLC0415 - keeps the geometry core importable without OpenCV

    flags = cv2.INTER_LINEAR if interpolation is None else interpolation
    return cv2.warpAffine(
        image, crop.affine[:2], (crop.size, crop.size), flags=flags,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )


# ----------------------------------------------------------------------------- flow


def pixel_grid(height: int, width: int) -> np.ndarray:
    """``(H, W, 2)`` pixel coordinates (u, v) at pixel centres."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    return np.stack([u, v], axis=-1)


def backproject_depth(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Back-project a depth map rendered at ``pose`` into the object frame.

    ``depth`` is ``(H, W)`` metres (0 = background); returns ``(H, W, 3)`` object-frame points
    (0 where depth is 0).  This is done once per request, at the initial pose P0.
    """
    rows, cols = np.nonzero(depth > 0)
    points_obj = np.zeros(depth.shape + (3,))
    points_obj[rows, cols] = backproject_pixels(depth, rows, cols, K, pose)
    return points_obj


def backproject_pixels(depth: np.ndarray, rows: np.ndarray, cols: np.ndarray, K: np.ndarray,
                       pose: np.ndarray) -> np.ndarray:
    """:func:`backproject_depth` at the pixels ``(rows, cols)`` only: ``(M, 3)`` object-frame
    points (for a few sampled pixels it skips transforming the whole map)."""
    z = depth[rows, cols]
    uv1 = np.stack([cols, rows, np.ones_like(rows)], axis=-1).astype(np.float64)
    points_cam = (uv1 @ np.linalg.inv(K).T) * z[:, None]
    inv = invert_pose(pose)
    return points_cam @ inv[:3, :3].T + inv[:3, 3]


def pose_to_flow(points_obj: np.ndarray, mask: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Dense pose-induced flow (the paper's shape constraint), in crop pixels.

    For every rendered pixel u with object point X(u): ``flow(u) = pi(K (R X + t)) - u``;
    0 off the object.  ``points_obj`` (H, W, 3) from :func:`backproject_depth`.
    """
    h, w = mask.shape
    cam = points_obj @ pose[:3, :3].T + pose[:3, 3]
    uvw = cam @ K.T
    z = np.where(np.abs(uvw[..., 2:3]) < 1e-9, 1e-9, uvw[..., 2:3])
    flow = uvw[..., :2] / z - pixel_grid(h, w)
    return np.where(mask[..., None], flow, 0.0)


def downsample_flow(flow: np.ndarray, mask: np.ndarray, stride: int = FLOW_STRIDE) -> tuple[np.ndarray, np.ndarray]:
    """Masked ``stride`` x ``stride`` average of a full-resolution flow, in 1/stride pixels.

    ``flow`` is (H, W, 2) or (B, H, W, 2), ``mask`` the matching boolean (…, H, W).
    Returns (coarse flow (…, H/s, W/s, 2) in coarse pixels, coarse mask (…, H/s, W/s)).
    """
    *lead, h, w, _ = flow.shape
    m = mask.astype(np.float32).reshape(*lead, h // stride, stride, w // stride, stride)
    f = flow.astype(np.float32).reshape(*lead, h // stride, stride, w // stride, stride, 2)
    count = m.sum(axis=(-3, -1))
    total = (f * m[..., None]).sum(axis=(-4, -2))
    coarse = total / np.maximum(count, 1.0)[..., None] / stride
    return coarse.astype(np.float32), count > 0


class CoarseFlowProjector:
    """``downsample_flow(pose_to_flow(points, mask, K, pose), mask, stride)`` for many poses of
    one render, computed on the masked pixels only.

    The serving loop projects the same render points once per iteration; keeping the masked
    points, their pixel positions and their coarse cell (all fixed per request) turns each
    projection into one 3x4 transform of M points and two ``bincount`` sums (~0.15 ms for a
    128x128 crop instead of ~1.4 ms over every pixel of the dense map).
    """

    def __init__(self, points_obj: np.ndarray, mask: np.ndarray, K: np.ndarray, stride: int = FLOW_STRIDE) -> None:
        h, w = mask.shape
        rows, cols = np.nonzero(mask)
        self.points = points_obj[rows, cols]  # (M, 3) object frame
        self.pixels = np.stack([cols, rows], axis=-1).astype(np.float64)  # (M, 2) = (u, v)
        self.K = K
        self.stride = stride
        self.grid_shape = (h // stride, w // stride)
        self.cell = (rows // stride) * self.grid_shape[1] + cols // stride  # (M,) flat coarse index
        self.count = np.bincount(self.cell, minlength=self.grid_shape[0] * self.grid_shape[1])
        self.coarse_mask = (self.count > 0).reshape(self.grid_shape)

    def coarse_flow(self, pose: np.ndarray) -> np.ndarray:
        """(H/s, W/s, 2) float32 mean pose-induced flow per coarse cell, in coarse pixels (0 in
        cells without rendered pixels)."""
        P = self.K @ pose[:3, :]  # (3, 4): object frame -> homogeneous crop pixels
        uvw = self.points @ P[:, :3].T + P[:, 3]
        z = np.where(np.abs(uvw[:, 2]) < 1e-9, 1e-9, uvw[:, 2])
        flow = uvw[:, :2] / z[:, None] - self.pixels  # (M, 2) crop pixels
        cells = self.count.size
        total = np.stack([np.bincount(self.cell, weights=flow[:, 0], minlength=cells),
                          np.bincount(self.cell, weights=flow[:, 1], minlength=cells)], axis=-1)
        coarse = total / np.maximum(self.count, 1)[:, None] / self.stride
        return coarse.reshape(*self.grid_shape, 2).astype(np.float32)

    def cell_correspondences(self, coarse_flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 2D-3D correspondences that a coarse flow ((2, H/s, W/s), coarse pixels, from
        this render to the target) implies: for every rendered cell its mean object-frame point
        (C, 3) and the target-crop pixel (C, 2) that its mean render pixel moves to."""
        cells = self.count.size
        keep = self.count > 0
        mean = lambda values: np.bincount(self.cell, weights=values, minlength=cells)[keep] / self.count[keep]
        points = np.stack([mean(self.points[:, i]) for i in range(3)], axis=-1)
        pixels = np.stack([mean(self.pixels[:, i]) for i in range(2)], axis=-1)
        return points, pixels + coarse_flow.reshape(2, -1).T[keep] * self.stride


# ----------------------------------------------------------------------------- pose update


def apply_pose_update(
    pose: np.ndarray, rot6d: np.ndarray, trans_update: np.ndarray, K_crop: np.ndarray
) -> np.ndarray:
    """CosyPose/MegaPose update, the parameterisation shared with training.

    ``rot6d`` (6,) -> R_delta (Gram-Schmidt); ``trans_update`` = (v_x, v_y, log v_z):
    ``R_k = R_delta R_{k-1}``; ``z_k = exp(log v_z) z_{k-1}``;
    ``x_k / z_k = v_x / f_x + x_{k-1} / z_{k-1}`` (same for y with f_y), with ``f`` the crop
    focal, so (v_x, v_y) are crop pixels.  The identity prediction is ``rot6d = (1,0,0,0,1,0)``,
    ``trans_update = 0``.
    """
    rot_delta = rotation_from_6d(np.asarray(rot6d, dtype=np.float64))
    vx, vy, log_vz = np.asarray(trans_update, dtype=np.float64)
    x, y, z = pose[:3, 3]
    z_new = np.exp(log_vz) * z
    x_new = (vx / K_crop[0, 0] + x / z) * z_new
    y_new = (vy / K_crop[1, 1] + y / z) * z_new
    return make_pose(rot_delta @ pose[:3, :3], [x_new, y_new, z_new])


def source_geometry(depth: np.ndarray, K_crop: np.ndarray, t_z: float) -> np.ndarray:
    """The render's geometry as network input: ``(2, H, W)`` float32 = (mask, relative depth).

    Relative depth is the depth relief around the initial pose's centre expressed in crop
    widths, ``(d - t_z) * f_x / (t_z * W)``, which does not depend on object size or distance,
    so one class-agnostic network serves every mesh.
    """
    h, w = depth.shape
    mask = depth > 0
    rel = np.where(mask, (depth - t_z) * K_crop[0, 0] / (t_z * w), 0.0)
    return np.stack([mask.astype(np.float32), rel.astype(np.float32)])
