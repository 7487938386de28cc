"""Train GMFlow on pre-rendered shards (paper recipe, sized for the machine at hand).

    python -m model_export.train --data data/train --val data/synth-v1 --out runs/small --steps 8000

Resumes from ``<out>/last.pt`` when it exists.  Every checkpoint carries the model and
training configs (plain dicts, loadable with ``torch.load(weights_only=True)``).  It trains on
the GPU when there is one (``--device auto``), on the CPU otherwise; on several GPUs run it
under ``torchrun``: each rank trains on its own GPU and its own slice of the batch stream, and
gradients are averaged (DistributedDataParallel).  Shards are read and augmented on the CPU,
then the batch moves to the device.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model_export.data import ShardDataset, augment_target
from model_export.losses import sequence_loss
from model_export.network import VARIANTS, GMFlow, GMFlowConfig, build_model
from service import settings
from service.settings import setting


@dataclass
class TrainConfig:
    data: str = setting("data/train", help="shard folder(s), comma-separated: data/train,data/train-occluded")
    val: str = setting("", help="shard folder for the periodic validation (e.g. data/synth-v1); empty = none")
    out: str = setting("runs/gmflow-small",
                       help="run folder (last.pt, metrics.csv, train_config.json); resumed from its last.pt")
    variant: str = setting("gmflow-small", help="network variant (model_export.network.VARIANTS)",
                           choices=tuple(VARIANTS))
    input_size: int = setting(0, help="crop side in pixels; 0 = the variant's (the shards must be rendered at it)",
                              minimum=0)
    use_gmc: bool = setting(True, help="the Global Motion Capture module (paper ablation: off)")
    shape_constraint: bool = setting(True, help="the pose-to-flow projection between steps (paper ablation: off)")
    steps: int = setting(8000, help="optimiser steps of the whole run (resumes count from last.pt)", minimum=1)
    batch_size: int = setting(8, help="samples per step on each rank", minimum=1)
    iterations: int = setting(4, help="refinement steps N unrolled per sample", minimum=1)
    lr: float = setting(4e-4, help="peak learning rate of the one-cycle schedule", minimum=0.0)
    weight_decay: float = setting(1e-4, help="AdamW weight decay", minimum=0.0)
    betas: tuple[float, float] = setting((0.9, 0.999), help="AdamW betas")
    eps: float = setting(1e-8, help="AdamW epsilon", minimum=0.0)
    pct_warmup: float = setting(0.05, help="share of the steps spent warming the learning rate up",
                                minimum=0.0, maximum=1.0)
    grad_clip: float = setting(10.0, help="gradient norm clip", minimum=0.0)
    gamma: float = setting(0.8, help="weight of step i of N in the sequence loss is gamma^(N-i) (RAFT's decay)",
                           minimum=0.0, maximum=1.0)
    flow_weight: float = setting(0.1, help="weight of the flow loss against the pose loss", minimum=0.0)
    bf16: bool = setting(True, help="autocast the convolutions to bfloat16; geometry and correlation stay fp32")
    device: str = setting("auto", help="auto (a CUDA GPU when there is one, else the CPU), cpu or cuda",
                          choices=("auto", "cpu", "cuda"))
    threads: int = setting(0, help="torch intra-op threads; 0 = torch's default", minimum=0)
    seed: int = setting(0, help="seed of the sample order and the augmentations")
    checkpoint_every_s: float = setting(300.0, help="seconds between last.pt checkpoints", minimum=1.0)
    time_limit_s: float = setting(0.0, help="stop, after saving last.pt, once this run has trained this long; "
                                            "0 = no limit", minimum=0.0)
    val_every: int = setting(1000, help="steps between validations on --val", minimum=1)
    val_samples: int = setting(96, help="validation samples drawn from --val", minimum=1)
    log_every: int = setting(25, help="steps between metrics.csv rows", minimum=1)
    init_from: str = setting("", help="start from this checkpoint's weights (fresh optimiser and schedule) when "
                                      "the run has no last.pt")


def model_config(tc: TrainConfig) -> GMFlowConfig:
    size = {"input_size": tc.input_size} if tc.input_size else {}
    return VARIANTS[tc.variant](use_gmc=tc.use_gmc, shape_constraint=tc.shape_constraint, **size)


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> dict:
    """Checkpoints are plain tensors and dicts: never unpickle arbitrary objects."""
    return torch.load(path, map_location=map_location, weights_only=True)


# The pose head's Linear over the flattened (channels, grid, grid) output of its strided convs.
POSE_HEAD_GRID_WEIGHT = "step.pose_head.fc.1.weight"


def resize_grid_weight(weight: torch.Tensor, channels: int, in_features: int) -> torch.Tensor:
    """A Linear weight (out, channels * s * s) over a flattened (channels, s, s) grid, resampled
    to (out, in_features = channels * t * t).  The grid is resized bilinearly and scaled by
    (s / t)^2, so an input that is the same in every cell gives the same output as before (the
    layer then averages the cells instead of summing them at a new count)."""
    out = weight.shape[0]
    s = round((weight.shape[1] // channels) ** 0.5)
    t = round((in_features // channels) ** 0.5)
    if channels * s * s != weight.shape[1] or channels * t * t != in_features:
        raise ValueError(f"init weights: {POSE_HEAD_GRID_WEIGHT} of shape {tuple(weight.shape)} is not over a "
                         f"square grid of {channels} channels, or {in_features} inputs are not")
    grid = weight.reshape(out, channels, s, s)
    resized = torch.nn.functional.interpolate(grid, size=(t, t), mode="bilinear", align_corners=False)
    return (resized * (s / t) ** 2).reshape(out, in_features).contiguous()


def load_initial_weights(model: torch.nn.Module, source: dict[str, torch.Tensor]) -> dict[str, list[str]]:
    """Start ``model`` from another checkpoint's weights, also across the paper's ablations.

    Same-shaped tensors are copied.  A tensor whose input channels (dim 1) are fewer than the
    source's keeps the source's leading channels: the inputs an ablation removes are appended
    last (the GRU sees cat[hidden, context, motion, global motion], so B0 simply drops the
    trailing global-motion channels).  Source tensors the model lacks (B0: the GMC modules)
    are dropped and model tensors the source lacks keep their fresh initialisation; both are
    reported.  Any other mismatch is an error naming the tensor.
    """
    target = model.state_dict()
    report: dict[str, list[str]] = {"copied": [], "sliced": [], "resized": [], "dropped": [], "fresh": []}
    merged = {}
    for key, tensor in target.items():
        if key not in source:
            report["fresh"].append(key)
            continue
        src = source[key]
        if src.shape == tensor.shape:
            merged[key] = src
            report["copied"].append(key)
        elif (src.ndim == tensor.ndim >= 2 and src.shape[0] == tensor.shape[0] and src.shape[2:] == tensor.shape[2:]
              and src.shape[1] > tensor.shape[1]):
            merged[key] = src[:, :tensor.shape[1]].clone()
            report["sliced"].append(key)
        elif key == POSE_HEAD_GRID_WEIGHT and src.ndim == 2 and src.shape[0] == tensor.shape[0]:
            merged[key] = resize_grid_weight(src, model.cfg.pose_head_widths[2], tensor.shape[1])
            report["resized"].append(key)
        else:
            raise ValueError(f"init weights: {key} has shape {tuple(src.shape)} in the source, "
                             f"{tuple(tensor.shape)} in the model")
    report["dropped"] = [key for key in source if key not in target]
    model.load_state_dict(merged, strict=False)
    return report


def model_from_checkpoint(path: str | Path) -> tuple[GMFlow, dict]:
    ckpt = load_checkpoint(path)
    model = build_model(GMFlowConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


def save_untrained_checkpoint(path: str | Path, variant: str = "gmflow-tiny", seed: int = 0) -> Path:
    """A freshly initialised model in the checkpoint format (export and parity smoke tests)."""
    torch.manual_seed(seed)
    tc = TrainConfig(variant=variant, steps=0)
    model = build_model(model_config(tc))
    path = Path(path)
    torch.save({"model": model.state_dict(), "step": 0, "model_config": model.cfg.to_dict(),
                "train_config": asdict(tc)}, path)
    return path


def make_scheduler(opt: torch.optim.Optimizer, tc: TrainConfig) -> torch.optim.lr_scheduler.OneCycleLR:
    return torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=tc.lr, total_steps=tc.steps + 10, pct_start=tc.pct_warmup,
        anneal_strategy="linear", cycle_momentum=False)


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``--device``: auto = this rank's CUDA GPU when there is one, else the CPU."""
    if name not in ("auto", "cpu", "cuda"):
        raise ValueError(f"--device: expected auto, cpu or cuda, got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is visible to torch here")
    if name == "cpu" or not torch.cuda.is_available():
        return torch.device("cpu")
    return torch.device("cuda", local_rank)


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def out_of_time(mine: bool, distributed: bool, device: torch.device) -> bool:
    """Whether any rank is past the time limit (every rank must stop at the same step)."""
    if not distributed:
        return mine
    flag = torch.tensor([int(mine)], device=device)
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
    return bool(flag.item())


