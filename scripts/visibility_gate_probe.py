"""Probe for the ``flow_pnp_visible`` readout (``service.readout``): fit the pose to the cells that
the image confirms, instead of every rendered cell.

Runs the service's loop (the head's pose drives it) for N steps and scores, after the last
step, ADD(-S)-0.1d recall by visibility bin for: the head's pose; the flow-PnP fit to every
cell; the fit to the cells whose render-target correlation exceeds each ``--ncc`` threshold
(fewer than ``--min-cells`` confirmed: every cell); and, where the shards hold the scene depth,
the *oracle* fit to the cells truly visible at the ground-truth pose (the gate's ceiling).
Thresholds are chosen on shards the model never trained on, then confirmed on synth-v1:

``.venv/bin/python scripts/visibility_gate_probe.py --model models/gmflow-small-256 --data data/train-occluded-256b --limit 400``
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from model_export.evaluate import VISIBILITY_BINS, OnnxGMFlow, ShardArrays, has_scene_depth, load_benchmark
from model_export.synth import SCENE_DEPTH_KEY, decode_scene_depth
from service import geometry as geo
from service import metrics
from service.readout import cell_render_target_ncc, flow_pnp_pose

# a cell's mean point is visible where the scene's depth at its image pixel is its own depth
ORACLE_DEPTH_TOLERANCE_M = 0.01


def truly_visible(points_obj: np.ndarray, pose_gt: np.ndarray, K: np.ndarray, scene_depth_m: np.ndarray) -> np.ndarray:
    """(C,) bool: the cell mean points (object frame) that the camera sees at the true pose."""
    cam = points_obj @ pose_gt[:3, :3].T + pose_gt[:3, 3]  # (C, 3) camera frame
    uvw = cam @ K.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    h, w = scene_depth_m.shape
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    ui, vi = np.clip(np.round(u).astype(int), 0, w - 1), np.clip(np.round(v).astype(int), 0, h - 1)
    return inside & (np.abs(scene_depth_m[vi, ui] - cam[:, 2]) < ORACLE_DEPTH_TOLERANCE_M)


def last_step(model, prepared, iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
    """The service's loop with the head's pose driving it: (head poses, last f_inter)."""
    to_nchw = lambda key: np.stack([getattr(p, key) for p in prepared]).transpose(0, 3, 1, 2).astype(np.float32)
    state = model.encode(to_nchw("target_crop"), to_nchw("render_rgb"),
                         np.stack([p.render_geometry for p in prepared]).astype(np.float32))
    cells = model.spec.input_size // model.spec.flow_stride
    flow = np.zeros((len(prepared), 2, cells, cells), dtype=np.float32)
    poses = [p.target.initial_pose.copy() for p in prepared]
    for _ in range(iterations):
        out = model.run_step(state, flow)
        state["hidden"] = out["hidden_out"]
        for i, p in enumerate(prepared):
            poses[i] = geo.apply_pose_update(poses[i], out["rot6d"][i], out["trans_update"][i], p.K_crop)
            flow[i] = p.projector.coarse_flow(poses[i]).transpose(2, 0, 1)
    return poses, out["flow_inter"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--limit", type=int, default=0)
    parser.add_argument("--ncc", default="0.3,0.4,0.5,0.6,0.7", help="correlation thresholds to try")
    parser.add_argument("--min-cells", default="6,12,24", help="fewest confirmed cells for a gated fit")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args(argv)

    data = load_benchmark(args.data, args.limit)
    scene_depth = None
    if has_scene_depth(data):
        scene_depth = ShardArrays("the oracle", SCENE_DEPTH_KEY)
        scene_depth.attach(data)
    runner = OnnxGMFlow(args.model, args.threads, pose_readout="head")
    size = runner.model.spec.input_size
    thresholds = [float(t) for t in args.ncc.split(",")]
    min_cells = [int(m) for m in args.min_cells.split(",")]
    gated = [(t, m) for t in thresholds for m in min_cells]
    variants = ["head", "fit, every cell"] + [f"fit, ncc > {t}, >= {m} cells" for t, m in gated]
    variants += ["fit, truly visible cells (oracle)"] if scene_depth is not None else []
    n = len(data["diameter"])
    correct = {v: np.zeros(n, dtype=bool) for v in variants}
    confirmed_share = np.zeros(n)
    for start in tqdm(range(0, n, args.batch_size)):
        idx = np.arange(start, min(start + args.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        prepared = runner.prepared(batch)
        heads, flow_inter = last_step(runner.model, prepared, args.iterations)
        for j, i in enumerate(idx):
            p, head, flow = prepared[j], heads[j], flow_inter[j]
            gt, pts = batch["pose_gt"][j].astype(np.float64), batch["points"][j].astype(np.float64)
            fit = lambda cells=None: flow_pnp_pose(p.projector, flow, p.K_crop, head, size, cells)[0]
            poses = {"head": head, "fit, every cell": fit()}
            ncc = cell_render_target_ncc(p.projector, flow, p.render_rgb, p.target_crop)
            confirmed_share[i] = (ncc > 0.5).mean()
            for t, m in gated:
                seen = ncc > t
                poses[f"fit, ncc > {t}, >= {m} cells"] = fit(seen) if seen.sum() >= m else poses["fit, every cell"]
            if scene_depth is not None:
                cell_points, _ = p.projector.cell_correspondences(flow)
                visible = truly_visible(cell_points, gt, batch["K"][j].astype(np.float64),
                                        decode_scene_depth(scene_depth[i]))
                poses["fit, truly visible cells (oracle)"] = fit(visible)
            for v in variants:
                correct[v][i] = metrics.add_or_adds(poses[v], gt, pts, False) < 0.1 * batch["diameter"][j]
    bins = [("all", 0.0, 1.01)] + list(VISIBILITY_BINS)
    masks = [(name, (data["visib_fract"] >= lo) & (data["visib_fract"] < hi)) for name, lo, hi in bins]
    print(f"{args.data}, {n} samples, N = {args.iterations}: ADD(-S)-0.1d recall (%) by visible fraction")
    print(f"{'':38s}" + "".join(f"{name:>14s}" for name, _ in masks))
    print(f"{'samples':38s}" + "".join(f"{int(m.sum()):14d}" for _, m in masks))
    for v in variants:
        print(f"{v:38s}" + "".join(f"{100 * correct[v][m].mean():14.1f}" if m.any() else f"{'-':>14s}" for _, m in masks))
    for name, m in masks:
        if m.any():
            print(f"median share of cells with ncc > 0.5, {name}: {np.median(confirmed_share[m]):.2f}")


if __name__ == "__main__":
    main()
