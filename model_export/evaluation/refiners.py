"""The refiners evaluation runs over a benchmark's batches (:class:`BatchRefiner`): the service's
ONNX loop (one pass, or passes and polish on the full images), a checkpoint's PyTorch model,
the classical baseline and the initial poses."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from model_export.classical import ShardClassicalRefiner
from model_export.evaluation.config import EvalConfig
from model_export.evaluation.objects import BenchmarkObjects, CatalogObjects, GeneratedObjects, ProceduralObjects
from model_export.evaluation.shards import ShardArrays
from model_export.evaluation.templates import BenchmarkTemplates
from service.calibration import CONSISTENCY_KIND
from service.model import OnnxRefinerModel
from service.pipeline import (PassPolicy, RefinementLoop, RefinementPipeline, RefineTarget, object_score,
                              prepare_rendered)
from service.rendering import RendererPool


class BatchRefiner(Protocol):
    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        """Returns the poses after each of ``iterations`` steps, each (B, 4, 4), and scores (B,)."""


class OnnxGMFlow:
    """The service's ONNX loop on benchmark crops.  The scores (and, with ``never_worse``, the
    service's guard) are those of a request for ``score_iterations`` steps, the report's default
    N: where more steps are reported, the loop runs once for the scored N and once for the rest."""

    def __init__(self, model_dir: str, threads: int, pose_readout: str = "", score_iterations: int = 4,
                 never_worse: bool = False,
                 objects: "ProceduralObjects | GeneratedObjects | CatalogObjects | None" = None,
                 templates_folder: str = "") -> None:
        self.model = OnnxRefinerModel(model_dir, intra_op_threads=threads)
        # Crops and renders come with the benchmark: the network's loop is all that runs on them.
        self.pipeline: RefinementLoop | RefinementPipeline = RefinementLoop(self.model, pose_readout or None)
        # the readouts that align to the object's silhouette need its contour templates (from its mesh)
        needs = self.pipeline.readout.needs_contour_templates
        if needs and objects is None:
            raise ValueError(f"the {self.pipeline.readout.name} readout needs the objects' meshes: "
                             "a BOP set needs --meshes (its models folder)")
        self.templates = BenchmarkTemplates(objects, templates_folder) if needs else None
        self.score_iterations = score_iterations
        self.never_worse = never_worse

    @property
    def score_kind(self) -> str:
        return self.pipeline.score_kind

    @property
    def template_seconds(self) -> float:
        """Seconds spent building the objects' contour templates so far: once per shape, and no
        part of a refinement's time (the service builds them at warm-up)."""
        return float(sum(self.templates.build_seconds)) if self.templates is not None else 0.0

    def object_id(self, batch: dict[str, np.ndarray], i: int) -> str:
        return str(int(batch["shape_seed"][i]))

    def close(self) -> None:
        if self.templates is not None:
            self.templates.close()

    def prepared(self, batch: dict[str, np.ndarray]) -> list:
        """The batch's stored crops and renders as the pipeline's per-request objects."""
        symmetric = batch.get("symmetric", np.zeros(len(batch["diameter"]), bool))
        return [prepare_rendered(RefineTarget(self.object_id(batch, i), batch["pose_init"][i].astype(np.float64),
                                              self.never_worse, bool(symmetric[i])),
                                 batch["K_crop"][i].astype(np.float64), batch["target"][i], batch["source"][i],
                                 batch["source_depth"][i], contour_templates=self.contour_templates(batch, i))
                for i in range(len(batch["diameter"]))]

    def contour_templates(self, batch: dict[str, np.ndarray], i: int):
        """Sample ``i``'s object's contour templates where the readout needs them, else None."""
        return self.templates.get(int(batch["shape_seed"][i])) if self.templates is not None else None

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        prepared = self.prepared(batch)
        scored_n = min(self.score_iterations, iterations)
        scored, _, _ = self.pipeline.iterate(prepared, scored_n, return_trace=True)
        poses = [np.stack([r.trace[k] for r in scored]) for k in range(scored_n)]
        poses[-1] = np.stack([r.pose for r in scored])  # the returned pose: the guard's, where it kept the start
        if iterations > scored_n:
            more, _, _ = self.pipeline.iterate(prepared, iterations, return_trace=True)
            poses += [np.stack([r.trace[k] for r in more]) for k in range(scored_n, iterations)]
        return poses, np.array([r.score for r in scored])