@torch.no_grad()
def validate(model: GMFlow, val: ShardDataset, tc: TrainConfig, device: torch.device) -> dict[str, float]:
    """ADD recall at 0.1 d (model points, no symmetry) at N = 1 and tc.iterations."""
    model.eval()
    n = min(len(val), tc.val_samples)
    hits = {1: 0, tc.iterations: 0}
    init_hits = 0
    for start in range(0, n, 16):
        b = to_device(val.batch(np.arange(start, min(start + 16, n))), device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=tc.bf16):
            out = model(b["target"], b["source"], b["source_depth"], b["K_crop"], b["pose_init"], tc.iterations)
        pts, d = b["points"], b["diameter"]

        def add(pose):
            gt = pts @ b["pose_gt"][:, :3, :3].transpose(1, 2) + b["pose_gt"][:, None, :3, 3]
            pr = pts @ pose[:, :3, :3].transpose(1, 2) + pose[:, None, :3, 3]
            return (pr - gt).norm(dim=-1).mean(-1) < 0.1 * d

        init_hits += int(add(b["pose_init"]).sum())
        for k in hits:
            hits[k] += int(add(out.poses[k - 1]).sum())
    model.train()
    return {"val_add01_init": init_hits / n, **{f"val_add01_n{k}": v / n for k, v in hits.items()}}


