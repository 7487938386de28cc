"""GMFlow in PyTorch: encoders, correlation pyramid, Global Motion Capture, update block,
pose head.  Variants are data: :class:`GMFlowConfig` instances made by builder functions.

The model is split the way it is exported and served:

* :class:`GMFlowEncoder` — run once per request: feature encoder on target and render, the
  all-pairs correlation pyramid, the context encoder (hidden / context) and the parts of the
  GMC that depend on the context only (C and g).
* :class:`GMFlowStep` — one iteration: correlation lookup at the query flow, motion encoder,
  GMC, SepConvGRU, flow head (-> intermediate flow), pose head (-> pose update).

Between steps the *pose-induced* flow of the updated pose becomes the next query flow
(the paper's shape constraint); with ``shape_constraint=False`` (ablation C0) the intermediate
flow is used instead.  That loop lives outside the modules (``GMFlow.forward`` for training,
``service.pipeline`` for serving) because it is numpy geometry at serving time.

Shapes: ``B`` batch; crop ``S x S``; features at ``h = w = S/8``; ``N = h*w``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from model_export import torch_geometry as tg


@dataclass(frozen=True)
class GMFlowConfig:
    name: str = "gmflow-small"
    input_size: int = 128  # crop side in pixels (multiple of 8 * 2**(corr_levels-1))
    encoder_widths: tuple[int, int, int] = (32, 48, 64)  # residual stages at 1/2, 1/4, 1/8
    feature_dim: int = 96  # D of the matching features
    hidden_dim: int = 64  # GRU hidden state (tanh half of the context encoder)
    context_dim: int = 64  # context features (ReLU half)
    corr_levels: int = 4
    corr_radius: int = 4
    motion_dim: int = 80  # motion encoder output (incl. the 2 flow channels)
    gmc_dim: int = 64  # D of the Global Motion Capture
    pose_head_widths: tuple[int, int, int] = (64, 96, 128)
    # Units of the pose head's translation outputs: (v_x, v_y) in crop pixels and log v_z per
    # unit of the last layer.  A 1-2 cm offset at 0.8 m is 5-40 crop pixels; without this
    # scale the zero-initialised last layer needs weights ~20x larger and AdamW at lr 4e-4
    # took thousands of steps to grow them (the translation barely moved after 5k steps).
    pose_translation_scale: tuple[float, float, float] = (16.0, 16.0, 0.1)
    pose_rotation_scale: float = 4.0  # the same for the 6D rotation's offset from the identity
    use_gmc: bool = True  # False = ablation B0 (no global motion)
    shape_constraint: bool = True  # False = ablation C0 (query with the intermediate flow)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "GMFlowConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def gmflow_small(**overrides) -> GMFlowConfig:
    """CPU-sized variant (RAFT-small-like widths) trained and shipped here."""
    return GMFlowConfig(**overrides)


def gmflow_base(**overrides) -> GMFlowConfig:
    """The paper's sizes (RAFT-basic encoders 64/96/128 -> 256, hidden/context 128+128)."""
    base = dict(name="gmflow-base", input_size=256, encoder_widths=(64, 96, 128), feature_dim=256,
                hidden_dim=128, context_dim=128, motion_dim=128, gmc_dim=128, pose_head_widths=(128, 192, 256))
    return GMFlowConfig(**{**base, **overrides})


def gmflow_tiny(**overrides) -> GMFlowConfig:
    """Minimal widths for fast tests."""
    tiny = dict(name="gmflow-tiny", input_size=64, encoder_widths=(8, 12, 16), feature_dim=16, hidden_dim=16,
                context_dim=16, corr_levels=2, corr_radius=2, motion_dim=18, gmc_dim=16, pose_head_widths=(16, 16, 16))
    return GMFlowConfig(**{**tiny, **overrides})


VARIANTS = {"gmflow-small": gmflow_small, "gmflow-base": gmflow_base, "gmflow-tiny": gmflow_tiny}


# ----------------------------------------------------------------------------- encoders


