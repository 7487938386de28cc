"""Probe: can a one-dimensional search over the returned pose's depth, judged by the image
evidence the score already computes, fix the depth errors that most failures are?

After N steps of the service's loop and the aligned readout (``flow_pnp_visible_aligned``), per
sample the translation is scaled by s (the object's image centre stays, its image size changes
by 1/s) over ``--scales`` values in exp([-r, r]), and each candidate is judged by
``service.score_features``' evidence on the one render: the outline's support on the target's
edges (``SilhouetteEvidence``), its sharpness (support on the outline minus 2 px off it), the
photometric cells' mean NCC (``PhotometricEvidence``), and sums of those.  The best-judged s is
kept only where it beats s = 1 by ``--margin``.  Reported: ADD(-S)-0.1d recall by visible
fraction and appearance for the aligned pose, each criterion, and the grid's oracle (the s
nearest the truth: the most a search over this grid could give).

    .venv/bin/python -m research.probes.depth_scale_probe --model models/gmflow-small \\
        --data data/probe-v2-402 --cache data/probe-v2-402-net.npz --threads 1

Run on training-split shards the model never trained on (fresh seeds), never on the benchmarks.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from model_export.evaluation.probes import appearance_groups, appearance_table, cached_outputs, probe_parser, recall_table
from model_export.evaluation.refiners import OnnxGMFlow
from model_export.evaluation.shards import load_benchmark
from research.probes.contour_probe import network_outputs
from service import metrics
from service.score_features import EDGE_SHIFTS, PhotometricEvidence, SilhouetteEvidence


def scaled(pose: np.ndarray, s: float) -> np.ndarray:
    """``pose`` with its translation scaled by s: same image centre, depth times s."""
    out = pose.copy()
    out[:3, 3] *= s
    return out


def evidence(p, poses: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Per candidate pose: edge support, edge sharpness and photometric mean NCC."""
    silhouette, photometric = SilhouetteEvidence(p), PhotometricEvidence(p)
    edge, sharp, photo = [], [], []
    for pose in poses:
        support = silhouette.support(silhouette.outline(silhouette.mask_at(pose)), EDGE_SHIFTS)
        edge.append(support[0])
        sharp.append(support[0] - support[1:].mean())
        ncc = photometric.cell_ncc(pose)
        photo.append(float(ncc.mean()) if len(ncc) else 0.0)
    return {"edge": np.array(edge), "sharp": np.array(sharp), "photo": np.array(photo)}


CRITERIA = {
    "edge": lambda e: e["edge"],
    "sharp": lambda e: e["sharp"],
    "photo": lambda e: e["photo"],
    "edge+photo": lambda e: e["edge"] + e["photo"],
    "sharp+photo": lambda e: e["sharp"] + e["photo"],
}


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--cache", required=True, help="network outputs (.npz): written if missing, else read")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--range", type=float, default=0.2, help="log-scale half range r")
    parser.add_argument("--scales", type=int, default=21, help="candidates, odd (s = 1 among them)")
    parser.add_argument("--margin", type=float, default=0.0, help="a candidate must beat s = 1 by this")
    args = parser.parse_args(argv)

    data = load_benchmark(args.data, args.limit)
    cache = cached_outputs(args.cache, lambda: network_outputs(args, data))
    runner = OnnxGMFlow(args.model, 1, pose_readout="head")
    scales = np.exp(np.linspace(-args.range, args.range, args.scales))
    unit = int(np.argmin(np.abs(np.log(scales))))
    n = len(data["diameter"])
    names = ["aligned", *CRITERIA, "grid oracle"]
    correct = {v: np.zeros(n, bool) for v in names}
    chosen = {v: np.zeros(n) for v in CRITERIA}
    symmetric = data["symmetric"].astype(bool) if "symmetric" in data else np.zeros(n, bool)
    for start in tqdm(range(0, n, args.batch_size), desc="depth scales"):
        idx = np.arange(start, min(start + args.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        for j, (i, p) in enumerate(zip(idx, runner.prepared(batch))):
            gt, pts = batch["pose_gt"][j].astype(np.float64), batch["points"][j].astype(np.float64)
            threshold = 0.1 * batch["diameter"][j]
            err = lambda pose: metrics.add_or_adds(pose, gt, pts, bool(symmetric[i]))
            candidates = [scaled(cache["aligned"][i], s) for s in scales]
            judged = evidence(p, candidates)
            errors = np.array([err(c) for c in candidates])
            correct["aligned"][i] = errors[unit] < threshold
            correct["grid oracle"][i] = errors.min() < threshold
            for name, criterion in CRITERIA.items():
                value = criterion(judged)
                best = int(np.argmax(value))
                pick = best if value[best] > value[unit] + args.margin else unit
                chosen[name][i] = scales[pick]
                correct[name][i] = errors[pick] < threshold
    print(f"{args.data}, {n} samples, N = {args.iterations}; depth scales exp(±{args.range}) in {args.scales} steps, "
          f"margin {args.margin}")
    print("ADD(-S)-0.1d recall (%) by visible fraction")
    print("\n".join(recall_table(correct, data["visib_fract"], 22)))
    print("by appearance")
    print("\n".join(appearance_table(correct, appearance_groups(data), 22)))
    aligned = correct["aligned"]
    for name, s in chosen.items():
        gained, lost = int((correct[name] & ~aligned).sum()), int((~correct[name] & aligned).sum())
        print(f"{name}: s != 1 on {100 * np.mean(s != 1.0):.0f} % of samples; gained {gained}, lost {lost}")


if __name__ == "__main__":
    main()
