"""``python -m model_export.evaluate`` / ``gmflow eval``: refine a benchmark and report recall.

Runs a refiner over ``synth-v1`` (shards written by ``model_export.synth --split synth-v1``)
and reports, for the initial poses and for the refined poses at N = 1, 2, 4, 8:

- ADD recall at 0.05 d and 0.1 d, overall, by visible-fraction bin (>= 0.7, 0.4-0.7, < 0.4)
  and averaged over objects (synth-v1's procedural objects have no symmetric appearance, so
  ADD(-S) is ADD for all of them; BOP objects with symmetries would use ADD-S);
- BOP's AR_VSD, AR_MSSD, AR_MSPD and their mean AR (bop_toolkit thresholds), at the default
  N: VSD where the set stores the scene depth (synth-v1 and the sweep sets do, and BOP shards
  converted from a dataset with ``depth/``), from depth renders of the object's mesh (synth
  sets rebuild it from its seed; BOP sets read ``--meshes``, the dataset's models folder);
- for objects with symmetries (BOP shards carry them), ADD-S instead of ADD and symmetric
  MSSD/MSPD;
- the error budget: the median translation error per camera axis (x, y, depth z) in object
  diameters, and the ADD-0.1d recall the same poses would reach with the true depth (each
  translation slid along its viewing ray to the ground truth's z). RGB-only refiners see
  depth only as the object's scale in the crop, so this is where they fail first;
- the score's AUROC for separating correct (ADD < 0.1 d) from wrong refinements;
- the time per refinement.

The refiners:

- ``gmflow`` with ``--backend onnx`` (default): the service's own loop
  (``service.pipeline.RefinementPipeline.iterate``) on the exported model folder, fed the
  benchmark's crops and renders (the same crop and render the service computes, see
  ``model_export.synth``), in batches;
- ``gmflow`` with ``--passes P`` (onnx): P render-and-refine passes, each of the default N
  steps; passes after the first crop and render at the last refined pose from the set's full
  images, through the service's ``RefinementPipeline.another_pass``.  The report's columns are
  then the passes (``pass=1`` is the plain single-render result) instead of N;
- ``gmflow`` with ``--polish K`` (onnx): after the passes, K iterations of the service's
  classical polish (``RefinementPipeline.polish``, DIS flow + PnP on the full image), reported
  as one more column, ``polish=K``;
- ``gmflow`` with ``--backend torch``: the PyTorch model of a checkpoint;
- ``classical``: OpenCV render-and-compare (DIS flow + PnP, ``service.classical``), alone;
- ``init``: the initial poses, unchanged.

Writes ``<out>/report.json``, ``<out>/report.md`` and a BOP results CSV.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Protocol

import numpy as np

from model_export.synth import SCENE_DEPTH_KEY, decode_scene_depth
from service import metrics
from service.geometry import rotation_angle_deg
from service.pipeline import RefineTarget, prepare_rendered
from service.readout import READOUTS

VISIBILITY_BINS = (("visib>=0.7", 0.7, 1.01), ("visib 0.4-0.7", 0.4, 0.7), ("visib<0.4", 0.0, 0.4))
EVAL_KEYS = ("target", "source", "source_depth", "K_crop", "K", "pose_init", "pose_gt", "points", "diameter",
             "visib_fract", "shape_seed")
OPTIONAL_EVAL_KEYS = ("symmetries", "bop_obj_id")  # loaded when the first shard has them; the scene depth
# and the full images are read one shard at a time (ShardArrays)
VSD_DELTA_M = 0.015  # BOP19's visibility tolerance


@dataclass
class EvalConfig:
    data: str = "data/synth-v1"
    model: str = "models/gmflow-small"
    method: str = "gmflow"  # gmflow | classical | init
    backend: str = "onnx"  # onnx | torch (gmflow only)
    checkpoint: str = ""  # torch backend: default <model>/checkpoint.pt
    iterations: tuple[int, ...] = (1, 2, 4, 8)
    default_iterations: int = 4  # the N that the headline, BOP metrics and AUROC use
    batch_size: int = 8
    limit: int = 0  # 0 = every sample
    threads: int = 2
    out: str = ""  # default: <model>/eval-<data name>[-<method>]
    name: str = ""  # label in the report
    meshes: str = ""  # BOP sets: the dataset's models folder (VSD, exact symmetries); synth sets need none
    passes: int = 1  # gmflow/onnx: render-and-refine passes of default_iterations steps each
    polish: int = 0  # gmflow/onnx: classical polish iterations after the last pass
    pose_readout: str = ""  # gmflow/onnx: service.readout.READOUTS; empty = the model manifest's

    @property
    def full_image_passes(self) -> bool:
        """Whether the refiner works pass by pass on the full images (passes or polish)."""
        return self.passes > 1 or self.polish > 0

    def columns(self) -> dict[str, int]:
        """Report column -> index into each sample's trail of poses (0 = the initial pose)."""
        if self.full_image_passes:
            polish = {f"polish={self.polish}": self.passes + 1} if self.polish else {}
            return {"init": 0, **{f"pass={p}": p for p in range(1, self.passes + 1)}, **polish}
        return {"init": 0, **{f"N={k}": k for k in self.iterations}}

    @property
    def default_column(self) -> str:
        """The column that the headline, BOP metrics and AUROC use."""
        if self.polish:
            return f"polish={self.polish}"
        return f"pass={self.passes}" if self.passes > 1 else f"N={self.default_iterations}"


