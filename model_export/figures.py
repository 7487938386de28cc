"""``python -m model_export.figures``: the qualitative figure (the paper's Fig. 4 / Fig. 7).

    python -m model_export.figures --model models/gmflow-small --out docs/results/paper/qualitative.png

Three ``synth-v1`` samples, one per row: a complete object (visible fraction >= 0.95, inside
the image), an occluded one (visible fraction 0.3-0.6, inside the image) and a truncated one
(at least 10 % of its model points projected at the true pose fall outside the 640x480
image).  The first sample of each kind in benchmark order is taken (no cherry-picking;
``--pick kind=INDEX`` overrides).  Columns, all in the 1/1 crop around the initial pose P0:

1. the target crop;
2. the render at P0 (what the network compares against);
3. the last iteration's intermediate flow f_inter (the network's 1/8-resolution flow,
   bilinearly upsampled), colour-coded (hue = direction, saturation = length), on the render's
   mask;
4. the target reconstructed by warping the render with f_inter;
5. the pose-induced flow f(P_N) (the shape-constrained flow of the refined pose, full
   resolution), same colour scale as column 3;
6. the target reconstructed by warping the render with f(P_N);
7. the object's outline at the initial pose (red, thick), the truth (white) and the refined
   pose (green, thin).

The network runs as the service runs it (``service.model.OnnxRefinerModel``); the loop is
:class:`service.pipeline.RefinementLoop`'s, replayed step by step here to keep each step's
f_inter (``iterate`` returns only poses) and checked against ``iterate``'s own trace.
Flows are render-to-target: render pixel u lands at u + f(u) in the target; the
reconstruction pulls render colours to each target pixel v through the inverse of f, found by
fixed-point iteration with ``cv2.remap``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from model_export.evaluation.shards import load_benchmark
from model_export.shapes import make_shape
from model_export.synth import IMAGE_HEIGHT, IMAGE_WIDTH
from service import geometry as geo
from service import metrics
from service.model import OnnxRefinerModel
from service.overlay import draw_outlines
from service.pipeline import RefinementLoop, RefineTarget, prepare_rendered

KINDS = ("complete", "occluded", "truncated")
COLUMNS = ("target crop", "render at $P_0$", "intermediate flow $f_{inter}$", "render warped by $f_{inter}$",
           "pose-induced flow $f(P_N)$", "render warped by $f(P_N)$", "initial / truth / refined")
# drawn in this order; the initial outline thicker, so that a refined pose that did not move
# (or a truth it lands on) leaves it visible underneath
OUTLINES = (("initial", (255, 60, 60), 3), ("truth", (255, 255, 255), 2), ("refined", (60, 255, 60), 1))
COMPLETE_MIN_VISIBLE = 0.95
OCCLUDED_VISIBLE = (0.3, 0.6)
TRUNCATED_MIN_OUTSIDE = 0.1
TRUNCATED_MIN_VISIBLE = 0.3  # enough of it left in the image to see what happened


# ----------------------------------------------------------------------------- picking samples


def outside_fraction(K: np.ndarray, pose: np.ndarray, points: np.ndarray, width: int = IMAGE_WIDTH,
                     height: int = IMAGE_HEIGHT) -> float:
    """Fraction of the model points (object frame, metres) that ``pose`` projects outside the
    image (pixel centres at integers, so the image spans [-0.5, W - 0.5) x [-0.5, H - 0.5)) or
    behind the camera."""
    cam = geo.transform_points(pose, points)
    front = cam[:, 2] > 1e-6
    uv = geo.project_points(K, cam[front])
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5)
    return 1.0 - float(inside.sum()) / len(points)


def sample_kind(visib: float, outside: float) -> str | None:
    """Which row a sample can fill (None: none of them)."""
    if outside >= TRUNCATED_MIN_OUTSIDE and visib >= TRUNCATED_MIN_VISIBLE:
        return "truncated"
    if outside == 0.0 and visib >= COMPLETE_MIN_VISIBLE:
        return "complete"
    if outside == 0.0 and OCCLUDED_VISIBLE[0] <= visib < OCCLUDED_VISIBLE[1]:
        return "occluded"
    return None


def pick_examples(data: dict[str, np.ndarray], overrides: dict[str, int] | None = None) -> dict[str, int]:
    """The first sample of each kind in benchmark order (``overrides`` win)."""
    picks = dict(overrides or {})
    for i in range(len(data["diameter"])):
        if all(k in picks for k in KINDS):
            break
        kind = sample_kind(float(data["visib_fract"][i]),
                           outside_fraction(data["K"][i].astype(np.float64), data["pose_gt"][i].astype(np.float64),
                                            data["points"][i].astype(np.float64)))
        if kind and kind not in picks:
            picks[kind] = i
    missing = [k for k in KINDS if k not in picks]
    if missing:
        raise ValueError(f"no {', '.join(missing)} sample in the benchmark: name one with --pick KIND=INDEX")
    return {k: picks[k] for k in KINDS}


# ----------------------------------------------------------------------------- the loop, step by step


@dataclass
class LoopTrace:
    poses: list[np.ndarray]  # P_1..P_N, 4x4 object-to-camera
    flows_inter: list[np.ndarray]  # per iteration (2, S/stride, S/stride), coarse pixels (u, v)


def trace_loop(model, prepared, iterations: int) -> LoopTrace:
    """One object through encoder and ``iterations`` steps exactly as
    ``RefinementLoop.iterate`` runs them, keeping every step's intermediate flow."""
    nchw = lambda a: np.ascontiguousarray(a.transpose(2, 0, 1)[None], dtype=np.float32)
    state = model.encode(nchw(prepared.target_crop), nchw(prepared.render_rgb),
                         prepared.render_geometry[None].astype(np.float32))
    stride = model.spec.flow_stride
    hc = model.spec.input_size // stride
    flow = np.zeros((1, 2, hc, hc), dtype=np.float32)
    pose = prepared.target.initial_pose.copy()
    trace = LoopTrace([], [])
    for _ in range(iterations):
        out = model.run_step(state, flow)
        state["hidden"] = out["hidden_out"]
        pose = geo.apply_pose_update(pose, out["rot6d"][0], out["trans_update"][0], prepared.K_crop)
        trace.poses.append(pose.copy())
        trace.flows_inter.append(out["flow_inter"][0].copy())
        if model.spec.shape_constraint:
            dense = geo.pose_to_flow(prepared.points_obj, prepared.mask, prepared.K_crop, pose)
            coarse, _ = geo.downsample_flow(dense, prepared.mask, stride)
            flow = coarse.transpose(2, 0, 1)[None].astype(np.float32)
        else:
            flow = out["flow_inter"].astype(np.float32)
    return trace


