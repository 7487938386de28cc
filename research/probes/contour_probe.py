"""Probe for the contour alignment (``service.contour``): which start, which combination with the
photometric alignment, which settings, on held-out training-split samples.

After N steps of the service's loop (the head drives it), per sample: the visible readout's
fit (``flow_pnp_visible``) and its photometric alignment (``flow_pnp_visible_aligned``), then
variants of the contour stage from there, scored by ADD(-S)-0.1d recall by visible fraction and
by appearance (flat-coloured or not: v1 sets from the render's colour spread, v2 sets from
their ``appearance_class``).  The network runs once per sample (``--cache``), each shape's
contour templates are built once (``--templates``), so variants rerun in minutes:

``nice -n 19 .venv/bin/python -m research.probes.contour_probe --model models/gmflow-small \
--data data/contour-flat --cache data/contour-flat-net.npz --templates data/contour-templates --threads 1``

Settings are chosen here, on training-split shards the model never trained on (fresh seeds),
never on the benchmarks.
"""

from __future__ import annotations

import json
import time
from dataclasses import fields, replace

import numpy as np
from tqdm import tqdm

from model_export.evaluation.objects import synthetic_objects
from model_export.evaluation.probes import (add_contour_inputs, appearance_groups, appearance_table, cached_outputs,
                                            head_driven_steps, probe_parser, recall_table)
from model_export.evaluation.refiners import OnnxGMFlow
from model_export.evaluation.shards import load_benchmark
from model_export.evaluation.templates import BenchmarkTemplates
from service import metrics
from service.contour import ContourConfig
from service.contour_stage import ContourStage, StageConfig
from service.readout import make_readout

def network_outputs(args, data) -> dict[str, np.ndarray]:
    """Per sample after ``--iterations`` steps: the head's pose, the fit, the aligned
    pose and the confirmed cells (padded, with their count)."""
    runner = OnnxGMFlow(args.model, args.threads, pose_readout="head")
    model = runner.model
    cells = model.spec.input_size // model.spec.flow_stride
    readout = make_readout("flow_pnp_visible_aligned")
    n = len(data["diameter"])
    out = {"head": np.zeros((n, 4, 4)), "fit": np.zeros((n, 4, 4)), "aligned": np.zeros((n, 4, 4)),
           "confirmed": np.zeros((n, cells * cells), bool), "rendered_cells": np.zeros(n, int)}
    for start in tqdm(range(0, n, args.batch_size), desc="network"):
        idx = np.arange(start, min(start + args.batch_size, n))
        prepared = runner.prepared({k: v[idx] for k, v in data.items() if k != "_shards"})
        poses, step = head_driven_steps(model, prepared, args.iterations)
        for j, i in enumerate(idx):
            p = prepared[j]
            reading = readout.read(p, step["flow_inter"][j], poses[j], args.iterations, True)
            out["head"][i], out["fit"][i] = poses[j], reading.pose
            out["aligned"][i] = readout.align(p, reading.pose, reading.confirmed)
            out["confirmed"][i, :len(reading.confirmed)] = reading.confirmed
            out["rendered_cells"][i] = len(reading.confirmed)
    return out


def parse_variants(specs: list[str]) -> dict[str, StageConfig]:
    """``name:key=value,key=value`` -> StageConfig (keys of StageConfig or ContourConfig)."""
    stage_keys = {f.name for f in fields(StageConfig)}
    out = {}
    for spec in specs:
        name, _, body = spec.partition(":")
        stage, contour = {}, {}
        for item in filter(None, body.split(",")):
            key, _, value = item.partition("=")
            try:
                parsed = json.loads(value)
            except json.JSONDecodeError:  # a bare word: a string
                parsed = value
            if isinstance(parsed, list):
                parsed = tuple(parsed)
            (stage if key in stage_keys else contour)[key] = parsed
        out[name] = replace(StageConfig(**stage), contour=replace(ContourConfig(), **contour))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = add_contour_inputs(probe_parser(__doc__), subdivisions=2)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--variant", action="append", default=[],
                        help="name:key=value,... (StageConfig / ContourConfig fields); repeatable")
    args = parser.parse_args(argv)

    data = load_benchmark(args.data, args.limit)
    cache = cached_outputs(args.cache, lambda: network_outputs(args, data))
    store = BenchmarkTemplates(synthetic_objects(data), args.templates, max_objects=8, subdivisions=args.subdivisions)
    runner = OnnxGMFlow(args.model, 1, pose_readout="head")
    variants = parse_variants(args.variant or ["contour:"])
    n = len(data["diameter"])
    names = ["head", "fit", "aligned"] + list(variants)
    correct = {v: np.zeros(n, bool) for v in names}
    seconds = {v: [] for v in variants}
    symmetric = data["symmetric"].astype(bool) if "symmetric" in data else np.zeros(n, bool)
    for start in tqdm(range(0, n, args.batch_size), desc="variants"):
        idx = np.arange(start, min(start + args.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        for j, (i, p) in enumerate(zip(idx, runner.prepared(batch))):
            gt, pts = batch["pose_gt"][j].astype(np.float64), batch["points"][j].astype(np.float64)
            templates = store.get(int(batch["shape_seed"][j]))
            confirmed = cache["confirmed"][i, :cache["rendered_cells"][i]]
            poses = {"head": cache["head"][i], "fit": cache["fit"][i], "aligned": cache["aligned"][i]}
            for name, stage_cfg in variants.items():
                started = time.perf_counter()
                poses[name] = ContourStage(stage_cfg).refine(p, templates, cache["aligned"][i], confirmed).pose
                seconds[name].append(time.perf_counter() - started)
            for v in names:
                correct[v][i] = metrics.add_or_adds(poses[v], gt, pts, bool(symmetric[i])) < 0.1 * batch["diameter"][j]
    print(f"{args.data}, {n} samples, N = {args.iterations}, templates: icosphere subdivisions {args.subdivisions}"
          + (f", built in {np.median(store.build_seconds):.2f} s per shape (median)" if store.build_seconds else ""))
    for name, cfg in variants.items():
        print(f"  {name}: {cfg}")
    print("ADD(-S)-0.1d recall (%) by visible fraction")
    print("\n".join(recall_table(correct, data["visib_fract"], 26)))
    print("by appearance")
    print("\n".join(appearance_table(correct, appearance_groups(data), 26)))
    for name, s in seconds.items():
        print(f"{name}: contour stage per object (this process) median {1e3 * np.median(s):.1f} ms, "
              f"p90 {1e3 * np.percentile(s, 90):.1f} ms")


if __name__ == "__main__":
    main()