class BatchRefiner(Protocol):
    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        """Returns the poses after each of ``iterations`` steps, each (B, 4, 4), and scores (B,)."""


class OnnxGMFlow:
    """The service's ONNX loop on benchmark crops."""

    def __init__(self, model_dir: str, threads: int, pose_readout: str = "") -> None:
        from service.model import OnnxRefinerModel  # noqa: PLC0415
        from service.pipeline import RefinementPipeline  # noqa: PLC0415

        self.model = OnnxRefinerModel(model_dir, intra_op_threads=threads)
        # Crops and renders come with the benchmark: no catalog or renderer needed.
        self.pipeline = RefinementPipeline(self.model, catalog=None, renderers=None, pose_readout=pose_readout or None)

    def object_id(self, batch: dict[str, np.ndarray], i: int) -> str:
        return str(int(batch["shape_seed"][i]))

    def prepared(self, batch: dict[str, np.ndarray]) -> list:
        """The batch's stored crops and renders as the pipeline's per-request objects."""
        return [prepare_rendered(RefineTarget(self.object_id(batch, i), batch["pose_init"][i].astype(np.float64)),
                                 batch["K_crop"][i].astype(np.float64), batch["target"][i], batch["source"][i],
                                 batch["source_depth"][i])
                for i in range(len(batch["diameter"]))]

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        results, _, _ = self.pipeline.iterate(self.prepared(batch), iterations, return_trace=True)
        poses = [np.stack([r.trace[k] for r in results]) for k in range(iterations)]
        return poses, np.array([r.score for r in results])


class ShardArrays:
    """One per-sample array of a benchmark's shards that is too large to keep for every sample
    (the full camera ``image``, ~550 MB for synth-v1; the ``scene_depth``, ~370 MB), by global
    sample index, one shard in memory at a time."""

    def __init__(self, user: str, key: str = "image") -> None:
        self.user = user  # who needs them, for the error message
        self.key = key
        self._locations: list[tuple[str, int]] = []  # global sample index -> (shard path, index in shard)
        self._loaded: tuple[str, np.ndarray] | None = None

    def attach(self, data: dict[str, np.ndarray]) -> None:
        self._locations = []
        for path in data["_shards"]:
            with np.load(str(path)) as shard:
                if self.key not in shard.files:
                    raise ValueError(f"{path} has no full-image data {self.key!r}: {self.user} needs shards written "
                                     "with full images (python -m model_export.synth --split synth-v1)")
                count = len(shard["diameter"])
            self._locations += [(str(path), i) for i in range(count)]

    def __getitem__(self, index: int) -> np.ndarray:
        if not self._locations:
            raise RuntimeError("call attach(data) first")
        path, local = self._locations[index]
        if self._loaded is None or self._loaded[0] != path:
            with np.load(path) as shard:
                self._loaded = (path, shard[self.key])
        return self._loaded[1][local]


def probe_parser(doc: str) -> argparse.ArgumentParser:
    """The flags every ``scripts/*_probe.py`` shares (model, benchmark shards, N, first samples
    only, ORT threads); the description is the first line of ``doc``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--limit", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    return parser


def visibility_masks(visib_fract: np.ndarray) -> dict[str, np.ndarray]:
    """"all" and then one (n,) bool mask per VISIBILITY_BINS entry, in that order."""
    masks = {"all": np.ones(len(visib_fract), bool)}
    masks.update({name: (visib_fract >= lo) & (visib_fract < hi) for name, lo, hi in VISIBILITY_BINS})
    return masks


def recall_table(correct: dict[str, np.ndarray], visib_fract: np.ndarray, label_width: int) -> list[str]:
    """Lines of a recall table for the probes: one row per ``correct`` entry ((n,) bool per
    variant, in its order), columns all and VISIBILITY_BINS, percent ('-' for an empty bin)."""
    masks = list(visibility_masks(visib_fract).items())
    lines = [f"{'':{label_width}s}" + "".join(f"{name:>14s}" for name, _ in masks),
             f"{'samples':{label_width}s}" + "".join(f"{int(m.sum()):14d}" for _, m in masks)]
    for variant, ok in correct.items():
        lines.append(f"{variant:{label_width}s}"
                     + "".join(f"{100 * ok[m].mean():14.1f}" if m.any() else f"{'-':>14s}" for _, m in masks))
    return lines


def has_scene_depth(data: dict[str, np.ndarray]) -> bool:
    """Whether the benchmark's shards store the scene depth (VSD needs it), from the first one."""
    with np.load(str(data["_shards"][0])) as shard:
        return SCENE_DEPTH_KEY in shard.files


