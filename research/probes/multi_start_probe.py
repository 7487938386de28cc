"""Probe: refine from several starting poses and keep the result the score ranks highest.

The < 0.4 visible failures of the aligned readout barely move from their start
(``docs/results/probes/occluded_failures_256.txt``: median rotation error 26.7 -> 23.0 deg), so a
local refinement from one start cannot fix them.  Here every sample is refined, through the
service's own pipeline (crop, one render per start, N steps, the model's readout, the score),
from its initial pose and from that pose turned by +-``--angle`` degrees about the camera's x
and y axes (about the object's origin: out-of-plane turns, the ones the flow resolves worst),
and one result is kept: the one the score ranks highest, or the one the most other starts
converged to (the consensus).  Reports ADD(-S)-0.1d recall by visible fraction for the
initial start alone, both picks, and the oracle pick (any start right).  A start whose object
projects outside the image is skipped; a sample whose initial pose does is counted wrong.

Needs shards with full images (``gmflow synth --split synth-v1``; another ``--seed`` for scenes
that are not the benchmark's):

``.venv/bin/python -m research.probes.multi_start_probe --model models/gmflow-small-256 --data data/held-v1-256``
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from tqdm import tqdm

from model_export.evaluation.objects import ProceduralObjects
from model_export.evaluation.probes import probe_parser, recall_table
from model_export.evaluation.refiners import OnnxGMFlowPasses
from model_export.evaluation.shards import load_benchmark
from service import metrics
from service.errors import InvalidArgument
from service.pipeline import RefineTarget, StageTimes


def turned(pose: np.ndarray, axis: int, degrees: float) -> np.ndarray:
    """``pose`` (4x4 T_co) with its rotation turned by ``degrees`` about camera axis ``axis``
    through the object's origin (translation kept)."""
    rotvec = np.zeros(3)
    rotvec[axis] = np.deg2rad(degrees)
    out = pose.copy()
    out[:3, :3] = cv2.Rodrigues(rotvec)[0] @ pose[:3, :3]
    return out


def consensus_pick(results, points: np.ndarray, radius: float) -> int:
    """The result that the most starts' results agree with (ADD between the two poses below
    ``radius``, itself included), ties broken by the score: where the starts converge to one pose."""
    poses = [r.pose for r in results]
    votes = [sum(metrics.add_or_adds(p, q, points, False) < radius for q in poses) for p in poses]
    return max(range(len(results)), key=lambda k: (votes[k], results[k].score))


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--angle", type=float, default=20.0, help="the extra starts' turn, degrees")
    args = parser.parse_args(argv)

    data = load_benchmark(args.data, args.limit)
    runner = OnnxGMFlowPasses(args.model, args.threads, args.iterations, ProceduralObjects())
    runner.attach(data)
    pipeline = runner.pipeline
    n = len(data["diameter"])
    variants = ("initial start", "score's pick", "consensus pick", "oracle pick")
    correct = {v: np.zeros(n, bool) for v in variants}
    seconds, skipped, refused = [], 0, 0
    for i in tqdm(range(n)):
        batch = {k: v[i:i + 1] for k, v in data.items() if k != "_shards"}
        object_id = runner.object_id(batch, 0)
        init, gt = data["pose_init"][i].astype(np.float64), data["pose_gt"][i].astype(np.float64)
        starts = [init] + [turned(init, axis, sign * args.angle) for axis in (0, 1) for sign in (1, -1)]
        image, K = runner.images[i], data["K"][i].astype(np.float64)
        started = time.perf_counter()
        prepared = []
        for s in starts:
            try:
                prepared.append(pipeline.prepare(image, K, RefineTarget(object_id, s), StageTimes()))
            except InvalidArgument:
                if s is init:
                    break  # the service would refuse this request: counted wrong
                skipped += 1
        if not prepared or prepared[0].target.initial_pose is not init:
            refused += 1
            continue
        results, _, _ = pipeline.iterate(prepared, args.iterations)
        seconds.append(time.perf_counter() - started)
        ok = [metrics.add_or_adds(r.pose, gt, data["points"][i], False) < 0.1 * data["diameter"][i] for r in results]
        correct["initial start"][i] = ok[0]
        correct["score's pick"][i] = ok[int(np.argmax([r.score for r in results]))]
        correct["consensus pick"][i] = ok[consensus_pick(results, data["points"][i], 0.1 * data["diameter"][i])]
        correct["oracle pick"][i] = any(ok)
    runner.close()
    print(f"{args.data}, {n} samples, N = {args.iterations}, {len(starts)} starts (initial, +-{args.angle:g} deg about "
          f"camera x and y), readout {pipeline.pose_readout}; {refused} initial poses off the image (counted wrong), "
          f"{skipped} starts skipped")
    print("ADD(-S)-0.1d recall (%) by visible fraction")
    print("\n".join(recall_table(correct, data["visib_fract"], 16)))
    print(f"all starts per sample (crop, renders, loop, readout, score; {args.threads} threads): "
          f"median {1e3 * np.median(seconds):.0f} ms")


if __name__ == "__main__":
    main()
