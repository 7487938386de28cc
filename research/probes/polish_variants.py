"""Settings of the classical polish, compared on synth-v1 (docs/accuracy.md, "Polish": design choices).

GMFlow runs ``--passes`` passes of N = 4 (the service's loop, as ``gmflow eval --passes``);
then each variant of :func:`service.classical.polish_config` (JSON overrides of its fields)
polishes the same poses for two iterations, through the classical baseline's shard adapter.
Prints ADD-0.1d recall by visibility bin after one and after two polish iterations, and the
time per sample.

    .venv/bin/python -m research.probes.polish_variants --passes 1 --variants '[{}, {"dis_preset": 1}]'
    .venv/bin/python -m research.probes.polish_variants --passes 3 --max-visib 0.7 --variants '[{}, {"min_alignment": 0.3}]'
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict

import numpy as np

from model_export.classical import ShardClassicalRefiner
from model_export.evaluation.objects import ProceduralObjects
from model_export.evaluation.refiners import OnnxGMFlowPasses
from model_export.evaluation.report import VISIBILITY_BINS
from model_export.evaluation.shards import load_benchmark
from service import metrics
from service.classical import ClassicalConfig, polish_config


def recall_row(data: dict, index: np.ndarray, poses: np.ndarray) -> str:
    hits = np.array([metrics.add(pose, data["pose_gt"][i].astype(np.float64), data["points"][i].astype(np.float64))
                     < 0.1 * data["diameter"][i] for pose, i in zip(poses, index)])
    visib = data["visib_fract"][index]
    cells = [f"all {100 * hits.mean():5.1f}"]
    for name, lo, hi in VISIBILITY_BINS:
        inside = (visib >= lo) & (visib < hi)
        if inside.any():
            cells.append(f"{name} {100 * hits[inside].mean():5.1f} ({inside.sum()})")
    return "  ".join(cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="models/gmflow-small")
    parser.add_argument("--data", default="data/synth-v1")
    parser.add_argument("--passes", type=int, default=1, help="GMFlow passes of N = 4 before the polish")
    parser.add_argument("--variants", default="[{}]", help="JSON list of polish_config() overrides")
    parser.add_argument("--max-visib", type=float, default=1.01, help="only samples below this visible fraction")
    parser.add_argument("--limit", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    data = load_benchmark(args.data, args.limit)
    # from the head readout's poses, as the published variants were (docs/accuracy.md "Polish": the aligned
    # readout leaves the polish nothing to fix)
    gmflow = OnnxGMFlowPasses(args.model, args.threads, 4, ProceduralObjects(), pose_readout="head")
    gmflow.attach(data)
    n = len(data["diameter"])
    batch = {k: v for k, v in data.items() if not k.startswith("_")}
    batch["index"] = np.arange(n)
    start = gmflow.refine(batch, args.passes)[0][-1]
    gmflow.close()
    index = np.nonzero(data["visib_fract"] < args.max_visib)[0]
    print(f"{len(index)} samples; after {args.passes} GMFlow pass(es): {recall_row(data, index, start[index])}")
    for overrides in json.loads(args.variants):
        config = ClassicalConfig(**{**asdict(polish_config()), **overrides})
        polisher = ShardClassicalRefiner(config)
        polisher.attach(data)
        sub = {k: batch[k][index] for k in ("shape_seed", "points", "diameter", "K", "index")}
        sub["pose_init"] = start[index]
        t0 = time.perf_counter()
        traces, _ = polisher.refine(sub, 2)
        ms = 1e3 * (time.perf_counter() - t0) / len(index)
        polisher.close()
        for k, poses in enumerate(traces, start=1):
            print(f"{json.dumps(overrides)} polish {k}: {recall_row(data, index, poses)}")
        print(f"{json.dumps(overrides)}: {ms:.0f} ms per sample for both iterations")


if __name__ == "__main__":
    main()
