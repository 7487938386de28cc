"""Two test-time ideas for the depth error, measured on synth-v1 (docs/model.md, "Against the goal").

1. ``--probe hypotheses``: is the network's depth error noise that averaging removes?  At each
   render-and-refine pass after the first, refine K starts instead of one, in one batch, and
   average the K refined poses (log-depth, image-plane position x/z, y/z, rotation mean):
   ``depth3`` slides the start along its viewing ray by x0.97 / x1 / x1.03, ``crop3`` crops at
   1.1 / 1.2 / 1.3 times the projected box (the training range), ``mix5`` mixes both.  If the
   errors of the starts were independent, averaging three would cut them by ~1/sqrt(3).
2. ``--probe translation``: the classical polish with the rotation held at the network's and
   only the translation fitted to the DIS matches (a linear 3-unknown least squares in RANSAC
   over 2-match samples), for the occluded objects whose few matches the full 6-DoF PnP fits
   poorly; unguarded, guarded by the polish's NCC, and only where the polish's own guard
   refused.

Both start from the service's passes (``another_pass``) with the shipped model, and print
ADD-0.1d recall by visibility bin and the median |log depth error|.

    .venv/bin/python -m research.probes.occluded_depth_probes --probe hypotheses
    .venv/bin/python -m research.probes.occluded_depth_probes --probe translation
"""

from __future__ import annotations

import argparse
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from model_export.evaluation.objects import BenchmarkObjects, ProceduralObjects
from model_export.evaluation.report import VISIBILITY_BINS
from model_export.evaluation.shards import ShardArrays, load_benchmark
from service import geometry as geo
from service import metrics
from service.classical import ClassicalRefiner, RigidObject, polish_config
from service.errors import InvalidArgument
from service.model import OnnxRefinerModel
from service.pipeline import PreparedObject, RefinementPipeline, RefineTarget, prepare_rendered
from service.rendering import FIXED_LIGHTING, Renderer, RendererPool, SceneItem

STEPS = 4


def slid(pose: np.ndarray, factor: float) -> np.ndarray:
    """``pose`` moved along its viewing ray to ``factor`` times its depth (same image position)."""
    out = pose.copy()
    out[:3, 3] *= factor
    return out


# start pose -> the (start pose, crop scale) pairs refined from it
HYPOTHESES: dict[str, Callable[[np.ndarray], list[tuple[np.ndarray, float]]]] = {
    "depth3": lambda p: [(slid(p, f), 1.2) for f in (0.97, 1.0, 1.03)],
    "crop3": lambda p: [(p, s) for s in (1.1, 1.2, 1.3)],
    "mix5": lambda p: [(p, 1.2), (slid(p, 0.97), 1.15), (slid(p, 1.03), 1.25), (slid(p, 0.985), 1.3),
                       (slid(p, 1.015), 1.1)],
}


def mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    """Average in the pose update's own coordinates: log-depth, x/z and y/z, rotation (chordal mean)."""
    t = np.array([p[:3, 3] for p in poses])
    z = np.exp(np.log(t[:, 2]).mean())
    rotation = Rotation.from_matrix(np.array([p[:3, :3] for p in poses])).mean().as_matrix()
    return geo.make_pose(rotation, [(t[:, 0] / t[:, 2]).mean() * z, (t[:, 1] / t[:, 2]).mean() * z, z])


class Passes:
    """The service's pipeline on the benchmark's full images, with a crop scale per start."""

    def __init__(self, model_dir: str, threads: int, data: dict) -> None:
        self.data = data
        self.model = OnnxRefinerModel(model_dir, intra_op_threads=threads)
        self.catalog = BenchmarkObjects(ProceduralObjects())
        size = self.model.spec.input_size
        self.pipeline = RefinementPipeline(self.model, catalog=self.catalog, renderers=RendererPool(size, size))
        self.images = ShardArrays("the probes")
        self.images.attach(data)

    def object_id(self, i: int) -> str:
        return self.catalog.register(int(self.data["shape_seed"][i]), self.data["points"][i], self.data["diameter"][i])

    def first(self, i: int) -> np.ndarray:
        """Pass 1 on the benchmark's stored crop and render."""
        d = self.data
        prepared = prepare_rendered(RefineTarget(self.object_id(i), d["pose_init"][i].astype(np.float64)),
                                    d["K_crop"][i].astype(np.float64), d["target"][i], d["source"][i],
                                    d["source_depth"][i])
        return self.pipeline.iterate([prepared], STEPS)[0][0].pose

    def refine_from(self, i: int, starts: list[tuple[np.ndarray, float]]) -> list[np.ndarray]:
        """One pass from each (pose, crop scale), all in one batch; a start that projects out of
        the image is dropped (and with none left the first start is returned)."""
        prepared = [p for p in (self._prepare(i, pose, scale) for pose, scale in starts) if p is not None]
        if not prepared:
            return [starts[0][0]]
        return [r.pose for r in self.pipeline.iterate(prepared, STEPS)[0]]

    def _prepare(self, i: int, pose: np.ndarray, scale: float) -> PreparedObject | None:
        oid = self.object_id(i)
        obj = self.catalog.get(oid)
        size = self.model.spec.input_size
        crop = geo.compute_crop(self.data["K"][i].astype(np.float64), pose, obj.points, size, scale=scale)
        rendered = self.pipeline.renderers.get().render([SceneItem(oid, obj.mesh, pose)], crop.K_crop, size, size,
                                                        lighting=FIXED_LIGHTING)
        try:
            return prepare_rendered(RefineTarget(oid, pose), crop.K_crop, geo.warp_to_crop(self.images[i], crop),
                                    rendered.rgb, rendered.depth)
        except InvalidArgument:
            return None


