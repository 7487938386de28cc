"""GMFlow's loss: sum_j gamma^(N-j) (L_pose + k * L_flow) (paper Sec. III-D)."""

from __future__ import annotations

import torch

from model_export import torch_geometry as tg
from model_export.network import RefinementOutput


def disentangled_point_matching(pose_pred: torch.Tensor, pose_gt: torch.Tensor, points: torch.Tensor,
                                diameter: torch.Tensor) -> torch.Tensor:
    """Point-matching loss split as in CosyPose into rotation, image-plane translation and depth
    terms (each an L1 over the model points with the other components taken from the truth),
    in units of 0.1 * diameter so that the ADD-0.1d threshold is 1.  (B,) per sample.

    Symmetric objects: ``pose_gt`` is the symmetric equivalent chosen by
    :func:`nearest_symmetric_pose` (the procedural objects have none; BOP shards carry them)."""
    r_p, t_p = pose_pred[:, :3, :3], pose_pred[:, :3, 3]
    r_g, t_g = pose_gt[:, :3, :3], pose_gt[:, :3, 3]
    gt = points @ r_g.transpose(1, 2) + t_g[:, None]
    rot = points @ r_p.transpose(1, 2) + t_g[:, None]
    z_g, z_p = t_g[:, 2:3], t_p[:, 2:3]
    t_xy = torch.cat([t_p[:, :2] / z_p * z_g, z_g], dim=1)
    t_z = torch.cat([t_g[:, :2] / z_g * z_p, z_p], dim=1)
    base = points @ r_g.transpose(1, 2)
    terms = [(rot - gt), (base + t_xy[:, None] - gt), (base + t_z[:, None] - gt)]
    per_sample = sum(t.abs().sum(-1).mean(-1) for t in terms)
    return per_sample / (0.1 * diameter)


def nearest_symmetric_pose(pose_ref: torch.Tensor, pose_gt: torch.Tensor, points: torch.Tensor,
                           symmetries: torch.Tensor, max_points: int = 256) -> torch.Tensor:
    """The equivalent ground truth ``pose_gt @ S`` (S among ``symmetries`` (B, M, 4, 4), object
    frame, identity included) whose model points lie closest to those at ``pose_ref`` (B, 4, 4):
    (B, 4, 4).

    The refiner is trained towards the symmetric copy of the truth nearest its *initial* pose:
    a refiner cannot jump between symmetric modes, and one target for every iteration keeps the
    pose and flow terms consistent (the flow target is induced by the same pose)."""
    pts = points[:, :: max(1, points.shape[1] // max_points)]  # (B, P, 3) object frame
    candidates = pose_gt[:, None] @ symmetries  # (B, M, 4, 4)
    at_candidates = pts[:, None] @ candidates[..., :3, :3].transpose(-1, -2) + candidates[..., None, :3, 3]  # (B, M, P, 3)
    at_ref = pts @ pose_ref[:, :3, :3].transpose(1, 2) + pose_ref[:, None, :3, 3]  # (B, P, 3)
    best = (at_candidates - at_ref[:, None]).norm(dim=-1).mean(dim=-1).argmin(dim=1)  # (B,)
    return candidates[torch.arange(len(best), device=best.device), best]


def sequence_loss(out: RefinementOutput, batch: dict[str, torch.Tensor], gamma: float = 0.8,
                  flow_weight: float = 0.1) -> tuple[torch.Tensor, dict[str, float]]:
    depth = batch["source_depth"]
    with torch.autocast(depth.device.type, enabled=False):
        K, pose0, pose_gt = batch["K_crop"], batch["pose_init"], batch["pose_gt"]
        if "symmetries" in batch:
            pose_gt = nearest_symmetric_pose(pose0, pose_gt, batch["points"], batch["symmetries"])
        mask = depth > 0
        points_obj = tg.backproject_depth(depth, K, pose0)
        flow_gt, coarse_mask = tg.downsample_flow(tg.pose_to_flow(points_obj, mask, K, pose_gt), mask)
        cm = coarse_mask[:, None].float()
        n = len(out.poses)
        total = torch.zeros((), device=depth.device)
        last_pose = last_flow = torch.zeros((), device=depth.device)
        for j, (pose, flow_inter) in enumerate(zip(out.poses, out.flows_inter), start=1):
            l_pose = disentangled_point_matching(pose, pose_gt, batch["points"], batch["diameter"]).mean()
            # L1 in full-resolution crop pixels inside the render mask
            l_flow = ((flow_inter.float() - flow_gt).abs() * 8.0 * cm).sum() / (2 * cm.sum()).clamp(min=1)
            total = total + gamma ** (n - j) * (l_pose + flow_weight * l_flow)
            last_pose, last_flow = l_pose, l_flow
    return total, {"loss": float(total.detach()), "pose": float(last_pose.detach()), "flow_px": float(last_flow.detach())}