def train(tc: TrainConfig) -> Path:
    distributed = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    rank = 0
    device = resolve_device(tc.device, int(os.environ.get("LOCAL_RANK", 0)))
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if distributed:  # torchrun: one process per GPU (or CPU rank with gloo)
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        rank = torch.distributed.get_rank()
    if tc.threads:
        torch.set_num_threads(tc.threads)
    out = Path(tc.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(tc.seed + rank)
    cfg = model_config(tc)
    model = build_model(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, betas=tc.betas, eps=tc.eps, weight_decay=tc.weight_decay)
    sched = make_scheduler(opt, tc)
    step = 0
    last = out / "last.pt"
    if last.exists():
        ckpt = load_checkpoint(last)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        if ckpt.get("train_config", {}).get("steps") == tc.steps:
            sched.load_state_dict(ckpt["scheduler"])
        else:  # resumed with a longer/shorter schedule: replay the new one up to this step
            for _ in range(int(ckpt["step"])):
                sched.step()
        step = int(ckpt["step"])
        print(f"resumed from {last} at step {step}")
    elif tc.init_from:
        report = load_initial_weights(model, load_checkpoint(tc.init_from, map_location=str(device))["model"])
        changed = {kind: len(keys) for kind, keys in report.items() if keys and kind != "copied"}
        print(f"initialised from {tc.init_from} ({len(report['copied'])} tensors copied"
              + "".join(f", {n} {kind}" for kind, n in changed.items()) + ")")
    if distributed:
        ddp_devices = [device.index] if device.type == "cuda" else None
        train_model = torch.nn.parallel.DistributedDataParallel(model, device_ids=ddp_devices)
    else:
        train_model = model
    if rank == 0:
        print(f"training on {device}" + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    data = ShardDataset(tc.data)
    val = ShardDataset(Path(tc.val), max_samples=tc.val_samples) if tc.val else None
    for name, dataset in (("--data", data), ("--val", val)):
        if dataset is not None and dataset.crop_size not in (None, cfg.input_size):
            raise ValueError(f"{name}: the shards hold {dataset.crop_size}-pixel crops but the model takes "
                             f"{cfg.input_size} (render them with --crop-size {cfg.input_size}, or pass --input-size)")
    rng = np.random.default_rng([tc.seed, rank, step])
    gen = torch.Generator().manual_seed(tc.seed * 1000 + step + rank)
    log_path = out / "metrics.csv"
    new_log = not log_path.exists()
    log_file = open(log_path, "a", newline="")
    writer = csv.writer(log_file)
    if new_log:
        writer.writerow(["step", "loss", "pose", "flow_px", "lr", "s_per_step", "samples", "wall_s",
                         "val_add01_init", "val_add01_n1", f"val_add01_n{tc.iterations}"])
    (out / "train_config.json").write_text(json.dumps(asdict(tc), indent=1))

    def save(path: Path) -> None:
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "step": step, "model_config": cfg.to_dict(), "train_config": asdict(tc)}, str(path) + ".tmp")
        os.replace(str(path) + ".tmp", path)

    bar = tqdm(total=tc.steps, initial=step, mininterval=30, disable=rank != 0)
    last_ckpt = time.time()
    t_start = time.time()
    acc = {"loss": 0.0, "pose": 0.0, "flow_px": 0.0}
    t_window = time.time()
    model.train()
    while step < tc.steps:
        if step % 200 == 0:
            data.refresh()
        idx = rng.integers(0, len(data), size=tc.batch_size)
        b = data.batch(idx)
        b["target"] = augment_target(b["target"], gen)  # on the CPU, with the seeded generator
        b = to_device(b, device)
        target = b["target"]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=tc.bf16):
            result = train_model(target, b["source"], b["source_depth"], b["K_crop"], b["pose_init"], tc.iterations)
        loss, parts = sequence_loss(result, b, tc.gamma, tc.flow_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        sched.step()
        step += 1
        for k in acc:
            acc[k] += parts[k]
        bar.update(1)
        if rank == 0 and step % tc.log_every == 0:
            dt = (time.time() - t_window) / tc.log_every
            row = [step] + [round(acc[k] / tc.log_every, 5) for k in ("loss", "pose", "flow_px")]
            row += [f"{sched.get_last_lr()[0]:.3e}", round(dt, 3), len(data), round(time.time() - t_start)]
            vals = ["", "", ""]
            if val is not None and step % tc.val_every == 0:
                v = validate(model, val, tc, device)
                vals = [round(v[k], 4) for k in ("val_add01_init", "val_add01_n1", f"val_add01_n{tc.iterations}")]
                save(out / f"step_{step:06d}.pt")
            writer.writerow(row + vals)
            log_file.flush()
            bar.set_postfix(loss=row[1], pose=row[2], flow=row[3], s_step=row[5], val=vals[2])
            acc = {k: 0.0 for k in acc}
            t_window = time.time()
        if rank == 0 and time.time() - last_ckpt > tc.checkpoint_every_s:
            save(last)
            last_ckpt = time.time()
        if tc.time_limit_s and out_of_time(time.time() - t_start > tc.time_limit_s, distributed, device):
            # a lent machine's time runs out: keep what was trained (resume continues the schedule)
            if rank == 0:
                print(f"stopping at step {step} of {tc.steps}: --time-limit-s {tc.time_limit_s:g} reached")
            break
    if rank == 0:
        save(last)
    log_file.close()
    return last


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Train GMFlow on synthetic (or BOP-converted) shards.")
    settings.add_arguments(parser, TrainConfig)  # a misspelt boolean ("--bf16 flase") is refused, not read as false
    tc = settings.from_arguments(TrainConfig, parser.parse_args(argv))
    try:
        settings.check_bounds(tc)
    except ValueError as exc:
        parser.error(str(exc))
    print(f"training -> {train(tc)}")


if __name__ == "__main__":
    main()
