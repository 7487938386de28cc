"""Photometric alignment: the last step's pose, refined against the image on the one render.

Why: at N = 4 the refinements fail on depth (the object's image scale), and the network reads
that scale from a 1/8-resolution correlation, to about a pixel at the object's rim, while a
depth error of 0.1 d is a 1-2 px scale error there.  The render at the initial pose and its
back-projected points already say, for any pose, where every rendered *pixel* lands in the
target crop.  So after the readout this module maximises the colour correlation between the
rendered pixels and the target sampled where the pose puts them, over the six pose
parameters, at full crop resolution: Levenberg-Marquardt on the per-cell zero-mean, unit-norm
residual (its squared sum over a cell is 2 - 2 NCC), with analytic Jacobians from the target's
image gradients, its normal equations formed per cell without the Jacobian itself.  No second
render: the cost is a few remaps and array passes over a few thousand pixels per iteration.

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

from service import geometry as geo

_REMAP_COLUMNS = 128  # remap maps are (M/128, 128, 2)
RIM_CROP_FRACTION = 1.0 / 64  # rim pixels dropped: 4 px at 256², 2 px at 128²
FLAT_CELL_NORM = 1e-3  # a cell's centred target colours (0-255) with less norm carry no gradient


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
    """The rendered pixels an alignment uses, fixed per request, grouped by cell (a cell's
    pixels are consecutive, so per-cell sums are one ``np.add.reduceat``)."""

    points: np.ndarray  # (M, 3) object frame
    starts: np.ndarray  # (cells,) each used cell's first pixel
    count: np.ndarray  # (cells,) pixels per used cell
    render_hat: np.ndarray  # (M, 3) rendered colours, zero-mean and unit-norm per cell

    @property
    def cells(self) -> int:
        return len(self.count)

    def cell_sums(self, values: np.ndarray) -> np.ndarray:
        """(M, ...) per pixel -> (cells, ...) summed over each cell's pixels."""
        return np.add.reduceat(values, self.starts, axis=0)

    def per_pixel(self, per_cell: np.ndarray) -> np.ndarray:
        """(cells, ...) -> (M, ...): each cell's value at each of its pixels."""
        return np.repeat(per_cell, self.count, axis=0)

    def centred(self, values: np.ndarray) -> np.ndarray:
        """(M, k) minus each cell's mean."""
        return values - self.per_pixel(self.cell_sums(values) / self.count[:, None])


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
    idx = idx[np.argsort(projector.cell[idx], kind="stable")]  # group by cell
    cell = projector.cell[idx]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    count = np.diff(np.r_[starts, len(idx)])
    pixels = _Pixels(projector.points[idx].astype(np.float64), starts, count, np.empty((len(idx), 3)))
    centred = pixels.centred(render_rgb[rows[idx], cols[idx]].astype(np.float64))
    norm = np.sqrt(pixels.cell_sums(centred * centred).sum(axis=1)) + 1e-6
    pixels.render_hat = centred / pixels.per_pixel(norm)[:, None]
    return pixels


