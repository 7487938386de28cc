"""Torch twins of :mod:`service.geometry` used inside training (batched, differentiable).

Each function mirrors one numpy function of the service; ``tests/test_torch_geometry.py``
proves they agree, because training and serving must compute the same flows and updates.
Shapes: ``B`` batch, ``H, W`` crop pixels, ``h, w`` = ``H/8, W/8``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from service.geometry import FLOW_STRIDE


def pixel_grid(height: int, width: int, device=None) -> torch.Tensor:
    """(H, W, 2) pixel-centre coordinates (u, v)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=device),
                          torch.arange(width, dtype=torch.float32, device=device), indexing="ij")
    return torch.stack([u, v], dim=-1)


def backproject_depth(depth: torch.Tensor, K: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """depth (B, H, W), K (B, 3, 3), pose (B, 4, 4) -> object-frame points (B, H, W, 3)."""
    b, h, w = depth.shape
    uv1 = torch.cat([pixel_grid(h, w, depth.device), torch.ones(h, w, 1, device=depth.device)], dim=-1)
    rays = torch.einsum("hwj,bij->bhwi", uv1, torch.linalg.inv(K))
    cam = rays * depth[..., None]
    rot, trans = pose[:, :3, :3], pose[:, :3, 3]
    obj = torch.einsum("bhwj,bji->bhwi", cam - trans[:, None, None, :], rot)  # R^T (X - t)
    return torch.where((depth > 0)[..., None], obj, torch.zeros_like(obj))


def pose_to_flow(points_obj: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Dense pose-induced flow (B, H, W, 2) in crop pixels; 0 off the object."""
    b, h, w, _ = points_obj.shape
    cam = torch.einsum("bij,bhwj->bhwi", pose[:, :3, :3], points_obj) + pose[:, None, None, :3, 3]
    uvw = torch.einsum("bij,bhwj->bhwi", K, cam)
    z = uvw[..., 2:3]
    z = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    flow = uvw[..., :2] / z - pixel_grid(h, w, points_obj.device)
    return torch.where(mask[..., None], flow, torch.zeros_like(flow))


def downsample_flow(flow: torch.Tensor, mask: torch.Tensor, stride: int = FLOW_STRIDE) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked stride x stride average: flow (B, H, W, 2), mask (B, H, W) ->
    coarse flow (B, 2, h, w) in coarse pixels, coarse mask (B, h, w)."""
    m = mask.float()[:, None]
    total = F.avg_pool2d(flow.permute(0, 3, 1, 2) * m, stride) * stride * stride
    count = F.avg_pool2d(m, stride) * stride * stride
    coarse = total / count.clamp(min=1.0) / stride
    return coarse, count[:, 0] > 0


def source_geometry(depth: torch.Tensor, K_crop: torch.Tensor, t_z: torch.Tensor) -> torch.Tensor:
    """(B, H, W) depth -> (B, 2, H, W) = (mask, relative depth in crop widths)."""
    b, h, w = depth.shape
    mask = depth > 0
    scale = (K_crop[:, 0, 0] / (t_z * w))[:, None, None]
    rel = torch.where(mask, (depth - t_z[:, None, None]) * scale, torch.zeros_like(depth))
    return torch.stack([mask.float(), rel], dim=1)


def rotation_from_6d(rot6d: torch.Tensor) -> torch.Tensor:
    """(B, 6) = first two columns -> (B, 3, 3) by Gram-Schmidt."""
    a1, a2 = rot6d[:, 0:3], rot6d[:, 3:6]
    b1 = F.normalize(a1, dim=-1, eps=1e-8)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def apply_pose_update(pose: torch.Tensor, rot6d: torch.Tensor, trans_update: torch.Tensor,
                      K_crop: torch.Tensor) -> torch.Tensor:
    """Batched :func:`service.geometry.apply_pose_update`: pose (B, 4, 4), rot6d (B, 6),
    trans_update (B, 3) = (v_x, v_y, log v_z), K_crop (B, 3, 3) -> (B, 4, 4)."""
    rot = rotation_from_6d(rot6d) @ pose[:, :3, :3]
    x, y, z = pose[:, 0, 3], pose[:, 1, 3], pose[:, 2, 3]
    z_new = torch.exp(trans_update[:, 2]) * z
    x_new = (trans_update[:, 0] / K_crop[:, 0, 0] + x / z) * z_new
    y_new = (trans_update[:, 1] / K_crop[:, 1, 1] + y / z) * z_new
    out = torch.zeros_like(pose)
    out[:, :3, :3] = rot
    out[:, :3, 3] = torch.stack([x_new, y_new, z_new], dim=-1)
    out[:, 3, 3] = 1.0
    return out
