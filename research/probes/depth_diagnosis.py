"""Why single-render refinement fails in depth, in three measurements (docs/accuracy.md, "Where the failures are").

1. Calibration: regress the true log-depth correction log(z_gt / z_0) on the one the model
   made after N steps, log(z_N / z_0).  A slope far from 1 would be a bias that rescaling the
   head's depth output could remove; a slope near 1 with a correlation well below 1 means the
   steps are right on average and noisy.
2. Restart on the same render: after N steps, reset the GRU's hidden state to the encoder's and
   run N more steps from the refined pose, twice.  If the render at the initial pose held the
   missing information, a fresh start on it would find it.
3. Flow fit: the pose that best explains the network's last intermediate flow (least squares
   on the render's coarse cells, from the head's pose).  If the head lost precision that the
   flow holds, the fit would be better in depth; if their depth errors move together, the
   flow itself is where the precision is lost.

    .venv/bin/python -m research.probes.depth_diagnosis --model models/gmflow-small --data data/synth-v1 --limit 200
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from model_export.evaluation.shards import load_benchmark
from service import geometry as geo
from service import metrics
from service.model import OnnxRefinerModel
from service.pipeline import PreparedObject, RefineTarget, prepare_rendered


def run_steps(model: OnnxRefinerModel, state: dict, prepared: PreparedObject, pose: np.ndarray,
              steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` iterations from ``pose`` (its pose-induced flow as the first query), batch 1.
    Returns the pose and the last intermediate flow (2, h, w)."""
    flow = prepared.projector.coarse_flow(pose).transpose(2, 0, 1)[None]
    for _ in range(steps):
        out = model.run_step(state, flow)
        state["hidden"] = out["hidden_out"]
        pose = geo.apply_pose_update(pose, out["rot6d"][0], out["trans_update"][0], prepared.K_crop)
        flow = prepared.projector.coarse_flow(pose).transpose(2, 0, 1)[None]
    return pose, out["flow_inter"][0]


def moved(pose: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``pose`` changed by x = (rotation vector (3), log-depth, Δ(x/z), Δ(y/z)), camera frame."""
    t = pose[:3, 3]
    z = t[2] * np.exp(x[3])
    return geo.make_pose(Rotation.from_rotvec(x[:3]).as_matrix() @ pose[:3, :3],
                         [(t[0] / t[2] + x[4]) * z, (t[1] / t[2] + x[5]) * z, z])


def fit_to_flow(prepared: PreparedObject, pose: np.ndarray, flow_inter: np.ndarray) -> np.ndarray:
    """The pose whose induced coarse flow best matches ``flow_inter`` (2, h, w), from ``pose``;
    cells weighted by the square root of their rendered pixel count."""
    projector = prepared.projector
    cells = projector.coarse_mask
    target = flow_inter.transpose(1, 2, 0)[cells].astype(np.float64)
    weight = np.sqrt(projector.count.reshape(cells.shape)[cells])[:, None]

    def residual(x: np.ndarray) -> np.ndarray:
        return ((projector.coarse_flow(moved(pose, x))[cells] - target) * weight).ravel()

    solution = least_squares(residual, np.zeros(6), x_scale=[0.05] * 3 + [0.02, 0.01, 0.01], diff_step=1e-4)
    return moved(pose, solution.x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="models/gmflow-small")
    parser.add_argument("--data", default="data/synth-v1")
    parser.add_argument("--limit", type=int, default=200)
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    data = load_benchmark(args.data, args.limit)
    model = OnnxRefinerModel(args.model, intra_op_threads=args.threads)
    predicted, true, hits, fit_hits, depth_errors = [], [], [], [], []
    for i in range(len(data["diameter"])):
        pose0, gt = data["pose_init"][i].astype(np.float64), data["pose_gt"][i].astype(np.float64)
        prepared = prepare_rendered(RefineTarget(str(int(data["shape_seed"][i])), pose0),
                                    data["K_crop"][i].astype(np.float64), data["target"][i], data["source"][i],
                                    data["source_depth"][i])
        nchw = lambda a: a[None].transpose(0, 3, 1, 2).astype(np.float32)
        state = model.encode(nchw(prepared.target_crop), nchw(prepared.render_rgb),
                             prepared.render_geometry[None].astype(np.float32))
        hidden0 = state["hidden"].copy()
        pose = pose0
        row = []
        for _ in range(3):  # the first run, then two restarts of the hidden state
            state["hidden"] = hidden0.copy()
            pose, flow_inter = run_steps(model, state, prepared, pose, args.steps)
            if not row:
                predicted.append(np.log(pose[2, 3] / pose0[2, 3]))
                true.append(np.log(gt[2, 3] / pose0[2, 3]))
                fitted = fit_to_flow(prepared, pose, flow_inter)
                fit_hits.append(metrics.add(fitted, gt, data["points"][i].astype(np.float64)) < 0.1 * data["diameter"][i])
                depth_errors.append((np.log(pose[2, 3] / gt[2, 3]), np.log(fitted[2, 3] / gt[2, 3])))
            row.append(metrics.add(pose, gt, data["points"][i].astype(np.float64)) < 0.1 * data["diameter"][i])
        hits.append(row)
    predicted, true, hits = np.array(predicted), np.array(true), np.array(hits)
    slope = float(predicted @ true / (predicted @ predicted))
    print(f"{len(true)} samples, N = {args.steps}")
    print(f"true log-depth correction on the predicted one: slope {slope:.3f}, "
          f"correlation {np.corrcoef(predicted, true)[0, 1]:.3f}")
    print("ADD-0.1d recall after the first run and after each restart on the same render: "
          + " -> ".join(f"{100 * h:.1f} %" for h in hits.mean(axis=0)))
    depth_errors = np.array(depth_errors)
    print(f"ADD-0.1d recall of the pose fitted to the last intermediate flow: {100 * np.mean(fit_hits):.1f} % "
          f"(the head's: {100 * hits[:, 0].mean():.1f} %); median |log-depth error| head "
          f"{np.median(np.abs(depth_errors[:, 0])):.4f}, fit {np.median(np.abs(depth_errors[:, 1])):.4f}; "
          f"correlation of their log-depth errors {np.corrcoef(depth_errors.T)[0, 1]:.3f}")


if __name__ == "__main__":
    main()