# ----------------------------------------------------------------------------- flow pictures


def upsample_flow(coarse: np.ndarray, stride: int) -> np.ndarray:
    """(2, h, w) flow in coarse pixels -> (h*stride, w*stride, 2) in full-resolution pixels
    (bilinear, half-pixel aligned like the stride x stride block average that made it)."""
    h, w = coarse.shape[1:]
    return np.stack([cv2.resize(c.astype(np.float32), (w * stride, h * stride), interpolation=cv2.INTER_LINEAR)
                     for c in coarse], axis=-1) * stride


def flow_to_rgb(flow: np.ndarray, mask: np.ndarray, max_magnitude: float) -> np.ndarray:
    """(H, W, 2) flow -> (H, W, 3) uint8: hue = direction, saturation = length / max_magnitude
    (white = no motion), black off the mask."""
    magnitude, angle = cv2.cartToPolar(flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32),
                                       angleInDegrees=True)
    hsv = np.empty(flow.shape[:2] + (3,), dtype=np.uint8)
    hsv[..., 0] = (angle / 2).astype(np.uint8) % 180  # OpenCV's 8-bit hue is 0-179
    hsv[..., 1] = np.clip(255 * magnitude / max(max_magnitude, 1e-6), 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[~mask] = 0
    return rgb


def extend_flow(flow: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``flow`` with every pixel off ``mask`` given the flow of its nearest mask pixel, so that
    :func:`invert_flow` can start anywhere (the object may move further than its own size)."""
    if mask.all() or not mask.any():
        return flow.astype(np.float32)
    _, (rows, cols) = distance_transform_edt(~mask, return_indices=True)
    return flow[rows, cols].astype(np.float32)


def invert_flow(flow: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Backward offsets b(v) with v + b(v) = u and u + flow(u) = v, i.e. b(v) = -flow(v + b(v)),
    solved by fixed-point iteration from b = -flow (converges where the flow changes by less
    than one pixel per pixel, as rigid-motion flows at these scales do; ``flow`` should be
    defined everywhere, see :func:`extend_flow`)."""
    h, w = flow.shape[:2]
    grid = geo.pixel_grid(h, w).astype(np.float32)
    flow = flow.astype(np.float32)
    back = -flow
    for _ in range(iterations):
        at = cv2.remap(flow, grid[..., 0] + back[..., 0], grid[..., 1] + back[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
        back = -at
    return back


def warp_render(render: np.ndarray, mask: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The target as the render moved by ``flow`` predicts it: (H, W, 3) uint8 and the (H, W)
    pixels that some render pixel lands on (black elsewhere).  Only the flow on ``mask``
    matters: it is extended off the mask before the inversion."""
    h, w = mask.shape
    grid = geo.pixel_grid(h, w).astype(np.float32)
    back = invert_flow(extend_flow(flow, mask))
    map_x, map_y = grid[..., 0] + back[..., 0], grid[..., 1] + back[..., 1]
    warped = cv2.remap(render, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    valid = cv2.remap(mask.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=0) > 0.5
    warped[~valid] = 0
    return warped, valid


def outline_panel(target_crop: np.ndarray, K_crop: np.ndarray, mesh, poses: dict[str, np.ndarray],
                  scale: int = 3) -> np.ndarray:
    """The target crop enlarged ``scale`` times with the mesh's outline at each pose."""
    size = target_crop.shape[0] * scale
    big = cv2.resize(target_crop, (size, size), interpolation=cv2.INTER_LINEAR)
    # pixel centres: crop pixel j (centre j) becomes scale * (j + 0.5) - 0.5 in the enlarged image
    enlarge = np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5], [0, 0, 1.0]])
    for name, colour, thickness in OUTLINES:
        big = draw_outlines(big, enlarge @ K_crop, mesh, [(poses[name], colour)], thickness=thickness)
    return big


# ----------------------------------------------------------------------------- the figure


def figure_rows(model, data: dict[str, np.ndarray], picks: dict[str, int], iterations: int) -> list[dict]:
    """Every panel of every row, plus the numbers the row's label shows."""
    # the figure shows the network's own loop, so the pose head's readout whatever the manifest names
    pipeline = RefinementLoop(model, pose_readout="head")
    stride = model.spec.flow_stride
    rows = []
    for kind, i in picks.items():
        K_crop = data["K_crop"][i].astype(np.float64)
        pose0, gt = data["pose_init"][i].astype(np.float64), data["pose_gt"][i].astype(np.float64)
        points = data["points"][i].astype(np.float64)
        prepared = prepare_rendered(RefineTarget(str(int(data["shape_seed"][i])), pose0), K_crop, data["target"][i],
                                    data["source"][i], data["source_depth"][i])
        trace = trace_loop(model, prepared, iterations)
        results, _, _ = pipeline.iterate([prepared], iterations, return_trace=True)
        if not np.allclose(np.stack(results[0].trace), np.stack(trace.poses), atol=1e-6):
            raise RuntimeError("the figure's step-by-step loop disagrees with RefinementLoop.iterate")
        refined = trace.poses[-1]
        f_inter = upsample_flow(trace.flows_inter[-1], stride)
        f_pose = geo.pose_to_flow(prepared.points_obj, prepared.mask, K_crop, refined).astype(np.float32)
        mask = prepared.mask
        scale = max(float(np.linalg.norm(f_inter[mask], axis=-1).max(initial=0.0)),
                    float(np.linalg.norm(f_pose[mask], axis=-1).max(initial=0.0)), 1.0)
        diameter = float(data["diameter"][i])
        rows.append({
            "kind": kind, "index": int(i), "visib_fract": round(float(data["visib_fract"][i]), 3),
            "outside_fraction": round(outside_fraction(data["K"][i].astype(np.float64), gt, points), 3),
            "add_over_d_initial": round(metrics.add(pose0, gt, points) / diameter, 4),
            "add_over_d_refined": round(metrics.add(refined, gt, points) / diameter, 4),
            "rotation_error_deg_initial": round(geo.rotation_angle_deg(pose0[:3, :3], gt[:3, :3]), 2),
            "rotation_error_deg_refined": round(geo.rotation_angle_deg(refined[:3, :3], gt[:3, :3]), 2),
            "flow_colour_scale_px": round(scale, 2), "iterations": iterations,
            "panels": [data["target"][i], data["source"][i], flow_to_rgb(f_inter, mask, scale),
                       warp_render(data["source"][i], mask, f_inter)[0], flow_to_rgb(f_pose, mask, scale),
                       warp_render(data["source"][i], mask, f_pose)[0],
                       outline_panel(data["target"][i], K_crop, make_shape(int(data["shape_seed"][i])),
                                     {"truth": gt, "initial": pose0, "refined": refined})],
        })
    return rows


def draw_figure(rows: Sequence[dict], path: Path) -> Path:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(len(rows), len(COLUMNS), figsize=(1.9 * len(COLUMNS), 2.1 * len(rows)), dpi=130,
                             squeeze=False)
    for r, row in enumerate(rows):
        for c, panel in enumerate(row["panels"]):
            ax = axes[r][c]
            ax.imshow(panel, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(COLUMNS[c], fontsize=8)
        axes[r][0].set_ylabel(f"{row['kind']} (#{row['index']})\nvisible {row['visib_fract']:.2f}, "
                              f"outside {row['outside_fraction']:.2f}", fontsize=7)
        axes[r][-1].set_xlabel(f"ADD/d {row['add_over_d_initial']:.3f} → {row['add_over_d_refined']:.3f} "
                               f"(N={row['iterations']})", fontsize=7)
        axes[r][2].set_xlabel(f"colour scale {row['flow_colour_scale_px']:.1f} px", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def make_figure(model_dir: str | Path, data_dir: str | Path, out: Path, iterations: int = 0, threads: int = 2,
                overrides: dict[str, int] | None = None, command: str = "") -> list[dict]:
    """Write the figure and ``<out>.json`` (which samples, their errors); returns the rows
    without their panels."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")  # outline drawing needs no GL, meshes may
    model = OnnxRefinerModel(model_dir, intra_op_threads=threads)
    data = load_benchmark(data_dir)
    picks = pick_examples(data, overrides)
    rows = figure_rows(model, data, picks, iterations or model.spec.default_iterations)
    draw_figure(rows, out)
    summary = [{k: v for k, v in row.items() if k != "panels"} for row in rows]
    out.with_suffix(".json").write_text(json.dumps({"model": str(model_dir), "data": str(data_dir), "command": command,
                                                    "rows": summary}, indent=1) + "\n")
    return summary


def parse_picks(items: Sequence[str]) -> dict[str, int]:
    picks = {}
    for item in items:
        kind, sep, index = item.partition("=")
        if not sep or kind not in KINDS or not index.isdigit():
            raise ValueError(f"--pick wants KIND=INDEX with KIND one of {KINDS}, got {item!r}")
        picks[kind] = int(index)
    return picks


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_export.figures", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="models/gmflow-small", help="exported model folder")
    parser.add_argument("--data", default="data/synth-v1", help="benchmark shard folder")
    parser.add_argument("--out", type=Path, default=Path("docs/results/paper/qualitative.png"))
    parser.add_argument("--iterations", type=int, default=0, help="N (default: the model's)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--pick", action="append", default=[], metavar="KIND=INDEX",
                        help="use this benchmark sample for a row (complete, occluded, truncated)")
    args = parser.parse_args(argv)
    command = "python -m model_export.figures " + shlex.join(argv if argv is not None else sys.argv[1:])
    rows = make_figure(args.model, args.data, args.out, args.iterations, args.threads, parse_picks(args.pick), command)
    for row in rows:
        print(f"{row['kind']:9s} #{row['index']:4d} visible {row['visib_fract']:.2f} "
              f"outside {row['outside_fraction']:.2f} "
              f"ADD/d {row['add_over_d_initial']:.3f} -> {row['add_over_d_refined']:.3f}")
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