class OnnxGMFlowPasses(OnnxGMFlow):
    """The service's multi-pass refinement: pass 1 on the benchmark's crop and render (as
    :class:`OnnxGMFlow`), then ``another_pass`` from the full image, then (``polish`` > 0) the
    classical polish.  ``refine`` returns the pose after each pass (each of ``steps``
    iterations) and after the polish instead of after each iteration."""

    def __init__(self, model_dir: str, threads: int, steps: int,
                 objects: "ProceduralObjects | GeneratedObjects | CatalogObjects", polish: int = 0,
                 pose_readout: str = "", never_worse: bool = False, templates_folder: str = "",
                 passes: PassPolicy | None = None) -> None:
        super().__init__(model_dir, threads, pose_readout, steps, never_worse, objects, templates_folder)
        self.steps = steps
        self.polish_iterations = polish
        # passes after the first crop and render from the full image, as the service does
        self.catalog = BenchmarkObjects(objects)
        size = self.model.spec.input_size
        self.pipeline = RefinementPipeline(self.model, self.catalog, RendererPool(size, size),
                                           pose_readout=pose_readout or None, passes=passes)
        self.images = ShardArrays("--passes")
        self.passes_run = np.zeros(0, dtype=int)  # (B,) the last batch's passes per sample

    def attach(self, data: dict[str, np.ndarray]) -> None:
        self.images.attach(data)

    def object_id(self, batch: dict[str, np.ndarray], i: int) -> str:
        symmetric = bool(batch["symmetric"][i]) if "symmetric" in batch else False
        return self.catalog.register(int(batch["shape_seed"][i]), batch["points"][i], batch["diameter"][i], symmetric)

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        """``iterations`` = the columns after the initial pose: the passes, then the polish."""
        passes = iterations - (1 if self.polish_iterations else 0)
        latest, _, _ = self.pipeline.iterate(self.prepared(batch), self.steps)
        answers = list(latest)  # what the service would return after each pass (its pass policy's answer)
        per_pass = [np.stack([r.pose for r in answers])]
        for _ in range(1, passes):
            for j, index in enumerate(batch["index"]):
                (latest[j],), (answers[j],), _ = self.pipeline.pass_again(
                    self.images[int(index)], batch["K"][j].astype(np.float64), [latest[j]], [answers[j]], self.steps)
            per_pass.append(np.stack([r.pose for r in answers]))
        self.passes_run = np.array([r.passes for r in latest])
        if self.polish_iterations:
            for j, index in enumerate(batch["index"]):
                answers[j] = self.pipeline.polish(self.images[int(index)], batch["K"][j].astype(np.float64),
                                                  [answers[j]], self.polish_iterations)[0]
            per_pass.append(np.stack([r.pose for r in answers]))
        return per_pass, np.array([r.score for r in answers])

    def close(self) -> None:
        super().close()
        self.pipeline.renderers.close()
        self.pipeline.polish_renderers.close()
        self.pipeline.template_renderers.close()


class TorchGMFlow:
    """The PyTorch model of a checkpoint (float32, eval mode); the former score as the service computed it."""

    score_kind = CONSISTENCY_KIND

    def __init__(self, checkpoint: str, threads: int) -> None:
        import torch  # noqa: PLC0415

        from model_export.train import model_from_checkpoint  # noqa: PLC0415

        torch.set_num_threads(threads)
        self.torch = torch
        self.model, _ = model_from_checkpoint(checkpoint)
        self.stride = 8

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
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
    score_kind = ""

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        pose = batch["pose_init"].astype(np.float64)
        return [pose] * iterations, np.zeros(len(pose))


def make_refiner(cfg: EvalConfig,
                 objects: "ProceduralObjects | GeneratedObjects | CatalogObjects | None" = None) -> BatchRefiner:
    if cfg.full_image_passes and (cfg.method != "gmflow" or cfg.backend != "onnx"):
        raise ValueError("--passes and --polish apply to --method gmflow --backend onnx (the service's loop) only")
    if cfg.pose_readout and (cfg.method != "gmflow" or cfg.backend != "onnx"):
        raise ValueError("--pose-readout applies to --method gmflow --backend onnx (the service's loop) only")
    if cfg.never_worse and (cfg.method != "gmflow" or cfg.backend != "onnx"):
        raise ValueError("--never-worse applies to --method gmflow --backend onnx (the service's loop) only")
    if cfg.method == "init":
        return InitialPoses()
    if cfg.method == "classical":
        return ShardClassicalRefiner(objects=objects)
    if cfg.backend == "onnx" and cfg.full_image_passes:
        if objects is None:
            raise ValueError("--passes and --polish render the objects again: a BOP set needs --meshes "
                             "(its models folder)")
        return OnnxGMFlowPasses(cfg.model, cfg.threads, cfg.default_iterations, objects, cfg.polish, cfg.pose_readout,
                                cfg.never_worse, cfg.templates, PassPolicy(cfg.pass_answer, cfg.pass_stop_score))
    if cfg.backend == "onnx":
        return OnnxGMFlow(cfg.model, cfg.threads, cfg.pose_readout, cfg.default_iterations, cfg.never_worse, objects,
                          cfg.templates)
    if cfg.backend == "torch":
        return TorchGMFlow(cfg.checkpoint or str(Path(cfg.model) / "checkpoint.pt"), cfg.threads)
    raise ValueError(f"unknown backend {cfg.backend!r}")