class BenchmarkObjects:
    """The pipeline's catalog interface (``get(object_id)``) over a benchmark's objects: the mesh
    from the object source, the crop points from the benchmark's samples."""

    def __init__(self, objects: "ProceduralObjects | CatalogObjects") -> None:
        self.objects = objects
        self._models: dict[str, SimpleNamespace] = {}

    def register(self, object_id: int, points: np.ndarray, diameter: float) -> str:
        key = str(object_id)
        if key not in self._models:
            mesh = self.objects.mesh(object_id)
            lo, hi = mesh.bounds
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            self._models[key] = SimpleNamespace(mesh=mesh, points=points, bbox_corners=corners,
                                                info=SimpleNamespace(diameter=float(diameter)))
        return key

    def get(self, object_id: str) -> SimpleNamespace:
        return self._models[object_id]


class OnnxGMFlowPasses(OnnxGMFlow):
    """The service's multi-pass refinement: pass 1 on the benchmark's crop and render (as
    :class:`OnnxGMFlow`), then ``another_pass`` from the full image, then (``polish`` > 0) the
    classical polish.  ``refine`` returns the pose after each pass (each of ``steps``
    iterations) and after the polish instead of after each iteration."""

    def __init__(self, model_dir: str, threads: int, steps: int, objects: "ProceduralObjects | CatalogObjects",
                 polish: int = 0, pose_readout: str = "") -> None:
        from service.rendering import RendererPool  # noqa: PLC0415

        super().__init__(model_dir, threads, pose_readout)
        self.steps = steps
        self.polish_iterations = polish
        self.pipeline.catalog = self.catalog = BenchmarkObjects(objects)
        self.pipeline.renderers = RendererPool(self.model.spec.input_size, self.model.spec.input_size)
        self.images = ShardArrays("--passes")

    def attach(self, data: dict[str, np.ndarray]) -> None:
        self.images.attach(data)

    def object_id(self, batch: dict[str, np.ndarray], i: int) -> str:
        return self.catalog.register(int(batch["shape_seed"][i]), batch["points"][i], batch["diameter"][i])

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        """``iterations`` = the columns after the initial pose: the passes, then the polish."""
        passes = iterations - (1 if self.polish_iterations else 0)
        results, _, _ = self.pipeline.iterate(self.prepared(batch), self.steps)
        per_pass = [np.stack([r.pose for r in results])]
        for _ in range(1, passes):
            for j, index in enumerate(batch["index"]):
                results[j] = self.pipeline.another_pass(self.images[int(index)], batch["K"][j].astype(np.float64),
                                                        [results[j]], self.steps)[0][0]
            per_pass.append(np.stack([r.pose for r in results]))
        if self.polish_iterations:
            for j, index in enumerate(batch["index"]):
                results[j] = self.pipeline.polish(self.images[int(index)], batch["K"][j].astype(np.float64),
                                                  [results[j]], self.polish_iterations)[0]
            per_pass.append(np.stack([r.pose for r in results]))
        return per_pass, np.array([r.score for r in results])

    def close(self) -> None:
        self.pipeline.renderers.close()
        self.pipeline.polish_renderers.close()


class TorchGMFlow:
    """The PyTorch model of a checkpoint (float32, eval mode); scores as the service computes them."""

    def __init__(self, checkpoint: str, threads: int) -> None:
        import torch  # noqa: PLC0415

        from model_export.train import model_from_checkpoint  # noqa: PLC0415

        torch.set_num_threads(threads)
        self.torch = torch
        self.model, _ = model_from_checkpoint(checkpoint)
        self.stride = 8

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        from service.pipeline import object_score  # noqa: PLC0415

        t = self.torch
        with t.no_grad():
            image = lambda k: t.from_numpy(batch[k]).permute(0, 3, 1, 2).float()
            out = self.model(image("target"), image("source"), t.from_numpy(batch["source_depth"]),
                             t.from_numpy(batch["K_crop"]).float(), t.from_numpy(batch["pose_init"]).float(), iterations)
        poses = [p.double().numpy() for p in out.poses]
        last_flow = out.flows_inter[-1].numpy()
        scores = []
        for i in range(len(batch["diameter"])):
            p = prepare_rendered(RefineTarget("", batch["pose_init"][i].astype(np.float64)),
                                 batch["K_crop"][i].astype(np.float64), batch["target"][i], batch["source"][i],
                                 batch["source_depth"][i])
            scores.append(object_score(p, poses[-1][i], last_flow[i])[0])
        return poses, np.array(scores)


