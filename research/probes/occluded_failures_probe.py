"""Where the aligned readout still fails below 0.4 visible: how far off, and how many cells seen.

Reads the network outputs ``python -m research.probes.photometric_depth_probe --cache`` wrote (the head's pose,
the last f_inter and the gated fit after N steps), aligns the fit as the service does (the
guards included) and, for the samples below 0.4 visible, prints how the alignment ended (run,
refused by a guard, too few pixels) and, for the failures (ADD(-S) >= 0.1 d), their rotation
and depth errors (and the initial rotation error) and their confirmed cells, against those of
the successes.

``.venv/bin/python -m research.probes.occluded_failures_probe --model models/gmflow-small-256 --data data/held-occ-256 \
--cache /tmp/pd-occ.npz``
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from model_export.evaluation.refiners import OnnxGMFlow
from model_export.evaluation.shards import load_benchmark
from service import geometry as geo
from service import metrics
from service.alignment import AlignmentConfig, align_pose, usable_pixels
from service.readout import VISIBLE_NCC_THRESHOLD, cell_render_target_ncc, cells_to_fit


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--cache", required=True, help="photometric_depth_probe.py's network outputs (.npz)")
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args(argv)

    cache = dict(np.load(args.cache))
    n = len(cache["fit"])
    data = load_benchmark(args.data, n)
    runner = OnnxGMFlow(args.model, 1, pose_readout="head")
    config = AlignmentConfig()
    rows = []
    for start in range(0, n, args.batch_size):
        idx = np.arange(start, min(start + args.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        for j, (i, p) in enumerate(zip(idx, runner.prepared(batch))):
            if data["visib_fract"][i] >= 0.4:
                continue
            gt, points = batch["pose_gt"][j].astype(np.float64), batch["points"][j].astype(np.float64)
            diameter = batch["diameter"][j]
            fit = cache["fit"][i]
            ncc = cell_render_target_ncc(p.projector, cache["flow"][i], p.render_rgb, p.target_crop)
            confirmed = ncc > VISIBLE_NCC_THRESHOLD
            cells = cells_to_fit(confirmed)
            pixels = usable_pixels(p.projector, p.mask, p.render_rgb, cells, config.max_pixels)
            aligned = align_pose(p.projector, p.mask, p.render_rgb, p.target_crop, p.K_crop, fit, cells, config)
            if pixels is None or len(pixels.points) < config.min_pixels:
                ending = "too few pixels"
            else:
                ending = "kept" if not np.array_equal(aligned, fit) else "refused or no step"
            rows.append({"ending": ending, "confirmed": int(confirmed.sum()), "cells": len(confirmed),
                         "fit_ok": metrics.add_or_adds(fit, gt, points, False) < 0.1 * diameter,
                         "ok": metrics.add_or_adds(aligned, gt, points, False) < 0.1 * diameter,
                         "depth_err_d": abs(aligned[2, 3] - gt[2, 3]) / diameter,
                         "rot_err_deg": geo.rotation_angle_deg(aligned[:3, :3], gt[:3, :3]),
                         "init_rot_err_deg": geo.rotation_angle_deg(batch["pose_init"][j][:3, :3], gt[:3, :3])})
    print(f"{args.data}: {len(rows)} samples below 0.4 visible; {args.model}, network outputs {args.cache}")
    for ending, count in collections.Counter(r["ending"] for r in rows).items():
        group = [r for r in rows if r["ending"] == ending]
        print(f"  alignment {ending}: {count} (fit correct {sum(r['fit_ok'] for r in group)}, "
              f"aligned correct {sum(r['ok'] for r in group)})")
    for label, group in (("failures", [r for r in rows if not r["ok"]]), ("successes", [r for r in rows if r["ok"]])):
        print(f"  {label}: {len(group)}; median rotation error {np.median([r['rot_err_deg'] for r in group]):.1f} deg "
              f"({sum(r['rot_err_deg'] > 5 for r in group)} above 5 deg; initially "
              f"{np.median([r['init_rot_err_deg'] for r in group]):.1f}), median depth error "
              f"{np.median([r['depth_err_d'] for r in group]):.3f} d ({sum(r['depth_err_d'] >= 0.1 for r in group)} at "
              f">= 0.1 d), confirmed cells median {np.median([r['confirmed'] for r in group]):.0f} of "
              f"{np.median([r['cells'] for r in group]):.0f} rendered")


if __name__ == "__main__":
    main()
