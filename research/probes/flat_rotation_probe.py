"""Probe: on flat-coloured objects, is the contour stage's depth or the start's rotation what fails,
and do several starts fix the rotation?

Two parts, on held-out training-split samples (the contour probe's shards, network cache and
templates; flat = the v1 sets' chromaticity spread or the v2 sets' class, ``appearance_groups``; ``--appearance``
probes another group):

1. *Capture range from known starts* (objects >= 0.7 visible): the contour alignment alone
   (``service.contour``, the stage's settings) from the true pose, from it with the depth
   0.15 d too far or too near, and turned 5 or 10 degrees about a random axis.  It says how far
   the stage's depth gets once the rotation is right.
2. *Several starts* from the aligned readout's pose (the cache's ``aligned``): the start and the
   start turned by +- ``--turn-deg`` about each camera axis, each aligned over the coarse scales,
   the best-fitting one (the mean contour log-likelihood at its outline) then aligned at the
   finest; against the start alone and against an oracle that picks the best of the seven.

``nice -n 19 .venv/bin/python -m research.probes.flat_rotation_probe --model models/gmflow-small \
--data data/contour-flat --cache data/contour-flat-net.npz --templates data/contour-templates``
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from model_export.evaluation.objects import synthetic_objects
from model_export.evaluation.probes import add_contour_inputs, appearance_groups, probe_parser
from model_export.evaluation.refiners import OnnxGMFlow
from model_export.evaluation.shards import load_benchmark
from model_export.evaluation.templates import BenchmarkTemplates
from service import geometry as geo
from service import metrics
from service.contour import ContourAlignment, ContourConfig, ObjectColours
from service.contour_templates import VIEW_SUBDIVISIONS


def turned(pose: np.ndarray, centre: np.ndarray, rotation_vector: np.ndarray) -> np.ndarray:
    """``pose`` (4x4 T_co) turned by ``rotation_vector`` (camera frame, radians) about the object's
    ``centre`` (object frame): R becomes A R, and the centre stays where it was seen."""
    A = cv2.Rodrigues(np.asarray(rotation_vector, np.float64))[0]
    R, t = pose[:3, :3], pose[:3, 3]
    out = pose.copy()
    out[:3, :3] = A @ R
    out[:3, 3] = t + R @ centre - A @ R @ centre
    return out


def depth_moved(pose: np.ndarray, by_m: float) -> np.ndarray:
    """``pose`` moved ``by_m`` along its viewing ray (the object's image keeps its place)."""
    out = pose.copy()
    out[:3, 3] *= 1.0 + by_m / pose[2, 3]
    return out


def main(argv: list[str] | None = None) -> None:
    parser = add_contour_inputs(probe_parser(__doc__), subdivisions=VIEW_SUBDIVISIONS)
    parser.add_argument("--turn-deg", type=float, default=18.0)
    parser.add_argument("--appearance", default="flat",
                        help="which appearance group to probe (flat; textured; v2 sets: weak too)")
    args = parser.parse_args(argv)

    data = load_benchmark(args.data, args.limit)
    cache = np.load(args.cache)  # written by research.probes.contour_probe on the same --data
    probed = appearance_groups(data)[args.appearance]  # (flat ones, by default)
    store = BenchmarkTemplates(synthetic_objects(data), args.templates, max_objects=8, subdivisions=args.subdivisions)
    runner = OnnxGMFlow(args.model, 1, pose_readout="head")
    cfg = ContourConfig()
    rng = np.random.default_rng(0)
    known = {"true pose": lambda gt, d: gt,
             "depth +0.15 d": lambda gt, d: depth_moved(gt, 0.15 * d),
             "depth -0.15 d": lambda gt, d: depth_moved(gt, -0.15 * d),
             "turned 5 deg": lambda gt, d: turned(gt, np.zeros(3), _random_axis(rng) * np.radians(5.0)),
             "turned 10 deg": lambda gt, d: turned(gt, np.zeros(3), _random_axis(rng) * np.radians(10.0))}
    capture = {name: [] for name in known}  # (ADD / d, depth error / d) at the end
    starts = {"start alone": [], "best fit of 7": [], "oracle of 7": []}
    rotation = {"start": [], "nearest of 7": []}
    seconds = {"start alone": [], "best fit of 7": []}
    n = len(probed)
    for first in range(0, n, 8):
        idx = np.arange(first, min(first + 8, n))
        if not probed[idx].any():
            continue
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        for j, (i, p) in enumerate(zip(idx, runner.prepared(batch))):
            if not probed[i]:
                continue
            gt, d = batch["pose_gt"][j].astype(np.float64), float(batch["diameter"][j])
            points = batch["points"][j].astype(np.float64)
            symmetric = bool(batch["symmetric"][j]) if "symmetric" in batch else False  # (v2 sets: ADD-S)
            error = lambda pose: metrics.add_or_adds(pose, gt, points, symmetric) / d
            templates = store.get(int(batch["shape_seed"][j]))
            alignment = ContourAlignment(templates, p.target_crop, p.K_crop, cfg, ObjectColours(p.render_rgb, p.mask, cfg))
            if batch["visib_fract"][j] >= 0.7:
                for name, make in known.items():
                    pose = alignment.solve(make(gt, d)).pose
                    capture[name].append((error(pose), (pose[2, 3] - gt[2, 3]) / d))
            start = cache["aligned"][i]
            began = time.perf_counter()
            alone = alignment.solve(start).pose
            seconds["start alone"].append(time.perf_counter() - began)
            began = time.perf_counter()
            axes = [sign * axis * np.radians(args.turn_deg) for axis in np.eye(3) for sign in (1.0, -1.0)]
            hypotheses = [start] + [turned(start, templates.centre.astype(np.float64), w) for w in axes]
            coarse = [alignment.solve(h, scales=cfg.scales[:-1]) for h in hypotheses]
            finished = [alignment.solve(c.pose, scales=cfg.scales[-1:], start=h) if c.moved else c
                        for c, h in zip(coarse, hypotheses)]
            fits = [c.fit if c.moved else -np.inf for c in coarse]
            picked = finished[int(np.argmax(fits))].pose if np.isfinite(max(fits)) else start
            seconds["best fit of 7"].append(time.perf_counter() - began)
            errors = [error(f.pose) for f in finished]
            starts["start alone"].append(error(alone) < 0.1)
            starts["best fit of 7"].append(error(picked) < 0.1)
            starts["oracle of 7"].append(min(errors) < 0.1)
            rotation["start"].append(geo.rotation_angle_deg(start[:3, :3], gt[:3, :3]))
            rotation["nearest of 7"].append(min(geo.rotation_angle_deg(h[:3, :3], gt[:3, :3]) for h in hypotheses))

    print(f"{args.data}: {int(probed.sum())} {args.appearance} samples of {n}, templates: icosphere subdivisions "
          f"{args.subdivisions}")
    print(f"1. the contour alignment alone from known starts ({len(capture['true pose'])} samples >= 0.7 visible)")
    for name, rows in capture.items():
        r = np.array(rows)
        print(f"  {name:14s} ADD-0.1d {100 * np.mean(r[:, 0] < 0.1):5.1f} %   median ADD {np.median(r[:, 0]):.3f} d   "
              f"depth error median {np.median(r[:, 1]):+.3f} d, |.| {np.median(np.abs(r[:, 1])):.3f} d")
    print(f"2. from the aligned readout's pose, +- {args.turn_deg:g} deg about the camera axes (all "
          f"{len(starts['start alone'])} samples)")
    alone, best = np.array(starts["start alone"]), np.array(starts["best fit of 7"])
    for name, hits in starts.items():
        print(f"  {name:14s} ADD-0.1d {100 * np.mean(hits):5.1f} %")
    print(f"  discordant: only the start alone {int((alone & ~best).sum())}, only the best fit of 7 "
          f"{int((best & ~alone).sum())}")
    print(f"  rotation error median: start {np.median(rotation['start']):.1f} deg, nearest of the 7 starts "
          f"{np.median(rotation['nearest of 7']):.1f} deg; share of starts within 10 deg "
          f"{np.mean(np.array(rotation['start']) < 10):.2f}")
    for name, s in seconds.items():
        print(f"  {name}: median {1e3 * np.median(s):.1f} ms per object (this process)")


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    return axis / np.linalg.norm(axis)


if __name__ == "__main__":
    main()