def perturbed(pose: np.ndarray, x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``pose`` moved by ``x`` = (rotation vector about the object's origin in the camera frame,
    radians (3); shift of the origin's image, crop px (2); log depth (1))."""
    rotation = cv2.Rodrigues(np.asarray(x[:3], dtype=np.float64).reshape(3, 1))[0]
    t = pose[:3, 3]
    z = t[2] * np.exp(x[5])
    u = K[0, 0] * t[0] / t[2] + x[3]
    v = K[1, 1] * t[1] / t[2] + x[4]
    return geo.make_pose(rotation @ pose[:3, :3], [u / K[0, 0] * z, v / K[1, 1] * z, z])


def projection_derivatives(points: np.ndarray, pose: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 6) d u / d x and d v / d x at x = 0 of the crop positions of ``points`` ((M, 3) object
    frame) at ``pose``, ``x`` being :func:`perturbed`'s parameters."""
    t = pose[:3, 3]
    arm = points @ pose[:3, :3].T  # (M, 3) the point relative to the object's origin, camera frame
    x, y, z = (arm + t).T  # camera frame
    fx, fy = K[0, 0], K[1, 1]
    inv_z = 1.0 / z
    # d u / d cam = fx (1/z, 0, -x/z^2), d v / d cam = fy (0, 1/z, -y/z^2); a rotation w moves
    # cam by w x arm, so d u / d w = arm x (d u / d cam); a shift of the origin's image by one px
    # moves cam by (t_z / f) along x or y; log depth scales t
    au, av = fx * inv_z, fy * inv_z
    bu, bv = -au * x * inv_z, -av * y * inv_z
    du = np.empty((len(z), 6))
    dv = np.empty((len(z), 6))
    du[:, 0], du[:, 1], du[:, 2] = arm[:, 1] * bu, arm[:, 2] * au - arm[:, 0] * bu, -arm[:, 1] * au
    dv[:, 0], dv[:, 1], dv[:, 2] = arm[:, 1] * bv - arm[:, 2] * av, -arm[:, 0] * bv, arm[:, 0] * av
    du[:, 3], du[:, 4], du[:, 5] = au * t[2] / fx, 0.0, au * t[0] + bu * t[2]
    dv[:, 3], dv[:, 4], dv[:, 5] = 0.0, av * t[2] / fy, av * t[1] + bv * t[2]
    return du, dv


class PhotometricAlignment:
    """One object's alignment problem: its usable pixels and the target's colours and gradients.
    Per pose the cost is one remap and a few array passes over the M pixels: the solver is
    numpy-bound at these sizes, so the code keeps the number of array operations low."""

    def __init__(self, pixels: _Pixels, K_crop: np.ndarray, target_crop: np.ndarray) -> None:
        self.px = pixels
        self.K = K_crop
        target = target_crop.astype(np.float32)
        gx = cv2.Sobel(target, cv2.CV_32F, 1, 0, ksize=3) / 8.0  # d/du, per channel
        gy = cv2.Sobel(target, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        self.stack = np.concatenate([target, gx, gy], axis=-1)  # (S, S, 9): one remap per pose
        m = len(pixels.points)
        self._points_h = np.concatenate([pixels.points, np.ones((m, 1))], axis=1)  # (M, 4)
        # cv2.remap wants maps under 32767 rows: the M sample positions as (M/128, 128, 2)
        self._map = np.zeros((m + (-m) % _REMAP_COLUMNS, 2), np.float32)

    def _sample(self, uv: np.ndarray) -> np.ndarray:
        """(M, 9) bilinear samples of the target's colours and gradients at ``uv`` (M, 2) crop px."""
        m = len(uv)
        self._map[:m] = uv
        out = cv2.remap(self.stack, self._map.reshape(-1, _REMAP_COLUMNS, 2), None, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 9)[:m].astype(np.float64)

    def evaluate(self, pose: np.ndarray):
        """Residual (M, 3), its cost, and what the Jacobian needs, at ``pose``."""
        uvw = self._points_h @ (self.K @ pose[:3]).T  # (M, 3) homogeneous crop pixels
        sampled = self._sample(uvw[:, :2] / uvw[:, 2:3])  # (M, 9)
        seen = self.px.centred(sampled[:, :3])
        cell_norm = np.sqrt(self.px.cell_sums(seen * seen).sum(axis=1)) + 1e-6  # (cells,)
        seen_hat = seen / self.px.per_pixel(cell_norm)[:, None]
        residual = seen_hat - self.px.render_hat
        # every cell's unit-norm residual sums to 2 - 2 NCC over its pixels: cells weigh the same
        cost = float(np.vdot(residual, residual))
        # A flat cell (one pixel, or target colours that do not vary) has a constant cost, so no
        # gradient; its 1 / |b| would only amplify rounding (and cancel badly in normal_equations).
        inv_norm = np.where(cell_norm > FLAT_CELL_NORM, 1.0 / cell_norm, 0.0)  # (cells,)
        return residual, cost, (sampled, seen_hat, inv_norm)

    def pixel_derivatives(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 6) d u / d x and d v / d x of every pixel's crop position at x = 0."""
        return projection_derivatives(self.px.points, pose, self.K)

    def normal_equations(self, pose: np.ndarray, cache, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J^T J (6, 6), J^T r (6,)) of the residual's Jacobian J (3M x 6, d residual / d x at
        x = 0, ``perturbed``'s parameters) without building J.  Per cell c,
        with D (3 n_c x 6) the raw colour derivatives (grad_u du^T + grad_v dv^T per pixel and
        channel), P the per-channel centring, b_hat the centred target colours over their norm |b|
        (s = b_hat^T b_hat: 1 up to the norm's epsilon) and a = D^T b_hat:
        J_c = (P D - b_hat a^T) / |b|, so J_c^T J_c = (D^T P D + (s - 2) a a^T) / |b|^2, with
        D^T P D = D^T D - sum over channels of S S^T / n_c (S: the channel's sum of D over the
        cell), and J_c^T r_c = (D^T r_c - a b_hat^T r_c) / |b| (r is centred)."""
        sampled, seen_hat, inv_norm = cache
        px = self.px
        du, dv = self.pixel_derivatives(pose)  # (M, 6)
        grad_u, grad_v = sampled[:, 3:6], sampled[:, 6:9]  # (M, 3)
        cell_weight = inv_norm * inv_norm  # (cells,) 1 / |b|^2
        w = px.per_pixel(cell_weight)  # (M,)
        # D^T D summed over pixels and channels, from the per-pixel 2x2 gradient products
        uu = np.einsum("mc,mc->m", grad_u, grad_u) * w
        uv = np.einsum("mc,mc->m", grad_u, grad_v) * w
        vv = np.einsum("mc,mc->m", grad_v, grad_v) * w
        cross = (du * uv[:, None]).T @ dv
        H = (du * uu[:, None]).T @ du + cross + cross.T + (dv * vv[:, None]).T @ dv
        # per cell and channel S = sum of grad du^T + grad dv^T: (cells, 3, 6) -> (3 cells, 6)
        d_sum = px.cell_sums(grad_u[:, :, None] * du[:, None, :] + grad_v[:, :, None] * dv[:, None, :])
        d_sum = d_sum.reshape(-1, 6)
        H -= (d_sum * np.repeat(cell_weight / px.count, 3)[:, None]).T @ d_sum
        # a = D^T b_hat per cell, and s
        a = px.cell_sums(np.einsum("mc,mc->m", seen_hat, grad_u)[:, None] * du
                         + np.einsum("mc,mc->m", seen_hat, grad_v)[:, None] * dv)  # (cells, 6)
        s = px.cell_sums(np.einsum("mc,mc->m", seen_hat, seen_hat))  # (cells,)
        H += (a * ((s - 2.0) * cell_weight)[:, None]).T @ a
        pixel_inv_norm = px.per_pixel(inv_norm)
        g = (np.einsum("mc,mc->m", residual, grad_u) * pixel_inv_norm) @ du
        g += (np.einsum("mc,mc->m", residual, grad_v) * pixel_inv_norm) @ dv
        g -= (px.cell_sums(np.einsum("mc,mc->m", seen_hat, residual)) * inv_norm) @ a
        return H, g

    def solve(self, pose: np.ndarray, iterations: int) -> tuple[np.ndarray, float, float]:
        """(aligned pose, cost before, cost after): Levenberg-Marquardt from ``pose``."""
        residual, cost, cache = self.evaluate(pose)
        start_cost = cost
        damping = 1e-3
        for _ in range(iterations):
            H, g = self.normal_equations(pose, cache, residual)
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
