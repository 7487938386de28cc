"""GMFlow in PyTorch at the tiny size: shapes through every module, the GMC formula, the
identity pose update at initialisation, the ablation flags, one optimisation step, and the
training loop itself (its log, checkpoints, resume, time limit and device choice)."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model_export import network as net
from model_export import torch_geometry as tg
from model_export.data import ShardDataset
from model_export.losses import nearest_symmetric_pose, sequence_loss
from model_export.synth import SynthConfig, write_shard
from model_export.train import (POSE_HEAD_GRID_WEIGHT, TrainConfig, load_checkpoint, load_initial_weights, main,
                                resize_grid_weight, resolve_device, train)

BATCH = 2


@pytest.fixture(scope="module")
def cfg() -> net.GMFlowConfig:
    return net.VARIANTS["gmflow-tiny"]()


@pytest.fixture(scope="module")
def coarse(cfg) -> int:
    return cfg.input_size // 8


def _images(cfg: net.GMFlowConfig, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = cfg.input_size
    return torch.rand(BATCH, 3, s, s, generator=g) * 255, torch.rand(BATCH, 3, s, s, generator=g) * 255


def _scene(cfg: net.GMFlowConfig) -> dict[str, torch.Tensor]:
    """A fronto-parallel square plate at 0.5 m filling the middle of the crop, seen by a
    camera whose crop focal is 200 px: render depth, K_crop, initial pose."""
    s = cfg.input_size
    depth = torch.zeros(BATCH, s, s)
    depth[:, s // 4: 3 * s // 4, s // 4: 3 * s // 4] = 0.5
    K = torch.tensor([[200.0, 0.0, (s - 1) / 2], [0.0, 200.0, (s - 1) / 2], [0.0, 0.0, 1.0]]).expand(BATCH, 3, 3)
    pose = torch.eye(4).repeat(BATCH, 1, 1)
    pose[:, 2, 3] = 0.5
    return {"depth": depth, "K": K.clone(), "pose": pose}


# ----------------------------------------------------------------------------- shapes


def test_encoder_outputs_have_the_documented_shapes(cfg, coarse):
    torch.manual_seed(0)
    encoder = net.GMFlowEncoder(cfg).eval()
    target, render = _images(cfg)
    scene = _scene(cfg)
    geometry = tg.source_geometry(scene["depth"], scene["K"], scene["pose"][:, 2, 3])
    with torch.no_grad():
        feats = encoder.feature_encoder(net.normalize_image(target))
        ctx = encoder.context_encoder(net.normalize_image(render))
        out = encoder(target, render, geometry)
    n = coarse * coarse
    assert feats.shape == (BATCH, cfg.feature_dim, coarse, coarse)
    assert ctx.shape == (BATCH, cfg.hidden_dim + cfg.context_dim, coarse, coarse)
    expected = {f"corr{level}": (BATCH * n, 1, coarse >> level, coarse >> level) for level in range(cfg.corr_levels)}
    expected.update(hidden=(BATCH, cfg.hidden_dim, coarse, coarse), context=(BATCH, cfg.context_dim, coarse, coarse),
                    geometry=(BATCH, 4, coarse, coarse), gmc_c=(BATCH, cfg.gmc_dim, coarse, coarse),
                    gmc_g=(BATCH, cfg.gmc_dim))
    assert {k: tuple(v.shape) for k, v in out.items()} == expected
    assert out["hidden"].abs().max() <= 1.0 and out["context"].min() >= 0.0  # tanh / ReLU halves


def test_correlation_pyramid_is_the_scaled_dot_product_then_average_pooled(cfg):
    g = torch.Generator().manual_seed(1)
    d, h, w = 8, 4, 4
    f_render, f_target = torch.randn(BATCH, d, h, w, generator=g), torch.randn(BATCH, d, h, w, generator=g)
    pyramid = net.correlation_pyramid(f_render, f_target, levels=2)
    assert [tuple(p.shape) for p in pyramid] == [(BATCH * h * w, 1, h, w), (BATCH * h * w, 1, h // 2, w // 2)]
    b, (yr, xr), (yt, xt) = 1, (2, 1), (3, 0)  # one render pixel against one target pixel
    direct = float((f_render[b, :, yr, xr] * f_target[b, :, yt, xt]).sum()) / math.sqrt(d)
    row = b * h * w + yr * w + xr  # row-major render pixel index within its batch element
    assert pyramid[0][row, 0, yt, xt].item() == pytest.approx(direct, rel=1e-5)
    pooled = pyramid[0][row, 0, 2:4, 0:2].mean()
    assert pyramid[1][row, 0, 1, 0].item() == pytest.approx(pooled.item(), rel=1e-5)


def test_lookup_window_is_centred_on_the_query_and_ordered_x_fastest(cfg, coarse):
    g = torch.Generator().manual_seed(2)
    f_render = torch.randn(BATCH, cfg.feature_dim, coarse, coarse, generator=g)
    f_target = torch.randn(BATCH, cfg.feature_dim, coarse, coarse, generator=g)
    pyramid = net.correlation_pyramid(f_render, f_target, cfg.corr_levels)
    lookup = net.CorrelationLookup(cfg.corr_levels, cfg.corr_radius)
    coords = tg.pixel_grid(coarse, coarse).permute(2, 0, 1)[None].expand(BATCH, 2, coarse, coarse)
    out = lookup(pyramid, coords)
    r = cfg.corr_radius
    side = 2 * r + 1
    assert out.shape == (BATCH, cfg.corr_levels * side * side, coarse, coarse) and lookup.out_dim == out.shape[1]
    b, y, x = 1, 3, 2
    row = b * coarse * coarse + y * coarse + x
    centre, right, below = r * side + r, r * side + r + 1, (r + 1) * side + r
    assert out[b, centre, y, x].item() == pytest.approx(pyramid[0][row, 0, y, x].item(), rel=1e-5)
    assert out[b, right, y, x].item() == pytest.approx(pyramid[0][row, 0, y, x + 1].item(), rel=1e-5)
    assert out[b, below, y, x].item() == pytest.approx(pyramid[0][row, 0, y + 1, x].item(), rel=1e-5)


def test_motion_encoder_gru_and_flow_head_shapes(cfg, coarse):
    torch.manual_seed(3)
    corr_dim = cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2
    flow = torch.randn(BATCH, 2, coarse, coarse)
    motion = net.MotionEncoder(corr_dim, cfg.motion_dim)(flow, torch.randn(BATCH, corr_dim, coarse, coarse))
    assert motion.shape == (BATCH, cfg.motion_dim, coarse, coarse)
    assert torch.equal(motion[:, -2:], flow)  # the flow itself rides along (RAFT)
    gru_in = cfg.context_dim + cfg.motion_dim + cfg.gmc_dim
    h0 = torch.tanh(torch.randn(BATCH, cfg.hidden_dim, coarse, coarse))
    h1 = net.SepConvGRU(cfg.hidden_dim, gru_in)(h0, torch.randn(BATCH, gru_in, coarse, coarse))
    assert h1.shape == h0.shape
    assert h1.abs().max() <= 1.0  # convex mix of tanh-range states stays in [-1, 1]
    assert net.FlowHead(cfg.hidden_dim)(h1).shape == (BATCH, 2, coarse, coarse)


def test_pose_head_shapes_and_identity_at_initialisation(cfg, coarse):
    torch.manual_seed(4)
    head = net.PoseHead(cfg.hidden_dim, cfg.pose_head_widths, coarse)
    rot6d, trans = head(torch.randn(BATCH, cfg.hidden_dim, coarse, coarse), torch.randn(BATCH, 2, coarse, coarse),
                        torch.randn(BATCH, 2, coarse, coarse), torch.randn(BATCH, 4, coarse, coarse))
    assert rot6d.shape == (BATCH, 6) and trans.shape == (BATCH, 3)
    assert torch.equal(rot6d, torch.tensor([[1.0, 0, 0, 0, 1, 0]] * BATCH))
    assert torch.equal(trans, torch.zeros(BATCH, 3))


def test_step_outputs_shapes(cfg, coarse):
    torch.manual_seed(5)
    model = net.build_model(cfg).eval()
    target, render = _images(cfg)
    scene = _scene(cfg)
    with torch.no_grad():
        enc = model.encoder(target, render, tg.source_geometry(scene["depth"], scene["K"], scene["pose"][:, 2, 3]))
        pyramid = [enc[f"corr{level}"] for level in range(cfg.corr_levels)]
        hidden, flow_inter, rot6d, trans = model.step(pyramid, enc["hidden"], enc["context"], enc["geometry"],
                                                      torch.zeros(BATCH, 2, coarse, coarse), enc["gmc_c"], enc["gmc_g"])
    assert hidden.shape == enc["hidden"].shape
    assert flow_inter.shape == (BATCH, 2, coarse, coarse)
    assert rot6d.shape == (BATCH, 6) and trans.shape == (BATCH, 3)


# ----------------------------------------------------------------------------- GMC


def _conv1x1(conv: torch.nn.Conv2d, x: np.ndarray) -> np.ndarray:
    """A 1x1 convolution on (N, C_in) rows -> (N, C_out)."""
    w = conv.weight.detach().double().numpy()[:, :, 0, 0]
    return x @ w.T + conv.bias.detach().double().numpy()


def test_gmc_matches_a_direct_computation_of_the_formula(cfg, coarse):
    """q = softmax(C w_a / sqrt(D)); g = sum_i q_i C_i; F_g = alpha (C + phi'(M * g)), with
    C = normalise(theta(F_c)) and M = phi(F_m), computed here per cell in float64 numpy."""
    torch.manual_seed(6)
    context_module = net.GMCContext(cfg.context_dim, cfg.gmc_dim)
    motion_module = net.GlobalMotionCapture(cfg.motion_dim, cfg.gmc_dim)
    with torch.no_grad():
        motion_module.alpha.fill_(0.7)  # not the initial value, so alpha's role is tested
    f_c = torch.randn(BATCH, cfg.context_dim, coarse, coarse)
    f_m = torch.randn(BATCH, cfg.motion_dim, coarse, coarse)
    with torch.no_grad():
        c, g = context_module(f_c)
        f_g = motion_module(f_m, c, g)
    d, n = cfg.gmc_dim, coarse * coarse
    w_a = context_module.w_a.detach().double().numpy()
    for b in range(BATCH):
        rows_c = f_c[b].double().numpy().reshape(cfg.context_dim, n).T  # (N, C_ctx), cell i = row i
        big_c = _conv1x1(context_module.theta, rows_c)
        big_c /= np.linalg.norm(big_c, axis=1, keepdims=True)
        logits = big_c @ w_a / math.sqrt(d)
        q = np.exp(logits - logits.max())
        q /= q.sum()
        g_direct = sum(q[i] * big_c[i] for i in range(n))
        big_m = _conv1x1(motion_module.phi, f_m[b].double().numpy().reshape(cfg.motion_dim, n).T)
        inner = np.maximum(_conv1x1(motion_module.phi_out[0], big_m * g_direct), 0.0)
        f_g_direct = 0.7 * (big_c + _conv1x1(motion_module.phi_out[2], inner))
        np.testing.assert_allclose(c[b].numpy().reshape(d, n).T, big_c, atol=1e-5)
        np.testing.assert_allclose(g[b].numpy(), g_direct, atol=1e-5)
        np.testing.assert_allclose(f_g[b].numpy().reshape(d, n).T, f_g_direct, atol=1e-4)
    assert motion_module.alpha.requires_grad  # alpha is learnt


# ----------------------------------------------------------------------------- pose update


def test_identity_update_leaves_the_pose_unchanged():
    g = torch.Generator().manual_seed(7)
    rot = tg.rotation_from_6d(torch.randn(BATCH, 6, generator=g))
    pose = torch.eye(4).repeat(BATCH, 1, 1)
    pose[:, :3, :3] = rot
    pose[:, :3, 3] = torch.tensor([[0.05, -0.02, 0.6], [-0.1, 0.03, 0.9]])
    K = torch.tensor([[300.0, 0, 64], [0, 310.0, 64], [0, 0, 1]]).expand(BATCH, 3, 3)
    identity6d = torch.tensor([[1.0, 0, 0, 0, 1, 0]] * BATCH)
    updated = tg.apply_pose_update(pose, identity6d, torch.zeros(BATCH, 3), K)
    torch.testing.assert_close(updated, pose, atol=1e-6, rtol=0)


def test_untrained_model_returns_the_initial_pose_and_zero_query_flow(cfg):
    torch.manual_seed(8)
    model = net.build_model(cfg).eval()
    target, render = _images(cfg)
    scene = _scene(cfg)
    with torch.no_grad():
        out = model(target, render, scene["depth"], scene["K"], scene["pose"], num_iterations=2)
    assert len(out.poses) == len(out.flows_inter) == len(out.query_flows) == 2
    coarse = cfg.input_size // 8
    for pose, flow_inter in zip(out.poses, out.flows_inter):
        assert pose.shape == (BATCH, 4, 4) and flow_inter.shape == (BATCH, 2, coarse, coarse)
        torch.testing.assert_close(pose, scene["pose"], atol=1e-6, rtol=0)
    for query in out.query_flows:  # the pose-induced flow of an unchanged pose is zero (to fp32 round-off)
        assert query.abs().max() < 1e-4


# ----------------------------------------------------------------------------- ablations


def _nudge_pose_head(model: net.GMFlow) -> None:
    """Make the pose head predict a small non-identity update (a shift of 2 crop px in x)."""
    with torch.no_grad():
        model.step.pose_head.out.bias[6] = 2.0


def test_shape_constraint_queries_the_flow_of_the_updated_pose(cfg):
    torch.manual_seed(9)
    model = net.build_model(cfg).eval()
    _nudge_pose_head(model)
    target, render = _images(cfg)
    scene = _scene(cfg)
    with torch.no_grad():
        out = model(target, render, scene["depth"], scene["K"], scene["pose"], num_iterations=2)
    points = tg.backproject_depth(scene["depth"], scene["K"], scene["pose"])
    mask = scene["depth"] > 0
    expected, _ = tg.downsample_flow(tg.pose_to_flow(points, mask, scene["K"], out.poses[0]), mask)
    torch.testing.assert_close(out.query_flows[1], expected)
    assert out.query_flows[1][:, 0].max() > 0.2  # 2 px at 1/8 resolution: the update moved it
    assert not torch.allclose(out.query_flows[1], out.flows_inter[0])


@pytest.mark.parametrize("overrides", [dict(use_gmc=False), dict(shape_constraint=False),
                                       dict(use_gmc=False, shape_constraint=False)])
def test_ablations_build_and_run(overrides):
    cfg = net.gmflow_tiny(**overrides)
    torch.manual_seed(10)
    model = net.build_model(cfg).eval()
    _nudge_pose_head(model)
    target, render = _images(cfg)
    scene = _scene(cfg)
    with torch.no_grad():
        out = model(target, render, scene["depth"], scene["K"], scene["pose"], num_iterations=2)
        geometry = tg.source_geometry(scene["depth"], scene["K"], scene["pose"][:, 2, 3])
        enc = model.encoder(target, render, geometry)
    assert len(out.poses) == 2 and all(torch.isfinite(p).all() for p in out.poses)
    if not cfg.use_gmc:
        assert model.step.gmc is None and "gmc_c" not in enc and "gmc_g" not in enc
        assert model.step.gru.z1.in_channels == cfg.hidden_dim + cfg.context_dim + cfg.motion_dim
    if not cfg.shape_constraint:  # C0: the next lookup uses the intermediate flow itself
        torch.testing.assert_close(out.query_flows[1], out.flows_inter[0], atol=0, rtol=0)


def test_b0_started_from_full_weights_is_the_full_model_with_its_global_motion_cut(cfg):
    """The B0 fine-tune starts from the full model's weights: the GRU keeps its hidden, context
    and motion input channels and loses the global-motion ones.  Zeroing exactly those channels
    in the full model must give B0's output, so the slice is the right one."""
    torch.manual_seed(11)
    full = net.build_model(cfg).eval()
    _nudge_pose_head(full)
    b0 = net.build_model(net.gmflow_tiny(use_gmc=False)).eval()
    report = load_initial_weights(b0, full.state_dict())
    assert not report["fresh"]
    assert sorted(report["sliced"]) == sorted(f"step.gru.{g}{k}.weight" for g in "zrq" for k in "12")
    assert report["dropped"] and all(".gmc" in key for key in report["dropped"])
    kept = cfg.hidden_dim + cfg.context_dim + cfg.motion_dim
    with torch.no_grad():
        for conv in (full.step.gru.z1, full.step.gru.r1, full.step.gru.q1,
                     full.step.gru.z2, full.step.gru.r2, full.step.gru.q2):
            conv.weight[:, kept:] = 0.0
    target, render = _images(cfg)
    scene = _scene(cfg)
    with torch.no_grad():
        a = full(target, render, scene["depth"], scene["K"], scene["pose"], num_iterations=2)
        b = b0(target, render, scene["depth"], scene["K"], scene["pose"], num_iterations=2)
    for pose_a, pose_b in zip(a.poses, b.poses):
        torch.testing.assert_close(pose_a, pose_b)
    torch.testing.assert_close(a.flows_inter[-1], b.flows_inter[-1])


def test_initial_weights_of_another_size_are_refused_by_name(cfg):
    small = net.build_model(net.gmflow_small())
    with pytest.raises(ValueError, match=r"init weights: encoder\."):
        load_initial_weights(net.build_model(cfg), small.state_dict())


def test_weights_from_a_smaller_crop_resample_only_the_pose_head_grid(cfg):
    """Fine-tuning at a larger crop: every tensor is copied except the pose head's first FC,
    whose (channels, cells, cells) input grows with the crop; resampled, it answers an input
    that is the same in every cell exactly as before."""
    torch.manual_seed(13)
    small = net.build_model(cfg)
    large = net.build_model(net.gmflow_tiny(input_size=2 * cfg.input_size))
    report = load_initial_weights(large, small.state_dict())
    assert report["resized"] == [POSE_HEAD_GRID_WEIGHT]
    assert not report["fresh"] and not report["dropped"] and not report["sliced"]
    large_state, small_state = large.state_dict(), small.state_dict()
    for key in report["copied"]:
        torch.testing.assert_close(large_state[key], small_state[key], atol=0, rtol=0)
    channels = cfg.pose_head_widths[2]
    cells_small = round((small.step.pose_head.fc[1].in_features // channels) ** 0.5)
    cells_large = round((large.step.pose_head.fc[1].in_features // channels) ** 0.5)
    assert cells_large > cells_small
    per_channel = torch.randn(1, channels, 1, 1)
    with torch.no_grad():
        a = small.step.pose_head.fc(per_channel.expand(1, channels, cells_small, cells_small))
        b = large.step.pose_head.fc(per_channel.expand(1, channels, cells_large, cells_large))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_resized_grid_weight_keeps_the_response_to_a_uniform_grid_from_two_to_three_cells():
    torch.manual_seed(14)
    channels = 5
    weight = torch.randn(7, channels * 2 * 2)
    resized = resize_grid_weight(weight, channels, channels * 3 * 3)
    assert resized.shape == (7, channels * 9)
    per_channel = torch.randn(channels)
    uniform = lambda cells: per_channel[:, None, None].expand(channels, cells, cells).reshape(-1)
    torch.testing.assert_close(resized @ uniform(3), weight @ uniform(2), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="square grid"):
        resize_grid_weight(weight, channels, channels * 7)


# ----------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def tiny_batch(tmp_path_factory, cfg) -> dict[str, torch.Tensor]:
    """Two rendered synthetic samples at the tiny input size, through the trainer's data path
    (a shard written by ``write_shard`` and read back by ``ShardDataset``)."""
    out = tmp_path_factory.mktemp("shard")
    synth_cfg = SynthConfig(crop_size=cfg.input_size, num_shapes=2)
    write_shard((synth_cfg, 123, 0, 2, str(out), False))
    return ShardDataset(out).batch(np.arange(2))


def test_one_optimisation_step_reduces_the_loss(cfg, tiny_batch):
    torch.manual_seed(11)
    model = net.build_model(cfg)
    tc = TrainConfig()
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, betas=tc.betas, eps=tc.eps, weight_decay=tc.weight_decay)
    b = tiny_batch

    def loss() -> torch.Tensor:
        out = model(b["target"], b["source"], b["source_depth"], b["K_crop"], b["pose_init"], num_iterations=2)
        return sequence_loss(out, b, tc.gamma, tc.flow_weight)[0]

    before = loss()
    assert torch.isfinite(before) and before > 0
    opt.zero_grad()
    before.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
    grads = [p.grad for p in model.step.pose_head.out.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)  # the loss reaches the pose head
    opt.step()
    with torch.no_grad():
        after = loss()
    assert after < before, (float(before), float(after))


def test_gmc_global_vector_is_a_convex_combination_of_unit_rows(cfg, coarse):
    """g is a convex combination of the C rows: it lies in their per-channel range."""
    torch.manual_seed(12)
    module = net.GMCContext(cfg.context_dim, cfg.gmc_dim)
    with torch.no_grad():
        c, g = module(torch.randn(BATCH, cfg.context_dim, coarse, coarse))
    flat = c.reshape(BATCH, cfg.gmc_dim, -1)
    assert (g <= flat.max(dim=-1).values + 1e-6).all() and (g >= flat.min(dim=-1).values - 1e-6).all()
    assert torch.allclose(F.normalize(c, dim=1), c, atol=1e-6)  # C rows are unit vectors


def test_training_refuses_shards_rendered_at_another_crop_size(cfg, tmp_path):
    shards = tmp_path / "shards"
    shards.mkdir()
    write_shard((SynthConfig(crop_size=cfg.input_size, num_shapes=2), 5, 0, 1, str(shards), False))
    wrong = TrainConfig(data=str(shards), out=str(tmp_path / "run"), variant="gmflow-tiny", steps=1,
                        input_size=2 * cfg.input_size)
    with pytest.raises(ValueError, match=rf"--data: the shards hold {cfg.input_size}-pixel crops"):
        train(wrong)


def test_sequence_loss_trains_towards_the_symmetric_copy_nearest_the_initial_pose(cfg, tiny_batch):
    """With a ``symmetries`` key (BOP shards) the loss targets ``nearest_symmetric_pose``: identity
    padding changes nothing, and an object whose flipped copy lies nearest the initial pose is
    scored against that copy (pose and flow terms alike)."""
    torch.manual_seed(3)
    model = net.build_model(cfg)
    b = dict(tiny_batch)
    with torch.no_grad():
        out = model(b["target"], b["source"], b["source_depth"], b["K_crop"], b["pose_init"], num_iterations=2)
    plain = sequence_loss(out, b)[0]
    n = len(b["diameter"])
    padded = torch.eye(4).expand(n, 8, 4, 4).clone()
    torch.testing.assert_close(sequence_loss(out, {**b, "symmetries": padded})[0], plain)

    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))
    flipped_truth = b["pose_gt"] @ torch.linalg.inv(flip)  # the truth seen as the copy of pose_gt @ flip^-1
    symmetries = padded.clone()
    symmetries[:, 1] = flip
    with_symmetry = {**b, "pose_gt": flipped_truth, "symmetries": symmetries}
    chosen = nearest_symmetric_pose(b["pose_init"], flipped_truth, b["points"], symmetries)
    torch.testing.assert_close(chosen, b["pose_gt"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(sequence_loss(out, with_symmetry)[0], plain, atol=1e-4, rtol=1e-4)
    assert sequence_loss(out, {**b, "pose_gt": flipped_truth})[0] > plain + 1.0  # without it: a far target


def test_training_cli_refuses_a_misspelt_boolean(capsys):
    with pytest.raises(SystemExit):
        main(["--bf16", "flase", "--steps", "0"])
    assert "--bf16: not a boolean: 'flase'" in capsys.readouterr().err


def test_training_runs_checkpoints_and_resumes_on_the_cpu(cfg, tmp_path, capsys):
    """A few steps of the real loop on a tiny shard: the metrics log gets a row every
    ``log_every`` steps (validation every ``val_every``, with its checkpoint), ``last.pt``
    holds the step, and a second run with more steps resumes from it instead of restarting."""
    shards = tmp_path / "shards"
    shards.mkdir()
    write_shard((SynthConfig(crop_size=cfg.input_size, num_shapes=2), 5, 0, 4, str(shards), False))
    tc = TrainConfig(data=str(shards), val=str(shards), out=str(tmp_path / "run"), variant="gmflow-tiny", steps=4,
                     batch_size=2, iterations=2, log_every=2, val_every=2, val_samples=2, bf16=False, threads=1)
    last = train(tc)
    assert "training on cpu" in capsys.readouterr().out  # no GPU here: --device auto falls back to the CPU
    assert load_checkpoint(last)["step"] == 4 and (last.parent / "step_000002.pt").is_file()
    train(replace(tc, steps=6))
    assert "resumed from" in capsys.readouterr().out
    ckpt = load_checkpoint(last)
    assert ckpt["step"] == 6 and ckpt["train_config"]["steps"] == 6
    with open(last.parent / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [2, 4, 6]
    assert all(np.isfinite(float(r["loss"])) and r["val_add01_n2"] != "" for r in rows)
    # a time limit (a rented GPU's time budget) stops the run early with last.pt saved at that step
    train(replace(tc, steps=1000, time_limit_s=1e-9))
    assert "stopping at step 7 of 1000" in capsys.readouterr().out and load_checkpoint(last)["step"] == 7


def test_training_device_is_checked_by_name():
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ValueError, match="--device cuda: no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="--device: expected auto, cpu or cuda"):
        resolve_device("tpu")


def test_separable_lookup_equals_grid_sample(cfg, coarse):
    """The lookup's tent-weight products against grid_sample's bilinear, zero-padded sampling
    (the formulation it replaced), including windows that reach past the map's edges."""
    import torch.nn.functional as F  # noqa: PLC0415

    g = torch.Generator().manual_seed(5)
    pyramid = net.correlation_pyramid(torch.randn(BATCH, cfg.feature_dim, coarse, coarse, generator=g),
                                      torch.randn(BATCH, cfg.feature_dim, coarse, coarse, generator=g),
                                      cfg.corr_levels)
    coords = torch.rand(BATCH, 2, coarse, coarse, generator=g) * (coarse + 6) - 3  # some centres outside the map
    lookup = net.CorrelationLookup(cfg.corr_levels, cfg.corr_radius)
    out = lookup(pyramid, coords)
    r, k = cfg.corr_radius, 2 * cfg.corr_radius + 1
    offsets = torch.arange(-r, r + 1, dtype=torch.float32)
    dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
    centre = coords.permute(0, 2, 3, 1).reshape(-1, 1, 1, 2)
    for level, corr in enumerate(pyramid):
        h, w = corr.shape[-2:]
        positions = centre / 2 ** level + torch.stack([dx, dy], dim=-1)  # (N, K, K, xy) level pixels
        grid = positions / torch.tensor([max(w - 1, 1), max(h - 1, 1)]) * 2 - 1
        want = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        got = out[:, level * k * k:(level + 1) * k * k].permute(0, 2, 3, 1).reshape(-1, 1, k, k)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