class InitialPoses:
    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        pose = batch["pose_init"].astype(np.float64)
        return [pose] * iterations, np.zeros(len(pose))


def make_refiner(cfg: EvalConfig, objects: "ProceduralObjects | CatalogObjects | None" = None) -> BatchRefiner:
    if cfg.full_image_passes and (cfg.method != "gmflow" or cfg.backend != "onnx"):
        raise ValueError("--passes and --polish apply to --method gmflow --backend onnx (the service's loop) only")
    if cfg.pose_readout and (cfg.method != "gmflow" or cfg.backend != "onnx"):
        raise ValueError("--pose-readout applies to --method gmflow --backend onnx (the service's loop) only")
    if cfg.method == "init":
        return InitialPoses()
    if cfg.method == "classical":
        from model_export.classical import ShardClassicalRefiner  # noqa: PLC0415

        return ShardClassicalRefiner()
    if cfg.backend == "onnx" and cfg.full_image_passes:
        if objects is None:
            raise ValueError("--passes and --polish render the objects again: a BOP set needs --meshes "
                             "(its models folder)")
        return OnnxGMFlowPasses(cfg.model, cfg.threads, cfg.default_iterations, objects, cfg.polish, cfg.pose_readout)
    if cfg.backend == "onnx":
        return OnnxGMFlow(cfg.model, cfg.threads, cfg.pose_readout)
    if cfg.backend == "torch":
        return TorchGMFlow(cfg.checkpoint or str(Path(cfg.model) / "checkpoint.pt"), cfg.threads)
    raise ValueError(f"unknown backend {cfg.backend!r}")


def load_benchmark(folder: str | Path, limit: int = 0) -> dict[str, np.ndarray]:
    """Every shard of the folder, concatenated in shard order (only the keys evaluation needs)."""
    shards = sorted(Path(folder).glob("shard_*.npz"))
    if not shards:
        raise FileNotFoundError(f"no shard_*.npz in {folder} (python -m model_export.synth --split synth-v1 --out {folder})")
    with np.load(shards[0]) as z:
        keys = EVAL_KEYS + tuple(k for k in OPTIONAL_EVAL_KEYS if k in z.files)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for path in shards:
        with np.load(path) as z:
            for k in keys:
                parts[k].append(z[k])
    data = {k: np.concatenate(v) for k, v in parts.items()}
    if limit:
        data = {k: v[:limit] for k, v in data.items()}
    # the full images and the scene depth are large: ShardArrays reads them one shard at a time
    data["_shards"] = np.array([str(p) for p in shards])
    return data


# ----------------------------------------------------------------------------- objects, VSD


class ProceduralObjects:
    """Objects of synthetic sets: the mesh rebuilt from its seed (deterministic), no symmetries."""

    def __init__(self, max_meshes: int = 64) -> None:
        from model_export.shapes import ShapeCache  # noqa: PLC0415

        self.shapes = ShapeCache(max_meshes)

    def mesh(self, object_id: int) -> object:
        return self.shapes.get(object_id)

    def symmetries(self, object_id: int) -> list[np.ndarray]:
        return [np.eye(4)]


class CatalogObjects:
    """Objects of BOP sets: the dataset's models folder, symmetries at bop_toolkit's step."""

    def __init__(self, models_dir: str) -> None:
        from service.catalog import ObjectCatalog  # noqa: PLC0415

        self.catalog = ObjectCatalog(models_dir)

    def mesh(self, object_id: int) -> object:
        return self.catalog.get(str(object_id)).mesh

    def symmetries(self, object_id: int) -> list[np.ndarray]:
        return list(self.catalog.get(str(object_id)).symmetries)


def shard_symmetries(padded: np.ndarray) -> list[np.ndarray]:
    """A BOP shard's (M, 4, 4) training symmetries, identity padding removed (identity first)."""
    unique = np.unique(np.round(padded.astype(np.float64), 6), axis=0)
    rest = [t for t in unique if not np.allclose(t, np.eye(4))]
    return [np.eye(4)] + rest