class ResidualBlock(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_dim, out_dim, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(out_dim, out_dim, 3, padding=1)
        self.norm1, self.norm2 = _norm(norm, out_dim), _norm(norm, out_dim)
        self.skip = None
        if stride != 1 or in_dim != out_dim:
            self.skip = nn.Sequential(nn.Conv2d(in_dim, out_dim, 1, stride=stride), _norm(norm, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        return F.relu((x if self.skip is None else self.skip(x)) + y)


def _norm(kind: str, dim: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(dim)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}")


class ConvEncoder(nn.Module):
    """7x7 stride-2 stem, then two residual blocks at each of 1/2, 1/4, 1/8 (six in all)."""

    def __init__(self, widths: tuple[int, int, int], out_dim: int, norm: str) -> None:
        super().__init__()
        w1, w2, w3 = widths
        self.stem = nn.Sequential(nn.Conv2d(3, w1, 7, stride=2, padding=3), _norm(norm, w1), nn.ReLU())
        self.stages = nn.Sequential(
            ResidualBlock(w1, w1, 1, norm), ResidualBlock(w1, w1, 1, norm),  # 1/2
            ResidualBlock(w1, w2, 2, norm), ResidualBlock(w2, w2, 1, norm),  # 1/4
            ResidualBlock(w2, w3, 2, norm), ResidualBlock(w3, w3, 1, norm),  # 1/8
        )
        self.out = nn.Conv2d(w3, out_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.stages(self.stem(x)))


def normalize_image(image: torch.Tensor) -> torch.Tensor:
    """uint8-range float RGB (B, 3, S, S) -> [-1, 1]."""
    return image * (2.0 / 255.0) - 1.0


class GMFlowEncoder(nn.Module):
    """Once per request.  Inputs: target crop and render (B, 3, S, S) in [0, 255], render
    geometry (B, 2, S, S) from ``source_geometry``.  Outputs (dict): ``corr{l}`` (B*N, 1, h_l, w_l),
    ``hidden`` (B, Hd, h, w), ``context`` (B, Cd, h, w), ``gmc_c`` (B, G, h, w), ``gmc_g`` (B, G),
    ``geometry`` (B, 4, h, w)."""

    def __init__(self, cfg: GMFlowConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.feature_encoder = ConvEncoder(cfg.encoder_widths, cfg.feature_dim, norm="instance")
        self.context_encoder = ConvEncoder(cfg.encoder_widths, cfg.hidden_dim + cfg.context_dim, norm="none")
        self.gmc_context = GMCContext(cfg.context_dim, cfg.gmc_dim) if cfg.use_gmc else None

    def forward(self, target: torch.Tensor, render: torch.Tensor, render_geometry: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        b = target.shape[0]
        feats = self.feature_encoder(normalize_image(torch.cat([render, target], dim=0)))
        f_render, f_target = feats[:b].float(), feats[b:].float()
        with fp32(f_render.device):
            pyramid = correlation_pyramid(f_render, f_target, cfg.corr_levels)
        ctx = self.context_encoder(normalize_image(render)).float()
        hidden = torch.tanh(ctx[:, : cfg.hidden_dim])
        context = F.relu(ctx[:, cfg.hidden_dim:])
        out = {f"corr{level}": corr for level, corr in enumerate(pyramid)}
        out.update(hidden=hidden, context=context, geometry=coarse_geometry(render_geometry))
        if self.gmc_context is not None:
            out["gmc_c"], out["gmc_g"] = self.gmc_context(context)
        return out


def fp32(device: torch.device):
    """Region where autocast (on ``device``'s type: CPU or CUDA) is off: correlation, sampling
    and pose maths stay float32."""
    return torch.autocast(device.type, enabled=False)


def correlation_pyramid(f_render: torch.Tensor, f_target: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """All-pairs correlation / sqrt(D), average-pooled over the target axes.

    (B, D, h, w) x2 -> [(B*N, 1, h/2^l, w/2^l)] with row n = render pixel n (row-major).
    """
    b, d, h, w = f_render.shape
    corr = torch.einsum("bdn,bdm->bnm", f_render.reshape(b, d, h * w), f_target.reshape(b, d, h * w))
    corr = corr.reshape(b * h * w, 1, h, w) / math.sqrt(d)
    pyramid = [corr]
    for _ in range(levels - 1):
        corr = F.avg_pool2d(corr, 2, stride=2)
        pyramid.append(corr)
    return pyramid


def coarse_geometry(render_geometry: torch.Tensor) -> torch.Tensor:
    """(B, 2, S, S) (mask, relative depth) -> (B, 4, h, w): mask coverage, mean relative depth
    over the object's pixels, and normalised x, y of each cell (so the pose head knows where)."""
    mask, rel = render_geometry[:, 0:1], render_geometry[:, 1:2]
    coverage = F.avg_pool2d(mask, 8)
    rel_mean = F.avg_pool2d(rel * mask, 8) / coverage.clamp(min=1.0 / 64)
    b, _, h, w = coverage.shape
    ys = torch.linspace(-1.0, 1.0, h, device=mask.device).view(1, 1, h, 1).expand(b, 1, h, w)
    xs = torch.linspace(-1.0, 1.0, w, device=mask.device).view(1, 1, 1, w).expand(b, 1, h, w)
    return torch.cat([coverage, rel_mean, xs, ys], dim=1)


# ----------------------------------------------------------------------------- step parts


class CorrelationLookup(nn.Module):
    """Bilinear (2r+1)^2 window around each render pixel's target position, at every level.

    Bilinear sampling with zero padding is separable: a window sample at (x + dx, y + dy) is
    sum_ij hat(y + dy - i) C[i, j] hat(x + dx - j), hat(t) = max(0, 1 - |t|).  So each level is
    two small batched products, ``Wy @ C @ Wx^T`` with the (2r+1, h) and (2r+1, w) tent weights
    of the window's rows and columns, equal to ``grid_sample(bilinear, zeros, align_corners)``
    to float rounding (test_network).  Why not grid_sample: onnxruntime's CPU GridSample took
    2.0 ms for the four levels at 128², a third of a step; the products take 0.9 ms."""

    def __init__(self, levels: int, radius: int) -> None:
        super().__init__()
        self.levels, self.radius = levels, radius
        self.register_buffer("offsets", torch.arange(-radius, radius + 1, dtype=torch.float32), persistent=False)

    @property
    def out_dim(self) -> int:
        return self.levels * (2 * self.radius + 1) ** 2

    @staticmethod
    def tent_weights(positions: torch.Tensor, taps: int) -> torch.Tensor:
        """(N, K) sample positions along one axis -> (N, K, taps) linear-interpolation weights of
        the taps 0 .. taps-1 (taps outside the map carry no weight: zero padding)."""
        grid = torch.arange(taps, dtype=positions.dtype, device=positions.device)
        return F.relu(1.0 - (positions.unsqueeze(-1) - grid).abs())

    def forward(self, pyramid: list[torch.Tensor], coords: torch.Tensor) -> torch.Tensor:
        """coords (B, 2, h, w) target positions in coarse pixels -> (B, levels*(2r+1)^2, h, w),
        channels ordered (level, dy, dx) with dx fastest."""
        b, _, h, w = coords.shape
        k = 2 * self.radius + 1
        centre = coords.permute(0, 2, 3, 1).reshape(b * h * w, 2, 1)  # (N, xy, 1) level-0 pixels
        out = []
        for level, corr in enumerate(pyramid):  # corr (N, 1, h_l, w_l)
            positions = centre / 2 ** level + self.offsets  # (N, xy, K) in level-l pixels
            wx = self.tent_weights(positions[:, 0], corr.shape[-1])  # (N, K, w_l)
            wy = self.tent_weights(positions[:, 1], corr.shape[-2])  # (N, K, h_l)
            sampled = wy @ corr.squeeze(1) @ wx.transpose(1, 2)  # (N, K dy, K dx)
            out.append(sampled.reshape(b, h, w, k * k))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


class MotionEncoder(nn.Module):
    """RAFT's motion encoder: correlation and flow -> motion features (flow appended)."""

    def __init__(self, corr_dim: int, out_dim: int) -> None:
        super().__init__()
        self.corr1 = nn.Conv2d(corr_dim, 96, 1)
        self.flow1 = nn.Conv2d(2, 64, 7, padding=3)
        self.flow2 = nn.Conv2d(64, 32, 3, padding=1)
        self.fuse = nn.Conv2d(96 + 32, out_dim - 2, 3, padding=1)

    def forward(self, flow: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        c = F.relu(self.corr1(corr))
        f = F.relu(self.flow2(F.relu(self.flow1(flow))))
        return torch.cat([F.relu(self.fuse(torch.cat([c, f], dim=1))), flow], dim=1)


class GMCContext(nn.Module):
    """The context-only half of Global Motion Capture (computed once per request):
    C = normalise(theta(F_c)) as N x G; q = softmax_N(C w_a / sqrt(G)); g = sum_i q_i C_i."""

    def __init__(self, context_dim: int, dim: int) -> None:
        super().__init__()
        self.theta = nn.Conv2d(context_dim, dim, 1)
        self.w_a = nn.Parameter(torch.randn(dim) / math.sqrt(dim))
        self.dim = dim

    def forward(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = F.normalize(self.theta(context), dim=1)  # (B, G, h, w), L2 along channels
        b, g_dim, h, w = c.shape
        c_flat = c.reshape(b, g_dim, h * w)  # (B, G, N)
        q = torch.softmax(torch.einsum("bgn,g->bn", c_flat, self.w_a) / math.sqrt(g_dim), dim=-1)  # (B, N)
        g = torch.einsum("bgn,bn->bg", c_flat, q)  # (B, G)
        return c, g


class GlobalMotionCapture(nn.Module):
    """The per-step half: F_g = alpha * (C + phi'(M ⊙ g)), M = phi(F_m).  Linear in N."""

    def __init__(self, motion_dim: int, dim: int) -> None:
        super().__init__()
        self.phi = nn.Conv2d(motion_dim, dim, 1)
        self.phi_out = nn.Sequential(nn.Conv2d(dim, dim, 1), nn.ReLU(), nn.Conv2d(dim, dim, 1))
        self.alpha = nn.Parameter(torch.tensor(0.5))

    def forward(self, motion: torch.Tensor, c: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        m = self.phi(motion)  # (B, G, h, w)
        return self.alpha * (c + self.phi_out(m * g[:, :, None, None]))


class SepConvGRU(nn.Module):
    """RAFT's separable ConvGRU: a 1x5 then a 5x1 pass."""

    def __init__(self, hidden_dim: int, input_dim: int) -> None:
        super().__init__()
        d = hidden_dim + input_dim
        self.z1, self.r1, self.q1 = (nn.Conv2d(d, hidden_dim, (1, 5), padding=(0, 2)) for _ in range(3))
        self.z2, self.r2, self.q2 = (nn.Conv2d(d, hidden_dim, (5, 1), padding=(2, 0)) for _ in range(3))

    @staticmethod
    def _gru(h, x, conv_z, conv_r, conv_q):
        hx = torch.cat([h, x], dim=1)
        z, r = torch.sigmoid(conv_z(hx)), torch.sigmoid(conv_r(hx))
        q = torch.tanh(conv_q(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = self._gru(h, x, self.z1, self.r1, self.q1)
        return self._gru(h, x, self.z2, self.r2, self.q2)


class FlowHead(nn.Module):
    def __init__(self, hidden_dim: int, dim: int = 96) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(hidden_dim, dim, 3, padding=1)
        self.conv2 = nn.Conv2d(dim, 2, 3, padding=1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(h)))


class PoseHead(nn.Module):
    """SCFlow-like: [hidden, enc(query flow, intermediate flow), geometry] -> 3 strided convs
    -> FC -> (6D rotation, v_x, v_y, log v_z).  The last layer starts at zero and the 6D
    output is added to the identity's, so the first prediction is the identity update."""

    def __init__(self, hidden_dim: int, widths: tuple[int, int, int], feature_size: int,
                 translation_scale: tuple[float, float, float] = (1.0, 1.0, 1.0), rotation_scale: float = 1.0) -> None:
        super().__init__()
        self.flow_enc = nn.Sequential(nn.Conv2d(4, 32, 7, padding=3), nn.ReLU(), nn.Conv2d(32, 32, 3, padding=1), nn.ReLU())
        w1, w2, w3 = widths
        self.convs = nn.Sequential(
            nn.Conv2d(hidden_dim + 32 + 4, w1, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(w1, w2, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(w2, w3, 3, stride=2, padding=1), nn.ReLU(),
        )
        spatial = max(feature_size // 8, 1)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(w3 * spatial * spatial, 256), nn.ReLU())
        self.out = nn.Linear(256, 9)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("identity_6d", torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]), persistent=False)
        self.register_buffer("translation_scale", torch.tensor(translation_scale, dtype=torch.float32), persistent=False)
        self.rotation_scale = float(rotation_scale)

    def forward(self, h: torch.Tensor, flow: torch.Tensor, flow_inter: torch.Tensor, geometry: torch.Tensor):
        x = torch.cat([h, self.flow_enc(torch.cat([flow, flow_inter], dim=1)), geometry], dim=1)
        y = self.out(self.fc(self.convs(x)))
        return y[:, :6] * self.rotation_scale + self.identity_6d, y[:, 6:] * self.translation_scale


class GMFlowStep(nn.Module):
    """One iteration.  Inputs: pyramid levels, hidden, context, (gmc_c, gmc_g), geometry, query
    flow (B, 2, h, w) in coarse pixels.  Outputs: new hidden, intermediate flow (B, 2, h, w),
    rot6d (B, 6), translation update (B, 3)."""

    def __init__(self, cfg: GMFlowConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.lookup = CorrelationLookup(cfg.corr_levels, cfg.corr_radius)
        self.motion_encoder = MotionEncoder(self.lookup.out_dim, cfg.motion_dim)
        self.gmc = GlobalMotionCapture(cfg.motion_dim, cfg.gmc_dim) if cfg.use_gmc else None
        gru_in = cfg.context_dim + cfg.motion_dim + (cfg.gmc_dim if cfg.use_gmc else 0)
        self.gru = SepConvGRU(cfg.hidden_dim, gru_in)
        self.flow_head = FlowHead(cfg.hidden_dim)
        self.pose_head = PoseHead(cfg.hidden_dim, cfg.pose_head_widths, cfg.input_size // 8, cfg.pose_translation_scale,
                                  cfg.pose_rotation_scale)

    def forward(self, pyramid: list[torch.Tensor], hidden, context, geometry, flow, gmc_c=None, gmc_g=None):
        b, _, h, w = flow.shape
        grid = tg.pixel_grid(h, w, flow.device).permute(2, 0, 1)[None]  # (1, 2, h, w)
        with fp32(flow.device):
            corr = self.lookup(pyramid, grid + flow.float())
        motion = self.motion_encoder(flow, corr)
        parts = [context, motion]
        if self.gmc is not None:
            parts.append(self.gmc(motion, gmc_c, gmc_g))
        hidden = self.gru(hidden, torch.cat(parts, dim=1))
        flow_inter = flow + self.flow_head(hidden).float()
        rot6d, trans = self.pose_head(hidden, flow, flow_inter, geometry)
        return hidden, flow_inter, rot6d.float(), trans.float()


# ----------------------------------------------------------------------------- full model


@dataclass
class RefinementOutput:
    poses: list[torch.Tensor] = field(default_factory=list)  # each (B, 4, 4), after step k
    flows_inter: list[torch.Tensor] = field(default_factory=list)  # each (B, 2, h, w)
    query_flows: list[torch.Tensor] = field(default_factory=list)  # input flow of step k


class GMFlow(nn.Module):
    """Encoder + N steps with the pose-to-flow projection between them (training/reference)."""

    def __init__(self, cfg: GMFlowConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = GMFlowEncoder(cfg)
        self.step = GMFlowStep(cfg)

    def forward(self, target, render, render_depth, K_crop, pose_init, num_iterations: int) -> RefinementOutput:
        """target/render (B, 3, S, S) in [0, 255]; render_depth (B, S, S) metres; K_crop (B, 3, 3);
        pose_init (B, 4, 4) object-to-camera.  Poses are detached between iterations.
        Under bf16 autocast the geometry (projection, pose update) still runs in float32."""
        with fp32(render_depth.device):
            geometry_in = tg.source_geometry(render_depth, K_crop, pose_init[:, 2, 3])
            points = tg.backproject_depth(render_depth, K_crop, pose_init)
        enc = self.encoder(target, render, geometry_in)
        pyramid = [enc[f"corr{level}"] for level in range(self.cfg.corr_levels)]
        mask = render_depth > 0
        hidden = enc["hidden"]
        b, _, h, w = hidden.shape
        flow = torch.zeros(b, 2, h, w, device=target.device)
        pose = pose_init
        out = RefinementOutput()
        for _ in range(num_iterations):
            out.query_flows.append(flow)
            hidden, flow_inter, rot6d, trans = self.step(pyramid, hidden, enc["context"], enc["geometry"], flow,
                                                         enc.get("gmc_c"), enc.get("gmc_g"))
            with fp32(target.device):
                pose = tg.apply_pose_update(pose.detach(), rot6d, trans, K_crop)
                out.poses.append(pose)
                out.flows_inter.append(flow_inter)
                if self.cfg.shape_constraint:
                    dense = tg.pose_to_flow(points, mask, K_crop, pose.detach())
                    flow, _ = tg.downsample_flow(dense, mask)
                else:
                    flow = flow_inter.detach()
        return out


def build_model(cfg: GMFlowConfig) -> GMFlow:
    return GMFlow(cfg)
