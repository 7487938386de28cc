"""Probe for the ``flow_pnp_visible_aligned`` readout: align the readout's pose to the image.

The failures at N = 4 are depth failures (docs/accuracy.md, "Where the failures are"): the network's 1/8-resolution
correlation reads the object's scale to about a pixel, and a depth error of 0.1 d is a 1-2 px
scale error at the object's rim.  The render at the initial pose and its back-projected points
give, for any candidate pose, where every rendered pixel lands in the target crop, and the
per-cell colour correlation there is highest near the right pose.  After N steps of the
service's loop (the head drives it) this scores ADD(-S)-0.1d recall by visibility bin for:

- ``head``, ``fit`` (the shipped ``flow_pnp_visible``);
- ``fit + depth search``: only the depth moved (``t' = s t`` over a grid of ``s``, the object's
  centre kept on its ray), to the highest mean correlation over the confirmed cells.  It does
  not help: given the fit's rotation the fit's depth is already the most consistent one;
- ``fit + Nelder-Mead`` (``--evals K``): all six parameters, derivative-free (slow, a reference);
- ``fit + align_pose``: ``service.alignment.align_pose``, what the readout runs;
- ``fit, true depth``: the fit with the ground-truth depth, the ceiling of a depth-only fix.

The network runs once per sample; its outputs are cached (``--cache``) so variants rerun in
seconds.  Settings are chosen on shards the model never trained on, then confirmed on synth-v1:

``.venv/bin/python -m research.probes.photometric_depth_probe --model models/gmflow-small-256 \
--data data/train-occluded-256b --limit 200 --cache /tmp/pd-occ.npz``
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from model_export.evaluation.probes import cached_outputs, head_driven_steps, probe_parser, recall_table
from model_export.evaluation.refiners import OnnxGMFlow
from model_export.evaluation.shards import load_benchmark
from service import metrics
from service.alignment import RIM_CROP_FRACTION, AlignmentConfig, align_pose, perturbed, usable_pixels
from service.alignment import PhotometricAlignment
from service.readout import cell_render_target_ncc, cells_to_fit, flow_pnp_pose, VISIBLE_NCC_THRESHOLD


def network_outputs(args, data) -> dict[str, np.ndarray]:
    """Per sample, after ``--iterations`` steps with the head driving: the head's pose, the last
    f_inter and the shipped ``flow_pnp_visible`` pose."""
    runner = OnnxGMFlow(args.model, args.threads, pose_readout="head")
    model = runner.model
    size, cells = model.spec.input_size, model.spec.input_size // model.spec.flow_stride
    n = len(data["diameter"])
    out = {"head": np.zeros((n, 4, 4)), "fit": np.zeros((n, 4, 4)), "flow": np.zeros((n, 2, cells, cells), np.float32)}
    for start in tqdm(range(0, n, args.batch_size)):
        idx = np.arange(start, min(start + args.batch_size, n))
        prepared = runner.prepared({k: v[idx] for k, v in data.items() if k != "_shards"})
        poses, step = head_driven_steps(model, prepared, args.iterations)
        for j, i in enumerate(idx):
            p, f = prepared[j], step["flow_inter"][j]
            confirmed = cell_render_target_ncc(p.projector, f, p.render_rgb, p.target_crop) > VISIBLE_NCC_THRESHOLD
            out["head"][i], out["flow"][i] = poses[j], f
            out["fit"][i] = flow_pnp_pose(p.projector, f, p.K_crop, poses[j], size, cells_to_fit(confirmed))[0]
    return out


def mean_correlation(problem: PhotometricAlignment, pose: np.ndarray) -> float:
    """The mean per-cell NCC of ``problem``'s pixels at ``pose`` (1 - cost / 2 per cell)."""
    _, cost, _ = problem.evaluate(pose)
    return 1.0 - cost / (2.0 * problem.px.cells)