class VsdScorer:
    """VSD of poses against a sample's scene depth (BOP19: delta 15 mm, tau 0.05-0.5 d), from
    depth renders of the object at the estimated and the true pose in the full image."""

    def __init__(self, objects: ProceduralObjects | CatalogObjects, width: int, height: int) -> None:
        from service.rendering import Renderer  # noqa: PLC0415

        self.objects = objects
        self.renderer = Renderer(width, height)

    def _depth(self, object_id: int, pose: np.ndarray, K: np.ndarray) -> np.ndarray:
        from service.rendering import SceneItem  # noqa: PLC0415

        item = SceneItem(object_id, self.objects.mesh(object_id), pose)
        return self.renderer.render([item], K, depth_only=True).depth

    def errors(self, object_id: int, poses: list[np.ndarray], pose_gt: np.ndarray, K: np.ndarray,
               scene_depth: np.ndarray, diameter: float) -> np.ndarray:
        """(len(poses), len(BOP_VSD_TAUS)) VSD errors; ``scene_depth`` in metres (0 = none)."""
        depth_gt = self._depth(object_id, pose_gt, K)
        taus = [t * diameter for t in metrics.BOP_VSD_TAUS]
        return np.array([metrics.vsd(self._depth(object_id, pose, K), depth_gt, scene_depth, VSD_DELTA_M, taus, K=K)
                         for pose in poses])

    def close(self) -> None:
        self.renderer.close()


def object_source(cfg: EvalConfig, data: dict[str, np.ndarray]) -> ProceduralObjects | CatalogObjects | None:
    """Where meshes and symmetries come from: ``--meshes`` if given, procedural shapes for
    synthetic sets, none for BOP sets without ``--meshes`` (no VSD then)."""
    if cfg.meshes:
        return CatalogObjects(cfg.meshes)
    return None if "bop_obj_id" in data else ProceduralObjects()


# ----------------------------------------------------------------------------- running


@dataclass
class SampleErrors:
    """Per-sample errors; index 0 of ``add`` is the initial pose, then one per iteration."""

    add: np.ndarray  # (S, 1 + N_max) metres
    rot_deg: np.ndarray  # (S, 1 + N_max)
    mssd: np.ndarray  # (S, 2) metres: initial, default N
    mspd: np.ndarray  # (S, 2) pixels: initial, default N
    score: np.ndarray  # (S,)
    diameter: np.ndarray
    visib: np.ndarray
    object_id: np.ndarray
    seconds: float = 0.0
    poses: np.ndarray = field(default=None)  # (S, 4, 4) at the default N
    vsd: np.ndarray | None = None  # (S, 2, len(BOP_VSD_TAUS)): initial, default N; None = no scene depth
    symmetric: np.ndarray | None = None  # (S,) bool: ADD-S was used
    vsd_note: str = ""  # why VSD is missing, when it is
    translation_err: np.ndarray | None = None  # (S, 1 + N_max, 3) metres: t - t_gt in the camera frame
    add_true_depth: np.ndarray | None = None  # (S, 1 + N_max) metres: ADD(-S) of with_true_depth(pose, gt)


def with_true_depth(pose: np.ndarray, pose_gt: np.ndarray) -> np.ndarray:
    """``pose`` with its translation slid along its own viewing ray to the ground truth's depth:
    the same image position and rotation, the depth error removed (the error-budget oracle)."""
    out = pose.copy()
    out[:3, 3] *= pose_gt[2, 3] / pose[2, 3]
    return out