def fit_translation(object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, pose: np.ndarray,
                    rng: np.random.Generator, threshold_px: float = 2.0, rounds: int = 100) -> tuple[np.ndarray, int]:
    """The translation change d (rotation fixed) that best maps the matches: for a camera-frame
    point Y and its match (u, v), f_x (Y_x + d_x) = (u - c_x)(Y_z + d_z) (and likewise in y),
    linear in d.  RANSAC over 2-match samples, then least squares on the inliers."""
    y = object_points @ pose[:3, :3].T + pose[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    du, dv = image_points[:, 0] - cx, image_points[:, 1] - cy
    a = np.zeros((len(y), 2, 3))
    a[:, 0, 0], a[:, 0, 2], a[:, 1, 1], a[:, 1, 2] = fx, -du, fy, -dv
    b = np.stack([du * y[:, 2] - fx * y[:, 0], dv * y[:, 2] - fy * y[:, 1]], axis=1)

    def solve(idx: np.ndarray) -> np.ndarray:
        return np.linalg.lstsq(a[idx].reshape(-1, 3), b[idx].ravel(), rcond=None)[0]

    def inliers(d: np.ndarray) -> np.ndarray:
        moved = y + d
        uv = np.stack([fx * moved[:, 0] / moved[:, 2] + cx, fy * moved[:, 1] / moved[:, 2] + cy], axis=1)
        return np.linalg.norm(uv - image_points, axis=1) < threshold_px

    best = np.zeros(3)
    best_in = inliers(best)
    for _ in range(rounds):
        d = solve(rng.choice(len(y), 2, replace=False))
        found = inliers(d)
        if found.sum() > best_in.sum():
            best, best_in = d, found
    for _ in range(3):
        if best_in.sum() < 3:
            break
        best = solve(np.nonzero(best_in)[0])
        best_in = inliers(best)
    out = pose.copy()
    out[:3, 3] += best
    return out, int(best_in.sum())


def translation_polish(refiner: ClassicalRefiner, image: np.ndarray, K: np.ndarray, obj: RigidObject,
                       pose: np.ndarray, rng: np.random.Generator, guarded: bool, iterations: int = 2) -> np.ndarray:
    cfg = refiner.config
    for _ in range(iterations):
        view = refiner._look(image, K, obj, pose)
        object_points, image_points = refiner._matches(view)
        if len(object_points) < cfg.min_matches:
            break
        new, count = fit_translation(object_points, image_points, view.K_crop, pose, rng)
        if count < cfg.min_inliers or np.linalg.norm(new[:3, 3] - pose[:3, 3]) > cfg.max_step_diameters * obj.diameter:
            break
        if guarded and refiner._look(image, K, obj, new).alignment < view.alignment:
            break
        pose = new
    return pose


def report(data: dict, index: list[int], poses: dict[str, list[np.ndarray]]) -> None:
    visib = data["visib_fract"][index]
    for name, column in poses.items():
        gt = [data["pose_gt"][i].astype(np.float64) for i in index]
        hits = np.array([metrics.add(p, g, data["points"][i].astype(np.float64)) < 0.1 * data["diameter"][i]
                         for p, g, i in zip(column, gt, index)])
        depth = np.array([abs(np.log(p[2, 3] / g[2, 3])) for p, g in zip(column, gt)])
        cells = [f"all {100 * hits.mean():5.1f}"]
        for bin_name, lo, hi in VISIBILITY_BINS:
            inside = (visib >= lo) & (visib < hi)
            cells.append(f"{bin_name} {100 * hits[inside].mean():5.1f}")
        print(f"{name:22s} " + "  ".join(cells) + f"  median |log depth error| {np.median(depth):.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--probe", choices=("hypotheses", "translation"), required=True)
    parser.add_argument("--model", default="models/gmflow-small")
    parser.add_argument("--data", default="data/synth-v1")
    parser.add_argument("--limit", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    data = load_benchmark(args.data, args.limit)
    passes = Passes(args.model, args.threads, data)
    index = list(range(len(data["diameter"])))
    poses: dict[str, list[np.ndarray]] = {}
    rng = np.random.default_rng(0)
    if args.probe == "translation":
        cfg = polish_config()
        refiner = ClassicalRefiner(None, Renderer(cfg.crop_size, cfg.crop_size), config=cfg)
    for i in tqdm(index):
        pose = passes.first(i)
        for _ in range(2):  # passes 2 and 3, one start each (the service's)
            pose = passes.refine_from(i, [(pose, passes.model.spec.crop_scale)])[0]
        poses.setdefault("3 passes", []).append(pose)
        if args.probe == "hypotheses":
            for name, starts in HYPOTHESES.items():
                averaged = passes.first(i)
                for _ in range(2):
                    averaged = mean_pose(passes.refine_from(i, starts(averaged)))
                poses.setdefault(f"3 passes, {name}", []).append(averaged)
        else:
            image, K = passes.images[i], data["K"][i].astype(np.float64)
            oid = passes.object_id(i)
            model = passes.catalog.get(oid)
            obj = RigidObject(key=oid, mesh=model.mesh, points=model.points, diameter=float(data["diameter"][i]))
            polished, info = refiner.refine_object(image, K, obj, pose, 2)
            translated = translation_polish(refiner, image, K, obj, pose, rng, guarded=False)
            poses.setdefault("+ polish 2", []).append(polished)
            poses.setdefault("+ translation 2", []).append(translated)
            poses.setdefault("+ translation 2, NCC", []).append(
                translation_polish(refiner, image, K, obj, pose, rng, guarded=True))
            poses.setdefault("+ polish, else transl.", []).append(translated if info.kept_initial else polished)
    report(data, index, poses)


if __name__ == "__main__":
    main()