def depth_search(problem: PhotometricAlignment, pose: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """The pose among ``t' = s t`` (s in ``scales``) of the highest mean correlation, refined by a
    parabola through the best grid point and its neighbours (in log s)."""
    candidates = [np.vstack([np.hstack([pose[:3, :3], s * pose[:3, 3:]]), pose[3:]]) for s in scales]
    scores = np.array([mean_correlation(problem, c) for c in candidates])
    k = int(scores.argmax())
    s = scales[k]
    if 0 < k < len(scales) - 1 and (curvature := scores[k - 1] - 2 * scores[k] + scores[k + 1]) < 0:
        s = s * np.exp(np.log(scales[k + 1] / scales[k]) * 0.5 * (scores[k - 1] - scores[k + 1]) / curvature)
    best = pose.copy()
    best[:3, 3] *= s
    return best


def nelder_mead(problem: PhotometricAlignment, pose: np.ndarray, evals: int) -> np.ndarray:
    """All six parameters (``service.alignment.perturbed``), derivative-free: a reference for
    the Levenberg-Marquardt solver (simplex steps: 1 degree, 1 px, 1 % depth)."""
    from scipy.optimize import minimize  # noqa: PLC0415

    scale = np.array([np.deg2rad(1.0)] * 3 + [1.0, 1.0, 0.01])
    cost = lambda y: -mean_correlation(problem, perturbed(pose, y * scale, problem.K))
    res = minimize(cost, np.zeros(6), method="Nelder-Mead",
                   options={"initial_simplex": np.vstack([np.zeros(6), np.eye(6)]), "maxfev": evals,
                            "xatol": 0.05, "fatol": 1e-5})
    return perturbed(pose, res.x * scale, problem.K)


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--cache", required=True, help="network outputs (.npz): written if missing, else read")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--depth-range", type=float, default=0.05, help="depth search: s in exp([-r, r])")
    parser.add_argument("--depth-steps", type=int, default=21)
    parser.add_argument("--evals", type=int, default=0, help="Nelder-Mead budget per object (0: skip it)")
    parser.add_argument("--align-iterations", type=int, default=AlignmentConfig.iterations)
    parser.add_argument("--max-pixels", type=int, default=AlignmentConfig.max_pixels)
    args = parser.parse_args(argv)

    data = load_benchmark(args.data, args.limit)
    cache = cached_outputs(args.cache, lambda: network_outputs(args, data))
    runner = OnnxGMFlow(args.model, 1, pose_readout="head")
    config = replace(AlignmentConfig(), iterations=args.align_iterations, max_pixels=args.max_pixels)
    n = len(data["diameter"])
    scales = np.exp(np.linspace(-args.depth_range, args.depth_range, args.depth_steps))
    variants = ["head", "fit", "fit + depth search"] + (["fit + Nelder-Mead"] if args.evals else [])
    variants += ["fit + align_pose", "fit, true depth"]
    correct = {v: np.zeros(n, bool) for v in variants}
    align_ms = []
    for start in tqdm(range(0, n, args.batch_size)):
        idx = np.arange(start, min(start + args.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k != "_shards"}
        for j, (i, p) in enumerate(zip(idx, runner.prepared(batch))):
            gt, pts = batch["pose_gt"][j].astype(np.float64), batch["points"][j].astype(np.float64)
            fit = cache["fit"][i]
            ncc = cell_render_target_ncc(p.projector, cache["flow"][i], p.render_rgb, p.target_crop)
            confirmed = ncc > VISIBLE_NCC_THRESHOLD
            cells = cells_to_fit(confirmed)
            started = time.perf_counter()
            poses = {"head": cache["head"][i], "fit": fit,
                     "fit + align_pose": align_pose(p.projector, p.mask, p.render_rgb, p.target_crop, p.K_crop, fit,
                                                    cells, config)}
            align_ms.append(1e3 * (time.perf_counter() - started))
            pixels = usable_pixels(p.projector, p.mask, p.render_rgb, cells, config.max_pixels)
            problem = PhotometricAlignment(pixels, p.K_crop, p.target_crop) if pixels is not None else None
            poses["fit + depth search"] = depth_search(problem, fit, scales) if problem else fit
            if args.evals:
                poses["fit + Nelder-Mead"] = nelder_mead(problem, fit, args.evals) if problem else fit
            true_depth = fit.copy()
            true_depth[:3, 3] *= gt[2, 3] / fit[2, 3]
            poses["fit, true depth"] = true_depth
            for v in variants:
                correct[v][i] = metrics.add_or_adds(poses[v], gt, pts, False) < 0.1 * batch["diameter"][j]
    print(f"{args.data}, {n} samples, N = {args.iterations}, alignment {config}, rim {RIM_CROP_FRACTION:.4f} crop")
    print("ADD(-S)-0.1d recall (%) by visible fraction")
    print("\n".join(recall_table(correct, data["visib_fract"], 26)))
    print(f"align_pose per object (this process): median {np.median(align_ms):.1f} ms, "
          f"p90 {np.percentile(align_ms, 90):.1f} ms")


if __name__ == "__main__":
    main()
