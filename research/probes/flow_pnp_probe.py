"""Probe for ``service.readout``: does a PnP fit to the network's own intermediate flow place
the object better than the pose head, and should the fit drive the loop?

Prints ADD-0.1d recall by visibility bin after each step for the head's pose, the fit
(``service.readout.flow_pnp_pose``), the head's pose at the fit's depth, the fit where its
inlier share reaches a threshold (else the head's), and, with ``--loop``, the same with the
fit fed back as the pose that induces the next step's query flow:

``.venv/bin/python -m research.probes.flow_pnp_probe --model models/gmflow-small-256 --data data/synth-v1-256 --loop``
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from model_export.evaluation.probes import probe_parser
from model_export.evaluation.refiners import OnnxGMFlow
from model_export.evaluation.report import visibility_masks
from model_export.evaluation.shards import load_benchmark
from service import geometry as geo
from service import metrics
from service.readout import flow_pnp_pose


def with_depth_of(pose: np.ndarray, depth_source: np.ndarray) -> np.ndarray:
    """``pose`` slid along its own viewing ray to ``depth_source``'s depth."""
    out = pose.copy()
    out[:3, 3] = pose[:3, 3] * (depth_source[2, 3] / pose[2, 3])
    return out


def run_loop(model, prepared, iterations: int, fit_drives_loop: bool) -> list[list[tuple]]:
    """The service's loop; per step and object (head's pose, fit, fit's inlier share).
    ``fit_drives_loop``: the fit (when it succeeded) replaces the head's pose as the pose that
    induces the next step's query flow."""
    to_nchw = lambda key: np.stack([getattr(p, key) for p in prepared]).transpose(0, 3, 1, 2).astype(np.float32)
    state = model.encode(to_nchw("target_crop"), to_nchw("render_rgb"),
                         np.stack([p.render_geometry for p in prepared]).astype(np.float32))
    cells = model.spec.input_size // model.spec.flow_stride
    flow = np.zeros((len(prepared), 2, cells, cells), dtype=np.float32)
    poses = [p.target.initial_pose.copy() for p in prepared]
    trace = []
    for _ in range(iterations):
        out = model.run_step(state, flow)
        state["hidden"] = out["hidden_out"]
        step = []
        for i, p in enumerate(prepared):
            head = geo.apply_pose_update(poses[i], out["rot6d"][i], out["trans_update"][i], p.K_crop)
            fit, share = flow_pnp_pose(p.projector, out["flow_inter"][i], p.K_crop, head, model.spec.input_size)
            step.append((head, fit, share))
            poses[i] = fit if (fit_drives_loop and share > 0) else head
            flow[i] = p.projector.coarse_flow(poses[i]).transpose(2, 0, 1)
        trace.append(step)
    return trace


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--min-inliers", default="0.7,0.8,0.9", help="inlier shares for the 'select' variants")
    parser.add_argument("--loop", action="store_true", help="also run the loop with the fit fed back")
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args(argv)

    data = load_benchmark(args.data, args.limit)
    runner = OnnxGMFlow(args.model, args.threads, pose_readout="head")
    n = len(data["diameter"])
    shares = [float(t) for t in args.min_inliers.split(",")]
    variants = ["head", "fit", "head at fit depth"] + [f"fit if inliers>={t}" for t in shares]
    if args.loop:
        variants += ["fit drives loop"]
    add = {v: np.zeros((n, args.iterations)) for v in variants}
    inlier_share = np.zeros((n, args.iterations))
    for start in tqdm(range(0, n, args.batch_size)):
        idx = np.arange(start, min(start + args.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        prepared = runner.prepared(batch)
        plain = run_loop(runner.model, prepared, args.iterations, fit_drives_loop=False)
        looped = run_loop(runner.model, prepared, args.iterations, fit_drives_loop=True) if args.loop else None
        for k in range(args.iterations):
            for j, i in enumerate(idx):
                gt, pts = batch["pose_gt"][j].astype(np.float64), batch["points"][j].astype(np.float64)
                score = lambda pose: metrics.add_or_adds(pose, gt, pts, False)
                head, fit, share = plain[k][j]
                inlier_share[i, k] = share
                row = {"head": score(head), "fit": score(fit), "head at fit depth": score(with_depth_of(head, fit))}
                row |= {f"fit if inliers>={t}": row["fit"] if share >= t else row["head"] for t in shares}
                if looped is not None:
                    row["fit drives loop"] = score(looped[k][j][1])
                for v in variants:
                    add[v][i, k] = row[v]
    masks = visibility_masks(data["visib_fract"]).items()
    correct = {v: add[v] < 0.1 * data["diameter"][:, None] for v in variants}
    for k in range(args.iterations):
        for v in variants:
            cols = [f"{name} {100 * correct[v][sel, k].mean():5.1f}" for name, sel in masks]
            print(f"N={k + 1} {v:22s} " + "  ".join(cols))
    for name, sel in masks:
        print(f"median inlier share at N={args.iterations}, {name}: {np.median(inlier_share[sel, -1]):.2f}")


if __name__ == "__main__":
    main()
