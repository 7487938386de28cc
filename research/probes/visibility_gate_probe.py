"""Probe for the ``flow_pnp_visible`` readout (``service.readout``): fit the pose to the cells that
the image confirms, instead of every rendered cell.

Runs the service's loop (the head's pose drives it) for N steps and scores, after the last
step, ADD(-S)-0.1d recall by visibility bin for: the head's pose; the flow-PnP fit to every
cell; the fit to the cells whose render-target correlation exceeds each ``--ncc`` threshold
(fewer than ``--min-cells`` confirmed: every cell); and, where the shards hold the scene depth,
the *oracle* fit to the cells truly visible at the ground-truth pose (the gate's ceiling).
It also compares per-object scores (``service.pipeline.object_score`` and what it was chosen
over) by how well they separate right from wrong poses (AUROC), for the head's pose and for
the shipped gate's fit.  Thresholds are chosen on shards the model never trained on, then
confirmed on synth-v1:

``.venv/bin/python -m research.probes.visibility_gate_probe --model models/gmflow-small-256 \
--data data/train-occluded-256b --limit 400``
"""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from model_export.evaluation.probes import head_driven_steps, probe_parser, recall_table
from model_export.evaluation.refiners import OnnxGMFlow
from model_export.evaluation.report import auroc, visibility_masks
from model_export.evaluation.shards import ShardArrays, has_scene_depth, load_benchmark
from model_export.synth import SCENE_DEPTH_KEY, decode_scene_depth
from service import metrics
from service.pipeline import confirmed_score, score_from_consistency
from service.readout import VISIBLE_NCC_THRESHOLD, cell_render_target_ncc, cells_to_fit, flow_pnp_pose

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


SCORES = ("exp(-c/2px), every cell", "exp(-c/2px), confirmed cells", "confirmed share",
          "exp(-c/2px), confirmed cells, x confirmed share (object_score)")


def score_variants(p, flow: np.ndarray, pose: np.ndarray, confirmed: np.ndarray) -> list[float]:
    """The SCORES of ``pose`` for one object (``flow`` = its last f_inter, (2, S/s, S/s))."""
    pose_flow = p.projector.coarse_flow(pose)
    diff = np.linalg.norm(flow.transpose(1, 2, 0)[p.projector.coarse_mask] - pose_flow[p.projector.coarse_mask],
                          axis=-1) * p.projector.stride
    cells = cells_to_fit(confirmed)
    on_confirmed = score_from_consistency(float(diff[cells].mean() if cells is not None else diff.mean()))
    return [score_from_consistency(float(diff.mean())), on_confirmed, float(confirmed.mean()),
            confirmed_score(flow, pose_flow, p.projector, confirmed)[0]]


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--ncc", default="0.3,0.4,0.5,0.6,0.7", help="correlation thresholds to try")
    parser.add_argument("--min-cells", default="6,12,24", help="fewest confirmed cells for a gated fit")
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
    ncc_auroc = []  # per sample with visible and hidden cells: the NCC against the oracle's visibility
    scored = ("head", "shipped gate")  # whose scores are compared
    scores = {who: np.zeros((n, len(SCORES))) for who in scored}
    costs_ms = {"cell NCC": [], "fit, every cell": [], "fit, shipped gate": []}  # per object

    def timed(name: str, call):
        start = time.perf_counter()
        out = call()
        costs_ms[name].append(1e3 * (time.perf_counter() - start))
        return out
    for start in tqdm(range(0, n, args.batch_size)):
        idx = np.arange(start, min(start + args.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        prepared = runner.prepared(batch)
        heads, last = head_driven_steps(runner.model, prepared, args.iterations)
        flow_inter = last["flow_inter"]
        for j, i in enumerate(idx):
            p, head, flow = prepared[j], heads[j], flow_inter[j]
            gt, pts = batch["pose_gt"][j].astype(np.float64), batch["points"][j].astype(np.float64)
            fit = lambda cells=None: flow_pnp_pose(p.projector, flow, p.K_crop, head, size, cells)[0]
            poses = {"head": head, "fit, every cell": timed("fit, every cell", fit)}
            ncc = timed("cell NCC", lambda: cell_render_target_ncc(p.projector, flow, p.render_rgb, p.target_crop))
            confirmed_share[i] = (ncc > VISIBLE_NCC_THRESHOLD).mean()
            for t, m in gated:
                seen = ncc > t
                poses[f"fit, ncc > {t}, >= {m} cells"] = fit(seen) if seen.sum() >= m else poses["fit, every cell"]
            confirmed = ncc > VISIBLE_NCC_THRESHOLD
            poses["shipped gate"] = timed("fit, shipped gate", lambda: fit(cells_to_fit(confirmed)))
            for who in scored:
                scores[who][i] = score_variants(p, flow, poses[who], confirmed)
            if scene_depth is not None:
                cell_points, _ = p.projector.cell_correspondences(flow)
                visible = truly_visible(cell_points, gt, batch["K"][j].astype(np.float64),
                                        decode_scene_depth(scene_depth[i]))
                poses["fit, truly visible cells (oracle)"] = fit(visible)
                if 0 < visible.sum() < len(visible):
                    ncc_auroc.append(auroc(ncc, visible))
            for v in variants + ["shipped gate"]:
                correct.setdefault(v, np.zeros(n, dtype=bool))[i] = (
                    metrics.add_or_adds(poses[v], gt, pts, False) < 0.1 * batch["diameter"][j])
    masks = visibility_masks(data["visib_fract"]).items()
    print(f"{args.data}, {n} samples, N = {args.iterations}: ADD(-S)-0.1d recall (%) by visible fraction")
    print("\n".join(recall_table({v: correct[v] for v in variants}, data["visib_fract"], 38)))
    for name, m in masks:
        if m.any():
            print(f"median share of cells with ncc > {VISIBLE_NCC_THRESHOLD}, {name}: {np.median(confirmed_share[m]):.2f}")
    print("cost per object (ms, median / p90, this process; the service runs one NCC and one fit per pass): "
          + ", ".join(f"{k} {np.median(v):.1f} / {np.percentile(v, 90):.1f}" for k, v in costs_ms.items()))
    for who in scored:
        print(f"score AUROC (correct = ADD < 0.1 d) for the {who}'s pose, recall {100 * correct[who].mean():.1f} %:")
        for k, name in enumerate(SCORES):
            print(f"  {name:66s} {auroc(scores[who][:, k], correct[who]):.3f}")
    if ncc_auroc:
        print(f"cell NCC against the oracle's visibility: median AUROC {np.median(ncc_auroc):.3f} "
              f"over {len(ncc_auroc)} samples with visible and hidden cells")


if __name__ == "__main__":
    main()