def run(cfg: EvalConfig, progress: bool = True) -> SampleErrors:
    from tqdm import tqdm  # noqa: PLC0415

    data = load_benchmark(cfg.data, cfg.limit)
    n_max = max(cfg.columns().values())  # poses per sample after the initial one
    n = len(data["diameter"])
    objects = object_source(cfg, data)
    refiner = make_refiner(cfg, objects)
    if hasattr(refiner, "attach"):  # the refiners that work on the full images
        refiner.attach(data)
    add = np.zeros((n, 1 + n_max))
    rot = np.zeros((n, 1 + n_max))
    trans = np.zeros((n, 1 + n_max, 3))
    add_true_depth = np.zeros((n, 1 + n_max))
    mssd = np.zeros((n, 2))
    mspd = np.zeros((n, 2))
    scores = np.zeros(n)
    final = np.zeros((n, 4, 4))
    symmetric = np.zeros(n, dtype=bool)
    seconds = 0.0
    default_index = cfg.columns()[cfg.default_column]
    vsd_scorer, vsd, vsd_note, scene_depth = None, None, "", ShardArrays("VSD", SCENE_DEPTH_KEY)
    if not has_scene_depth(data):
        vsd_note = "the set stores no scene depth"
    elif objects is None:
        vsd_note = "a BOP set needs --meshes (its models folder) for VSD"
    else:
        scene_depth.attach(data)
        height, width = scene_depth[0].shape
        vsd_scorer = VsdScorer(objects, width, height)
        vsd = np.zeros((n, 2, len(metrics.BOP_VSD_TAUS)))
    for start in tqdm(range(0, n, cfg.batch_size), desc=f"eval {cfg.method}", disable=not progress):
        idx = np.arange(start, min(start + cfg.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k in EVAL_KEYS}
        batch["index"] = idx
        t0 = time.perf_counter()
        poses, batch_scores = refiner.refine(batch, n_max)
        seconds += time.perf_counter() - t0
        scores[idx] = batch_scores
        for j, i in enumerate(idx):
            gt = batch["pose_gt"][j].astype(np.float64)
            pts = batch["points"][j].astype(np.float64)
            K = batch["K"][j].astype(np.float64)
            object_id = int(data["shape_seed"][i])
            if objects is not None:
                syms = objects.symmetries(object_id)
            else:
                syms = shard_symmetries(data["symmetries"][i]) if "symmetries" in data else [np.eye(4)]
            symmetric[i] = len(syms) > 1
            trail = [batch["pose_init"][j].astype(np.float64)] + [p[j] for p in poses]
            for k, pose in enumerate(trail):
                add[i, k] = metrics.add_or_adds(pose, gt, pts, symmetric[i])
                rot[i, k] = rotation_angle_deg(pose[:3, :3], gt[:3, :3])
                trans[i, k] = pose[:3, 3] - gt[:3, 3]
                add_true_depth[i, k] = metrics.add_or_adds(with_true_depth(pose, gt), gt, pts, symmetric[i])
            final[i] = trail[default_index]
            ends = [trail[0], trail[default_index]]
            for c, pose in enumerate(ends):
                mssd[i, c] = metrics.mssd(pose, gt, pts, syms)
                mspd[i, c] = metrics.mspd(pose, gt, pts, K, syms)
            if vsd_scorer is not None:
                vsd[i] = vsd_scorer.errors(object_id, ends, gt, K, decode_scene_depth(scene_depth[i]),
                                           float(data["diameter"][i]))
    for owner in (refiner, vsd_scorer):  # the classical baseline and VSD own GL renderers
        if owner is not None and hasattr(owner, "close"):
            owner.close()
    return SampleErrors(add, rot, mssd, mspd, scores, data["diameter"].astype(np.float64),
                        data["visib_fract"].astype(np.float64), data["shape_seed"], seconds / max(n, 1), final,
                        vsd, symmetric, vsd_note, trans, add_true_depth)


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for ``positive`` (Mann-Whitney U / n_pos n_neg)."""
    from scipy.stats import rankdata  # noqa: PLC0415

    pos, neg = int(positive.sum()), int((~positive).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - pos * (pos + 1) / 2) / (pos * neg))


def summarize(err: SampleErrors, cfg: EvalConfig) -> dict:
    columns = cfg.columns()
    bins = visibility_masks(err.visib)
    table: dict[str, dict] = {}
    for thr in (0.05, 0.1):
        for bin_name, sel in bins.items():
            row = {}
            for col, k in columns.items():
                hits = err.add[sel, k] < thr * err.diameter[sel]
                row[col] = round(100 * float(hits.mean()), 2) if sel.any() else float("nan")
            table[f"ADD-{thr}d {bin_name}"] = row | {"count": int(sel.sum())}
    # per object: mean over objects of each object's recall (BOP-style "averaged over objects")
    per_object = {}
    for col, k in columns.items():
        recalls = [float((err.add[err.object_id == o, k] < 0.1 * err.diameter[err.object_id == o]).mean())
                   for o in np.unique(err.object_id)]
        per_object[col] = round(100 * float(np.mean(recalls)), 2)
    n_def = columns[cfg.default_column]
    correct = err.add[:, n_def] < 0.1 * err.diameter
    bop = {}
    for c, label in enumerate(("init", cfg.default_column)):
        ar = {
            "AR_MSSD": 100 * metrics.recall(err.mssd[:, c] / err.diameter, metrics.BOP_MSSD_THRESHOLDS),
            "AR_MSPD": 100 * metrics.recall(err.mspd[:, c], metrics.BOP_MSPD_THRESHOLDS),
        }
        if err.vsd is not None:  # bop_toolkit: the mean recall over every (tau, theta) pair
            ar["AR_VSD"] = 100 * float(np.mean([metrics.recall(err.vsd[:, c, t], metrics.BOP_VSD_THRESHOLDS)
                                                for t in range(err.vsd.shape[2])]))
            ar["AR"] = float(np.mean([ar["AR_VSD"], ar["AR_MSSD"], ar["AR_MSPD"]]))
        bop[label] = {k: round(v, 2) for k, v in ar.items()}
    return {
        "name": cfg.name or f"{cfg.method}" + (f"/{cfg.backend}" if cfg.method == "gmflow" else "")
        + (f" ({readout} readout)" if (readout := pose_readout_of(cfg)) not in ("", "head") else ""),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "samples": int(len(err.diameter)),
        "objects": int(len(np.unique(err.object_id))),
        "add_recall_pct": table,
        "add01_recall_per_object_mean_pct": per_object,
        "median_rotation_error_deg": {col: round(float(np.median(err.rot_deg[:, k])), 3) for col, k in columns.items()},
        "median_add_over_diameter": {col: round(float(np.median(err.add[:, k] / err.diameter)), 4)
                                     for col, k in columns.items()},
        "error_budget": error_budget(err, columns, bins),
        "bop": bop,
        "bop_note": "AR = mean(AR_VSD, AR_MSSD, AR_MSPD)" if err.vsd is not None else (err.vsd_note or "no VSD"),
        "symmetric_samples": int(err.symmetric.sum()) if err.symmetric is not None else 0,
        "score_auroc_add01": None if cfg.method != "gmflow" else round(auroc(err.score, correct), 4),
        "seconds_per_refinement": round(err.seconds, 5),
        "seconds_note": f"wall time of the refiner per sample at batch {cfg.batch_size}, {cfg.threads} threads, "
                        + (f"{cfg.passes} passes of N={cfg.default_iterations}"
                           + (f" and {cfg.polish} polish iterations" if cfg.polish else "")
                           + " (the first pass's crop and render excluded, the others' included)"
                           if cfg.full_image_passes else
                           f"N={max(cfg.iterations)} (crop and render excluded: see gmflow bench)"),
    }


def error_budget(err: SampleErrors, columns: dict[str, int], bins: dict[str, np.ndarray]) -> dict:
    """Where the ADD failures come from: per-axis median translation error (in diameters), how
    many failures have a depth error of 0.1 d or more, and the recall with the true depth."""
    if err.translation_err is None or err.add_true_depth is None:
        return {}
    true_depth = {}
    for bin_name, sel in bins.items():
        true_depth[f"ADD-0.1d {bin_name}"] = {
            col: round(100 * float((err.add_true_depth[sel, k] < 0.1 * err.diameter[sel]).mean()), 2)
            if sel.any() else float("nan") for col, k in columns.items()} | {"count": int(sel.sum())}
    axis_err = np.abs(err.translation_err) / err.diameter[:, None, None]  # (S, 1 + N_max, 3) in diameters
    failed = err.add >= 0.1 * err.diameter[:, None]  # (S, 1 + N_max)
    return {
        "median_translation_error_over_diameter": {
            col: dict(zip("xyz", (round(float(v), 4) for v in np.median(axis_err[:, k], axis=0))))
            for col, k in columns.items()},
        "failures": {col: int(failed[:, k].sum()) for col, k in columns.items()},
        "failures_with_depth_error_over_0.1d": {col: int((failed[:, k] & (axis_err[:, k, 2] >= 0.1)).sum())
                                                for col, k in columns.items()},
        "add_recall_with_true_depth_pct": true_depth,
    }


def markdown(report: dict) -> str:
    cols = list(next(iter(report["add_recall_pct"].values())).keys())
    lines = [f"# Evaluation: {report['name']} on {Path(report['config']['data']).name}", "",
             f"{report['samples']} samples, {report['objects']} objects. Command: `{report.get('command', '')}`", "",
             "| metric | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for metric, row in report["add_recall_pct"].items():
        lines.append(f"| {metric} | " + " | ".join(str(row[c]) for c in cols) + " |")
    po = report["add01_recall_per_object_mean_pct"]
    lines.append("| ADD-0.1d mean over objects | " + " | ".join(str(po.get(c, "")) for c in cols) + " |")
    rot = report["median_rotation_error_deg"]
    lines.append("| median rotation error (deg) | " + " | ".join(str(rot.get(c, "")) for c in cols) + " |")
    budget = report.get("error_budget") or {}
    if budget:
        trans = budget["median_translation_error_over_diameter"]
        lines.append("| median \\|Δx\\| / \\|Δy\\| / \\|Δz\\| (d) | " + " | ".join(
            " / ".join(f"{trans[c][a]:.3f}" for a in "xyz") if c in trans else "" for c in cols) + " |")
        fails, deep = budget["failures"], budget["failures_with_depth_error_over_0.1d"]
        lines.append("| ADD-0.1d failures (\\|Δz\\| ≥ 0.1 d among them) | " + " | ".join(
            f"{fails[c]} ({deep[c]})" if c in fails else "" for c in cols) + " |")
        for metric, row in budget["add_recall_with_true_depth_pct"].items():
            lines.append(f"| {metric}, true depth | " + " | ".join(str(row[c]) for c in cols) + " |")
    bop = "; ".join(f"{k}: " + ", ".join(f"{m} {v}" for m, v in row.items()) for k, row in report["bop"].items())
    lines += ["", f"BOP ({report['bop_note']}; {report['symmetric_samples']} samples of symmetric objects "
              f"scored with ADD-S): {bop}",
        f"Score AUROC (correct = ADD < 0.1 d at the default N): {report['score_auroc_add01']}",
        f"Time: {1e3 * report['seconds_per_refinement']:.1f} ms per refinement ({report['seconds_note']})", ""]
    return "\n".join(lines)


def write_bop_csv(path: Path, err: SampleErrors, scene_id: int = 0) -> None:
    """BOP19 results format: scene_id,im_id,obj_id,score,R,t,time (R row-major, t in mm)."""
    with open(path, "w") as f:
        f.write("scene_id,im_id,obj_id,score,R,t,time\n")
        for i, pose in enumerate(err.poses):
            r = " ".join(f"{v:.8f}" for v in pose[:3, :3].reshape(-1))
            t = " ".join(f"{1000 * v:.4f}" for v in pose[:3, 3])
            f.write(f"{scene_id},{i},{int(err.object_id[i])},{err.score[i]:.5f},{r},{t},{err.seconds:.5f}\n")


def pose_readout_of(cfg: EvalConfig) -> str:
    """The readout the service's loop uses in this evaluation ('' where there is no such loop)."""
    if cfg.method != "gmflow" or cfg.backend != "onnx":
        return ""
    if cfg.pose_readout:
        return cfg.pose_readout
    manifest = json.loads((Path(cfg.model) / "manifest.json").read_text())
    return str(manifest.get("pose_readout", "head"))


def evaluate(cfg: EvalConfig, progress: bool = True, command: str = "") -> dict:
    if cfg.default_iterations not in cfg.iterations:
        raise ValueError(f"--default-iterations {cfg.default_iterations} must be one of --iterations")
    err = run(cfg, progress)
    report = summarize(err, cfg)
    report["command"] = command
    suffix = "" if cfg.method == "gmflow" and cfg.backend == "onnx" else "-" + cfg.method + (
        f"-{cfg.backend}" if cfg.method == "gmflow" else "")
    suffix += f"-passes{cfg.passes}" if cfg.passes > 1 else ""
    suffix += f"-polish{cfg.polish}" if cfg.polish else ""
    suffix += f"-{cfg.pose_readout.replace('_', '-')}" if cfg.pose_readout else ""
    out = Path(cfg.out or Path(cfg.model) / f"eval-{Path(cfg.data).name}{suffix}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(markdown(report))
    write_bop_csv(out / "bop_results.csv", err)
    extra = {} if err.vsd is None else {"vsd": err.vsd}
    np.savez_compressed(out / "errors.npz", add=err.add, rot_deg=err.rot_deg, score=err.score,
                        diameter=err.diameter, visib=err.visib, object_id=err.object_id,
                        translation_err=err.translation_err, add_true_depth=err.add_true_depth, **extra)
    report["out"] = str(out)
    return report


def main(argv: list[str] | None = None) -> None:
    import sys  # noqa: PLC0415

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = EvalConfig()
    parser.add_argument("--data", default=defaults.data, help="benchmark shard folder (synth-v1)")
    parser.add_argument("--model", default=defaults.model, help="exported model folder")
    parser.add_argument("--method", choices=["gmflow", "classical", "init"], default=defaults.method)
    parser.add_argument("--backend", choices=["onnx", "torch"], default=defaults.backend)
    parser.add_argument("--checkpoint", default="", help="torch backend (default <model>/checkpoint.pt)")
    parser.add_argument("--iterations", default="1,2,4,8", help="comma-separated N to report")
    parser.add_argument("--default-iterations", type=int, default=defaults.default_iterations)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--limit", type=int, default=0, help="first N samples only (0 = all)")
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument("--out", default="", help="report folder (default <model>/eval-<data>)")
    parser.add_argument("--name", default="")
    parser.add_argument("--meshes", default="", help="BOP sets: the dataset's models folder (for VSD)")
    parser.add_argument("--passes", type=int, default=1,
                        help="render-and-refine passes of --default-iterations steps (gmflow/onnx; needs full images)")
    parser.add_argument("--polish", type=int, default=0,
                        help="classical polish iterations after the last pass (gmflow/onnx; needs full images)")
    parser.add_argument("--pose-readout", choices=READOUTS, default=None,
                        help="which pose each step reports (gmflow/onnx; default: the model manifest's pose_readout)")
    args = parser.parse_args(argv)
    cfg = EvalConfig(data=args.data, model=args.model, method=args.method, backend=args.backend,
                     checkpoint=args.checkpoint, iterations=tuple(int(x) for x in args.iterations.split(",")),
                     default_iterations=args.default_iterations, batch_size=args.batch_size, limit=args.limit,
                     threads=args.threads, out=args.out, name=args.name, meshes=args.meshes, passes=args.passes,
                     polish=args.polish, pose_readout=args.pose_readout or "")
    report = evaluate(cfg, command="python -m model_export.evaluate " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(markdown(report))
    print(f"wrote {report['out']}")


if __name__ == "__main__":
    main()
