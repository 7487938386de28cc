"""Photometric alignment: the last step's pose, refined against the image on the one render.

Why: at N = 4 the refinements fail on depth (the object's image scale), and the network reads
that scale from a 1/8-resolution correlation, to about a pixel at the object's rim, while a
depth error of 0.1 d is a 1-2 px scale error there.  The render at the initial pose and its
back-projected points already say, for any pose, where every rendered *pixel* lands in the
target crop.  So after the readout this module maximises the colour correlation between the
rendered pixels and the target sampled where the pose puts them, over the six pose
parameters, at full crop resolution: Levenberg-Marquardt on the per-cell zero-mean, unit-norm
residual (its squared sum over a cell is 2 - 2 NCC), with analytic Jacobians from the target's
image gradients.  No second render: the cost is a few remaps of a few thousand pixels per
iteration.

Which pixels: those of the cells that the image confirms (``service.readout.confirmed_cells``;
every cell where fewer than ``MIN_VISIBLE_CELLS`` are), so occluders do not pull, and not
within ``RIM_CROP_FRACTION`` of the render's silhouette: rim pixels mix object and background,
and with them the correlation peaks ~1 % off the true scale (measured against renders at the
ground-truth pose).  Frames: poses are 4x4 object-to-camera, the crop's intrinsics ``K_crop``.
The update ``x`` is (rotation vector about the object's origin in the camera frame, radians;
shift of the origin's image, crop px; log depth), the parameterisation of the network's own
update (``service.geometry.apply_pose_update``) with an additive image shift.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import sparse

from service import geometry as geo

_REMAP_COLUMNS = 128  # cv2.remap wants maps under 32767 rows: sample M pixels as (M/128, 128)
RIM_CROP_FRACTION = 1.0 / 64  # rim pixels dropped: 4 px at 256², 2 px at 128²


@dataclass(frozen=True)
class AlignmentConfig:
    iterations: int = 8  # Levenberg-Marquardt steps (each accepted only if the correlation rises)
    max_pixels: int = 3000  # rendered pixels used, evenly subsampled (cost scales with it)
    min_pixels: int = 200  # fewer usable pixels: keep the readout's pose
    # a result this far from the readout's pose is refused (a wrong basin, not a refinement)
    max_rotation_deg: float = 10.0
    max_shift_crop_fraction: float = 0.05
    max_log_depth: float = 0.1


@dataclass
class _Pixels:
    """The rendered pixels an alignment uses, fixed per request."""

    points: np.ndarray  # (M, 3) object frame
    cell: np.ndarray  # (M,) index into the compact list of used cells
    cell_sum: sparse.csr_matrix  # (cells, M): sums over each cell's pixels
    inv_count: np.ndarray  # (cells,)
    render_hat: np.ndarray  # (M, 3) rendered colours, zero-mean and unit-norm per cell


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M, C) bilinear samples of ``image`` (H, W, C float32) at ``uv`` (M, 2) crop pixels."""
    n = len(uv)
    pad = (-n) % _REMAP_COLUMNS
    as_map = lambda v: np.concatenate([v.astype(np.float32), np.zeros(pad, np.float32)]).reshape(-1, _REMAP_COLUMNS)
    out = cv2.remap(image, as_map(uv[:, 0]), as_map(uv[:, 1]), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(n + pad, -1)[:n].astype(np.float64)


def usable_pixels(projector: geo.CoarseFlowProjector, mask: np.ndarray, render_rgb: np.ndarray,
                  cells: np.ndarray | None, max_pixels: int) -> _Pixels | None:
    """The pixels of the ``cells`` ((C,) bool in ``cell_correspondences`` order; None = every
    cell) away from the silhouette, at most ``max_pixels`` of them; None if none."""
    size = mask.shape[0]
    rim = max(1, round(RIM_CROP_FRACTION * size))
    inner = cv2.erode(mask.astype(np.uint8), np.ones((2 * rim + 1, 2 * rim + 1), np.uint8)) > 0
    rows, cols = projector.pixels[:, 1].astype(np.intp), projector.pixels[:, 0].astype(np.intp)
    keep = inner[rows, cols]
    if cells is not None:
        in_cell = np.zeros(projector.count.size, dtype=bool)
        in_cell[np.flatnonzero(projector.count > 0)[cells]] = True
        keep &= in_cell[projector.cell]
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return None
    idx = idx[:: max(1, int(np.ceil(len(idx) / max_pixels)))]
    used, cell = np.unique(projector.cell[idx], return_inverse=True)
    m = len(idx)
    cell_sum = sparse.csr_matrix((np.ones(m), (cell, np.arange(m))), shape=(len(used), m))
    count = np.asarray(cell_sum.sum(axis=1)).ravel()
    inv_count = 1.0 / count
    rendered = render_rgb[rows[idx], cols[idx]].astype(np.float64)
    centred = rendered - (cell_sum @ rendered * inv_count[:, None])[cell]
    norm = np.sqrt(cell_sum @ (centred * centred).sum(axis=1))[cell] + 1e-6
    return _Pixels(projector.points[idx], cell, cell_sum, inv_count, centred / norm[:, None])


def perturbed(pose: np.ndarray, x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``pose`` moved by ``x`` = (rotation vector about the object's origin in the camera frame,
    radians (3); shift of the origin's image, crop px (2); log depth (1))."""
    rotation = cv2.Rodrigues(np.asarray(x[:3], dtype=np.float64).reshape(3, 1))[0]
    t = pose[:3, 3]
    z = t[2] * np.exp(x[5])
    u = K[0, 0] * t[0] / t[2] + x[3]
    v = K[1, 1] * t[1] / t[2] + x[4]
    return geo.make_pose(rotation @ pose[:3, :3], [u / K[0, 0] * z, v / K[1, 1] * z, z])


class PhotometricAlignment:
    """One object's alignment problem: its usable pixels and the target's colours and gradients."""

    def __init__(self, pixels: _Pixels, K_crop: np.ndarray, target_crop: np.ndarray) -> None:
        self.px = pixels
        self.K = K_crop
        target = target_crop.astype(np.float32)
        gx = cv2.Sobel(target, cv2.CV_32F, 1, 0, ksize=3) / 8.0  # d/du, per channel
        gy = cv2.Sobel(target, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        self.stack = np.concatenate([target, gx, gy], axis=-1)  # (S, S, 9): one remap per pose

    def _per_cell_mean(self, values: np.ndarray) -> np.ndarray:
        """The per-cell mean of ``values`` (M, ...), broadcast back to (M, ...)."""
        flat = values.reshape(len(values), -1)
        return ((self.px.cell_sum @ flat) * self.px.inv_count[:, None])[self.px.cell].reshape(values.shape)

    def evaluate(self, pose: np.ndarray):
        """Residual (M, 3), its cost, and what the Jacobian needs, at ``pose``."""
        cam = self.px.points @ pose[:3, :3].T + pose[:3, 3]  # (M, 3) camera frame
        uvw = cam @ self.K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        sampled = _sample(self.stack, uv)  # (M, 9)
        seen = sampled[:, :3] - self._per_cell_mean(sampled[:, :3])
        norm = np.sqrt(self.px.cell_sum @ (seen * seen).sum(axis=1))[self.px.cell] + 1e-6
        seen_hat = seen / norm[:, None]
        residual = seen_hat - self.px.render_hat
        # every cell's unit-norm residual sums to 2 - 2 NCC over its pixels: cells weigh the same
        cost = float((residual * residual).sum())
        return residual, cost, (cam, sampled, norm, seen_hat)

    def jacobian(self, pose: np.ndarray, cache) -> np.ndarray:
        """(3M, 6) d residual / d x at x = 0 (``perturbed``'s parameters), rows pixel-major."""
        cam, sampled, norm, seen_hat = cache
        t = pose[:3, 3]
        arm = cam - t  # (M, 3) the point relative to the object's origin, camera frame
        z = cam[:, 2]
        # d u / d cam and d v / d cam of the pinhole projection, (M, 3) each
        du_dcam = np.stack([self.K[0, 0] / z, np.zeros_like(z), -self.K[0, 0] * cam[:, 0] / z ** 2], axis=-1)
        dv_dcam = np.stack([np.zeros_like(z), self.K[1, 1] / z, -self.K[1, 1] * cam[:, 1] / z ** 2], axis=-1)

        def d_pixel(g: np.ndarray) -> np.ndarray:
            # d cam = w x arm (rotation), (t_z / f, 0, 0) / (0, t_z / f, 0) per px of shift, t per log depth
            return np.concatenate([np.cross(arm, g), (g[:, 0] * t[2] / self.K[0, 0])[:, None],
                                   (g[:, 1] * t[2] / self.K[1, 1])[:, None], (g @ t)[:, None]], axis=-1)

        du, dv = d_pixel(du_dcam), d_pixel(dv_dcam)  # (M, 6)
        grad_u, grad_v = sampled[:, 3:6], sampled[:, 6:9]  # (M, 3) target colour gradients
        d_seen = grad_u[:, :, None] * du[:, None, :] + grad_v[:, :, None] * dv[:, None, :]  # (M, 3, 6)
        d_seen = d_seen - self._per_cell_mean(d_seen)
        # d(b / |b|) = (I - b_hat b_hat^T) db / |b|, per cell over its pixels and channels
        along = (self.px.cell_sum @ np.einsum("mc,mck->mk", seen_hat, d_seen))[self.px.cell]  # (M, 6)
        J = (d_seen - seen_hat[:, :, None] * along[:, None, :]) / norm[:, None, None]
        return J.reshape(-1, 6)

    def solve(self, pose: np.ndarray, iterations: int) -> tuple[np.ndarray, float, float]:
        """(aligned pose, cost before, cost after): Levenberg-Marquardt from ``pose``."""
        residual, cost, cache = self.evaluate(pose)
        start_cost = cost
        damping = 1e-3
        for _ in range(iterations):
            J = self.jacobian(pose, cache)
            H = J.T @ J
            g = J.T @ residual.reshape(-1)
            for _ in range(4):  # raise the damping until a step lowers the cost
                step = -np.linalg.solve(H + damping * np.diag(np.diag(H) + 1e-9), g)
                candidate = perturbed(pose, step, self.K)
                r2, c2, cache2 = self.evaluate(candidate)
                if c2 < cost:
                    pose, residual, cost, cache = candidate, r2, c2, cache2
                    damping = max(damping / 3.0, 1e-6)
                    break
                damping *= 10.0
            else:
                break  # no step lowers the cost: converged
        return pose, start_cost, cost


def align_pose(projector: geo.CoarseFlowProjector, mask: np.ndarray, render_rgb: np.ndarray, target_crop: np.ndarray,
               K_crop: np.ndarray, pose: np.ndarray, cells: np.ndarray | None,
               config: AlignmentConfig = AlignmentConfig()) -> np.ndarray:
    """``pose`` (4x4 T_co) aligned photometrically on ``cells`` (see the module docstring), or
    ``pose`` itself where too few pixels are usable or the result moved implausibly far."""
    pixels = usable_pixels(projector, mask, render_rgb, cells, config.max_pixels)
    if pixels is None or len(pixels.points) < config.min_pixels:
        return pose
    aligned, _, _ = PhotometricAlignment(pixels, K_crop, target_crop).solve(pose, config.iterations)
    if not np.isfinite(aligned).all() or aligned[2, 3] <= 1e-3:
        return pose
    rotation_deg = geo.rotation_angle_deg(aligned[:3, :3], pose[:3, :3])
    uv_before = geo.project_points(K_crop, pose[:3, 3][None])[0]
    uv_after = geo.project_points(K_crop, aligned[:3, 3][None])[0]
    size = mask.shape[0]
    if (rotation_deg > config.max_rotation_deg
            or np.linalg.norm(uv_after - uv_before) > config.max_shift_crop_fraction * size
            or abs(np.log(aligned[2, 3] / pose[2, 3])) > config.max_log_depth):
        return pose
    return aligned
