"""The torch-free refinement pipeline (one request = one image, one or more objects).

    decode (caller) -> crop around the projected initial pose -> render ONCE at P0 with K_crop
    -> encoder.onnx -> for k in 1..N: step.onnx, P_k = update(P_{k-1}), next query flow =
    pose_to_flow(P_k) in numpy -> refined pose (camera frame), trace, timings, score.

That is one pass, the paper's method.  A request may ask for more passes: each re-crops and
re-renders at the previous pass's refined pose and runs the loop again from there; the
:class:`PassPolicy` says which objects take another pass and which pass answers.  After the
last pass a request may also ask for the classical polish (:mod:`service.classical`: DIS flow
and PnP at full resolution, an update kept only when the render matches the image better).

Cropping only changes the intrinsics (``K_crop = A K``), so the poses the network updates are
already in the original camera frame.  All objects of a request run as one batch.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Callable, Iterator, Sequence

import numpy as np

from service import geometry as geo
from service.batching import BatchingConfig, DynamicBatcher
from service.calibration import Scorer, make_scorer
from service.catalog import ObjectCatalog, ObjectModel
from service.classical import ClassicalConfig, ClassicalRefiner, RigidObject, polish_config
from service.contour import ContourResult
from service.contour_templates import TEMPLATE_RENDER_PX, ContourTemplates, mesh_templates, renderer_depth
from service.errors import InvalidArgument
from service.model import OnnxRefinerModel
from service.readout import cells_to_fit, confirmed_cells, make_readout
from service.rendering import FIXED_LIGHTING, RendererPool, SceneItem
from service.score_features import ScoreInputs
from service.template_cache import TemplateCache

# Score = exp(-consistency / SCORE_SCALE_PX) x the share of rendered cells the image confirms:
# consistency is the mean disagreement (crop pixels) between the network's last intermediate
# flow and the flow induced by the refined pose, over the confirmed cells (object_score).
SCORE_SCALE_PX = 2.0


@dataclass(frozen=True)
class RefineTarget:
    object_id: str
    initial_pose: np.ndarray  # 4x4 object-to-camera
    # return the start pose where the score stage judges it better than the refined one (service.calibration)
    never_worse: bool = False
    # the object has symmetries, so a correct pose is one within 0.1 d by ADD-S (the score says which);
    # RefinementPipeline.prepare sets it from the catalog
    symmetric: bool = False


@dataclass(frozen=True)
class RefineOptions:
    """What a request asks of the refinement: ``iterations`` steps per pass, ``passes``
    render-and-refine passes, then ``polish_iterations`` of the classical polish; with
    ``return_trace``, the pose after every step (and polish iteration) too."""

    iterations: int
    passes: int = 1
    polish_iterations: int = 0
    return_trace: bool = False


PASS_ANSWERS = ("last", "best_score")


@dataclass(frozen=True)
class PassPolicy:
    """How a request's passes after the first are spent and which pass answers.

    A later pass can wander off a pose the previous one had right (an occluder or an unfamiliar
    texture pulls the flow), so by default the best-scored pass answers, and an object whose
    pass already scores ``stop_score`` or more takes no further pass.  Chosen on held-out
    training-split samples (docs/accuracy.md#passes)."""

    answer: str = "best_score"  # "last": the last pass's pose; "best_score": the best-scored pass's
    stop_score: float = 0.9  # an object whose last pass scored at least this takes no more; 0 = off

    def __post_init__(self) -> None:
        if self.answer not in PASS_ANSWERS:
            raise ValueError(f"pass answer {self.answer!r} is not one of {', '.join(PASS_ANSWERS)}")

    def goes_on(self, latest: "RefinementResult") -> bool:
        """Whether the object of ``latest`` (its last pass's result) takes another pass."""
        if latest.initial_kept:
            return False  # the guard kept the start pose: a pass from there would repeat this one
        return not (self.stop_score > 0 and latest.score >= self.stop_score)

    def answer_after(self, answer: "RefinementResult", latest: "RefinementResult") -> "RefinementResult":
        """The object's answer once ``latest`` (the newest pass's result) is in, where ``answer``
        was the answer before it; the trace and the pass count are ``latest``'s either way.  A
        tie goes to the later pass, which started nearer (scores saturate at 1)."""
        if self.answer == "last" or latest.score >= answer.score:
            return latest
        return replace(answer, trace=latest.trace, passes=latest.passes)


@dataclass
class RefinementResult:
    object_id: str
    pose: np.ndarray  # 4x4 object-to-camera, original camera frame
    trace: list[np.ndarray]  # pose after each iteration (when asked)
    score: float  # in [0, 1], of the scorer's kind (service.calibration)
    flow_consistency_px: float
    passes: int = 1  # render-and-refine passes run for this object
    polish_updates: int = 0  # classical polish iterations that moved the pose
    initial_better: bool = False  # the last pass's start pose was judged better than where it ended
    initial_kept: bool = False  # ``pose`` is the request's initial pose, kept by the never-worse guard
    never_worse: bool = False  # the guard applied (the target's never_worse)


@dataclass
class StageTimes:
    """Milliseconds per stage (the proto's StageTimings)."""

    ms: dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in STAGES})

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] += 1e3 * (time.perf_counter() - t0)


STAGES = ("queue", "decode", "crop", "render", "encode", "step", "project", "align", "contour", "score", "polish")


@dataclass
class PreparedObject:
    """Everything the loop needs for one object, computed once per request."""

    target: RefineTarget
    K_crop: np.ndarray
    target_crop: np.ndarray  # (S, S, 3) uint8
    render_rgb: np.ndarray  # (S, S, 3) uint8
    render_geometry: np.ndarray  # (2, S, S)
    points_obj: np.ndarray  # (S, S, 3) object-frame points of the render
    mask: np.ndarray  # (S, S) bool
    projector: geo.CoarseFlowProjector  # pose -> coarse pose-induced flow of this render
    contour_templates: ContourTemplates | None = None  # the object's outline by view (readouts that need it)


def prepare_rendered(target: RefineTarget, K_crop: np.ndarray, target_crop: np.ndarray, render_rgb: np.ndarray,
                     render_depth: np.ndarray, field_prefix: str = "initial_pose",
                     flow_stride: int = geo.FLOW_STRIDE,
                     contour_templates: ContourTemplates | None = None) -> PreparedObject:
    """The per-request geometry from a crop and its render at the initial pose (depth in metres,
    0 off the object): the encoder's geometry input and the object-frame points that the
    pose-to-flow projection moves each iteration."""
    mask = render_depth > 0
    if mask.sum() < 4:
        raise InvalidArgument(field_prefix, "the object is (almost) invisible at this pose: nothing to refine")
    pose0 = target.initial_pose
    geometry = geo.source_geometry(render_depth, K_crop, float(pose0[2, 3]))
    points = geo.backproject_depth(render_depth, K_crop, pose0)
    projector = geo.CoarseFlowProjector(points, mask, K_crop, flow_stride)
    return PreparedObject(target, K_crop, target_crop, render_rgb, geometry, points, mask, projector, contour_templates)


class RefinementLoop:
    """The network's loop on objects already cropped and rendered (:class:`PreparedObject`):
    the model and the readout, nothing that crops or renders.  :class:`RefinementPipeline`
    runs it on what it prepares; the evaluation runs it on a benchmark's stored crops and renders."""

    def __init__(self, model: OnnxRefinerModel, pose_readout: str | None = None, scorer: Scorer | None = None) -> None:
        self.model = model
        # which pose each step reports (service.readout); None = the model manifest's
        self.readout = make_readout(pose_readout or model.spec.pose_readout)
        self.size = model.spec.input_size
        # the score stage: the model folder's calibration where it was fitted for this readout
        self.scorer = scorer or make_scorer(model.score_calibrations, self.readout.name)

    @property
    def pose_readout(self) -> str:
        """The readout's name (service.readout.READOUTS)."""
        return self.readout.name

    @property
    def score_kind(self) -> str:
        """What the results' ``score`` means (service.calibration)."""
        return self.scorer.kind

    def iterate(
        self,
        prepared: Sequence[PreparedObject],
        iterations: int,
        return_trace: bool = False,
        check: Callable[[], None] = lambda: None,
        times: StageTimes | None = None,
    ) -> tuple[list[RefinementResult], StageTimes, int]:
        """The network loop on already-cropped, already-rendered objects (one batch):
        encoder, then N x (step, pose update, pose-to-flow, readout)."""
        times = times or StageTimes()
        check()
        with times.stage("encode"):
            to_nchw = lambda key: np.stack([getattr(p, key) for p in prepared]).transpose(0, 3, 1, 2).astype(np.float32)
            state = self.model.encode(to_nchw("target_crop"), to_nchw("render_rgb"),
                                      np.stack([p.render_geometry for p in prepared]).astype(np.float32))
        b = len(prepared)
        hc = self.size // self.model.spec.flow_stride
        flow = np.zeros((b, 2, hc, hc), dtype=np.float32)
        poses = [p.target.initial_pose.copy() for p in prepared]  # the head's: they drive the loop
        before_last = list(poses)  # the head's before the last step (how far the last step moved is a score feature)
        reported = [pose.copy() for pose in poses]  # the readout's (service.readout)
        traces: list[list[np.ndarray]] = [[] for _ in prepared]
        flow_inter = flow
        pose_flows: list[np.ndarray | None] = [None] * b  # coarse flow induced by the current pose
        confirmed: list[np.ndarray | None] = [None] * b  # the cells the last reading's image confirms, if it needed them
        contours: list[ContourResult | None] = [None] * b  # the last contour stage's outcome, where it ran
        for k in range(iterations):
            check()
            with times.stage("step"):
                out = self.model.run_step(state, flow)
            state["hidden"] = out["hidden_out"]
            flow_inter = out["flow_inter"]
            with times.stage("project"):
                next_flow = np.empty_like(flow)
                for i, p in enumerate(prepared):
                    before_last[i] = poses[i]
                    poses[i] = geo.apply_pose_update(poses[i], out["rot6d"][i], out["trans_update"][i], p.K_crop)
                    last = k == iterations - 1
                    if return_trace or last:
                        # the score reuses the last reading's confirmed cells (where the readout
                        # did not need them, the score stage finds them)
                        reading = self.readout.read(p, flow_inter[i], poses[i], k + 1, last)
                        reported[i], confirmed[i] = reading.pose, reading.confirmed
                    if return_trace:
                        traces[i].append(reported[i].copy())
                    if self.model.spec.shape_constraint or last:
                        # (after the last step this is the score's reference, not a query)
                        pose_flows[i] = p.projector.coarse_flow(poses[i])
                    next_flow[i] = pose_flows[i].transpose(2, 0, 1) if self.model.spec.shape_constraint else flow_inter[i]
                flow = next_flow
            if self.readout.aligns(k + 1) and (return_trace or k == iterations - 1):
                with times.stage("align"):
                    for i, p in enumerate(prepared):
                        reported[i] = self.readout.align(p, reported[i], confirmed[i])
                        if return_trace:
                            traces[i][-1] = reported[i].copy()
            if self.readout.contours(k + 1) and (return_trace or k == iterations - 1):
                with times.stage("contour"):
                    for i, p in enumerate(prepared):
                        contours[i] = self.readout.contour(p, reported[i], confirmed[i])
                        if contours[i] is not None:
                            reported[i] = contours[i].pose
                        if return_trace:
                            traces[i][-1] = reported[i].copy()
        with times.stage("score"):
            results = [self._scored(p, reported[i], poses[i], before_last[i], flow_inter[i], confirmed[i],
                                    pose_flows[i], traces[i], contours[i]) if iterations else
                       RefinementResult(p.target.object_id, reported[i], traces[i], 0.0, float("nan"),
                                        never_worse=p.target.never_worse)
                       for i, p in enumerate(prepared)]
        return results, times, iterations

    def _scored(self, p: PreparedObject, pose: np.ndarray, head_pose: np.ndarray, before_last: np.ndarray,
                flow_inter: np.ndarray, confirmed: np.ndarray | None, head_flow: np.ndarray,
                trace: list[np.ndarray], contour: ContourResult | None = None) -> RefinementResult:
        """One object's result: the scorer's assessment of the returned pose, and the start pose
        instead where the target asks for the never-worse guard and the start is judged better."""
        # the head's reported pose has its flow already (the last projection)
        inputs = score_inputs(p, pose, head_pose, before_last, flow_inter, confirmed,
                              head_flow if self.readout.reports_head_pose else None, contour)
        verdict = self.scorer.assess(inputs)
        result = RefinementResult(p.target.object_id, pose, trace, verdict.score, inputs.consistency_px,
                                  initial_better=verdict.initial_better, never_worse=p.target.never_worse)
        if p.target.never_worse and verdict.initial_better:
            return replace(result, pose=p.target.initial_pose.copy(), score=verdict.initial_score, initial_kept=True)
        return result



class RefinementPipeline:
    """A request's refinement: crop and render each object from the catalog's meshes, run
    the :class:`RefinementLoop`, more passes and the classical polish as asked."""

    def __init__(self, model: OnnxRefinerModel, catalog: ObjectCatalog, renderers: RendererPool,
                 polish_renderers: RendererPool | None = None, polish: ClassicalConfig | None = None,
                 pose_readout: str | None = None, batching: BatchingConfig | None = None,
                 observe_batch: Callable[[int, int], None] = lambda objects, calls: None,
                 template_cache: TemplateCache | None = None, passes: PassPolicy | None = None) -> None:
        self.model = model
        self.pass_policy = passes or PassPolicy()
        self.loop = RefinementLoop(model, pose_readout)
        # concurrent calls' loops merged into one batch (service.batching); None = each runs its own
        self.batcher = (DynamicBatcher(self.loop.iterate, batching.max_objects, batching.max_delay_s, observe_batch)
                        if batching is not None and batching.enabled else None)
        self.catalog = catalog
        self.renderers = renderers
        self.size = model.spec.input_size
        self.polish_config = polish or polish_config()
        # The polish renders at its own crop size; renderers (GL contexts) are made on first use.
        self.polish_renderers = polish_renderers or RendererPool(self.polish_config.crop_size,
                                                                 self.polish_config.crop_size)
        self._polishers = threading.local()  # one ClassicalRefiner (renderer + DIS state) per thread
        # contour templates render 16 views at a time at their own size (contexts made on first use)
        self.template_renderers = RendererPool(TEMPLATE_RENDER_PX, TEMPLATE_RENDER_PX)
        # templates on disk between starts (with a folder), and the counts of those built and read
        self.template_cache = template_cache or TemplateCache(None)

    @property
    def pose_readout(self) -> str:
        """The loop's readout's name (service.readout.READOUTS)."""
        return self.loop.pose_readout

    @property
    def score_kind(self) -> str:
        """What the results' ``score`` means (service.calibration)."""
        return self.loop.score_kind

    def prepare(self, image: np.ndarray, K: np.ndarray, target: RefineTarget, times: StageTimes,
                field_prefix: str = "initial_pose") -> PreparedObject:
        obj = self.catalog.get(target.object_id)
        target = replace(target, symmetric=bool(obj.info.symmetric))
        pose0 = target.initial_pose
        with times.stage("crop"):
            h, w = image.shape[:2]
            corners_cam = geo.transform_points(pose0, obj.bbox_corners)
            if (corners_cam[:, 2] <= 1e-3).all():
                raise InvalidArgument(field_prefix, "the object lies behind the camera")
            uv = geo.project_points(K, corners_cam[corners_cam[:, 2] > 1e-3])
            if uv[:, 0].max() < -0.5 or uv[:, 1].max() < -0.5 or uv[:, 0].min() > w - 0.5 or uv[:, 1].min() > h - 0.5:
                raise InvalidArgument(field_prefix, f"the object projects wholly outside the {w}x{h} image")
            crop = geo.compute_crop(K, pose0, obj.points, self.size, scale=self.model.spec.crop_scale)
            target_crop = geo.warp_to_crop(image, crop)
        with times.stage("render"):
            rendered = self.renderers.get().render([SceneItem(target.object_id, obj.mesh, pose0)], crop.K_crop,
                                                   self.size, self.size, lighting=FIXED_LIGHTING)
        templates = None
        if self.loop.readout.needs_contour_templates:  # (0 ms for the readouts without the contour stage)
            with times.stage("contour"):  # (built once per mesh, then cached with it)
                templates = self.contour_templates(target.object_id)
        with times.stage("project"):
            return prepare_rendered(target, crop.K_crop, target_crop, rendered.rgb, rendered.depth, field_prefix,
                                    self.model.spec.flow_stride, templates)

    def contour_templates(self, object_id: str) -> ContourTemplates:
        """The object's contour templates (service.contour_templates), built on first use with this
        thread's template renderer, or read from the template cache when it holds them, and kept
        with its mesh in the catalog, whose bound counts their bytes."""

        def build(obj: ObjectModel) -> ContourTemplates:
            # (a GL context only where templates are rendered, not read)
            return self.template_cache.get(obj.mesh, lambda: mesh_templates(
                obj.mesh, renderer_depth(self.template_renderers.get(), object_id, obj.mesh)))

        return self.catalog.derived(object_id, "contour_templates", build)

    def refine(
        self,
        image: np.ndarray,
        K: np.ndarray,
        targets: Sequence[RefineTarget],
        options: RefineOptions,
        check: Callable[[], None] = lambda: None,
        times: StageTimes | None = None,
        field_prefixes: Sequence[str] | None = None,
    ) -> tuple[list[RefinementResult], StageTimes, int]:
        """Refine every target in ``image`` (H, W, 3 uint8) with intrinsics ``K`` as ``options`` ask.

        ``check`` is called between stages and steps and raises (deadline passed, client
        gone) to stop the work.  More than one pass renders again at each pass's refined pose
        and refines from there (the trace runs on across passes), for the objects the
        :class:`PassPolicy` sends on; each pass starts at the previous one's pose, and the policy
        picks the pass that answers (so ``pose`` need not be the trace's last).  Why it helps: a
        single render can only be compared at the initial pose's scale, and depth (the object's
        scale in the crop) is where single-pass refinements fail.  Polish iterations run
        :meth:`polish` after the last pass.  ``field_prefixes`` name each target's request
        field in errors.  Returns results in the order of ``targets``, the stage times and the
        number of iterations run per pass.
        """
        times = times or StageTimes()
        prefixes = field_prefixes or ["initial_pose"] * len(targets)
        trace = options.return_trace
        prepared = [self.prepare(image, K, t, times, p) for t, p in zip(targets, prefixes)]
        results, times, n = self.iterate(prepared, options.iterations, trace, check, times)
        answers = results
        for _ in range(1, options.passes):
            results, answers, more = self.pass_again(image, K, results, answers, options.iterations, trace, check,
                                                     times)
            if not more:
                break
        if options.polish_iterations:
            answers = self.polish(image, K, answers, options.polish_iterations, trace, check, times)
        return answers, times, n

    def polish(
        self,
        image: np.ndarray,
        K: np.ndarray,
        results: Sequence[RefinementResult],
        iterations: int,
        return_trace: bool = False,
        check: Callable[[], None] = lambda: None,
        times: StageTimes | None = None,
    ) -> list[RefinementResult]:
        """The classical polish from each result's pose: ``iterations`` of crop, render, DIS flow
        and PnP (:class:`service.classical.ClassicalRefiner`).  An update that makes the render
        match the image worse is refused, and a pose whose render never matches the image
        (occluded, textureless) keeps the network's result.  The score stays the network's."""
        times = times or StageTimes()
        refiner = self._polisher()
        out = []
        for r in results:
            check()
            if r.initial_kept:
                out.append(r)  # the never-worse guard's answer stands: the initial pose, unpolished
                continue
            with times.stage("polish"):
                obj = self.catalog.get(r.object_id)
                rigid = RigidObject(key=r.object_id, mesh=obj.mesh, points=obj.points, diameter=obj.info.diameter)
                pose, info = refiner.refine_object(image, K, rigid, r.pose, iterations, check)
            moved = sum(it.accepted for it in info.iterations) if not info.kept_initial else 0
            out.append(replace(r, pose=pose, trace=r.trace + (info.trace if return_trace else []),
                               polish_updates=moved))
        return out

    def _polisher(self) -> ClassicalRefiner:
        refiner = getattr(self._polishers, "refiner", None)
        if refiner is None:
            refiner = ClassicalRefiner(None, self.polish_renderers.get(), config=self.polish_config)
            self._polishers.refiner = refiner
        return refiner

    def pass_again(
        self,
        image: np.ndarray,
        K: np.ndarray,
        latest: Sequence[RefinementResult],
        answers: Sequence[RefinementResult],
        iterations: int,
        return_trace: bool = False,
        check: Callable[[], None] = lambda: None,
        times: StageTimes | None = None,
    ) -> tuple[list[RefinementResult], list[RefinementResult], int]:
        """:meth:`another_pass` from each object's ``latest`` result, then the pass policy's answers
        given the ``answers`` before it: (newest results, answers, how many took the pass)."""
        latest, took = self.another_pass(image, K, latest, iterations, return_trace, check, times)
        return latest, [self.pass_policy.answer_after(a, r) for a, r in zip(answers, latest)], took

    def another_pass(
        self,
        image: np.ndarray,
        K: np.ndarray,
        results: Sequence[RefinementResult],
        iterations: int,
        return_trace: bool = False,
        check: Callable[[], None] = lambda: None,
        times: StageTimes | None = None,
    ) -> tuple[list[RefinementResult], int]:
        """One more render-and-refine pass from each result's pose that the pass policy sends on:
        crop and render there, run the loop, append to the trace.  An object whose refined pose
        no longer projects into the image (or hides it) keeps its result.  Returns each object's
        newest result (not the policy's answer) and how many took the pass."""
        times = times or StageTimes()
        check()
        again: list[tuple[int, PreparedObject]] = []
        for i, r in enumerate(results):
            if not self.pass_policy.goes_on(r):
                continue
            try:
                again.append((i, self.prepare(image, K, RefineTarget(r.object_id, r.pose, r.never_worse), times)))
            except InvalidArgument:
                pass  # keep this result: a pass from here would have nothing to compare
        out = list(results)
        if again:
            more, _, _ = self.iterate([p for _, p in again], iterations, return_trace, check, times)
            for (i, _), r in zip(again, more):
                # a later pass that keeps its start returns the previous pass's pose, not the request's initial one
                out[i] = replace(r, trace=results[i].trace + r.trace, passes=results[i].passes + 1, initial_kept=False)
        return out, len(again)

    def iterate(
        self,
        prepared: Sequence[PreparedObject],
        iterations: int,
        return_trace: bool = False,
        check: Callable[[], None] = lambda: None,
        times: StageTimes | None = None,
    ) -> tuple[list[RefinementResult], StageTimes, int]:
        """:meth:`RefinementLoop.iterate`: the network loop on objects already cropped and rendered
        (merged with concurrent calls' objects where batching is on)."""
        return (self.batcher or self.loop).iterate(prepared, iterations, return_trace, check, times)

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.close()


def score_inputs(p: PreparedObject, pose: np.ndarray, head_pose: np.ndarray, before_last: np.ndarray,
                 flow_inter: np.ndarray, confirmed: np.ndarray | None = None,
                 pose_flow: np.ndarray | None = None, contour: ContourResult | None = None) -> ScoreInputs:
    """What the score stage assesses for ``pose`` (4x4 T_co) of ``p``: the head's pose after and
    before the last step, the last step's ``flow_inter`` (2, S/s, S/s), the confirmed cells and
    the pose's coarse flow (S/s, S/s, 2), both computed here unless given, the former score, and
    the contour stage's outcome where it ran."""
    if confirmed is None:  # the readout did not need them; the score does
        confirmed = confirmed_cells(p.projector, flow_inter, p.render_rgb, p.target_crop)
    if pose_flow is None:
        pose_flow = p.projector.coarse_flow(pose)
    score, consistency = confirmed_score(flow_inter, pose_flow, p.projector, confirmed)
    # the start pose induces no flow on its own render: its former score, should the guard return it
    initial_score, _ = confirmed_score(flow_inter, np.zeros_like(pose_flow), p.projector, confirmed)
    return ScoreInputs(p, pose, head_pose, before_last, flow_inter, confirmed, pose_flow, consistency, score,
                       p.target.symmetric, initial_score, contour)


def object_score(p: PreparedObject, pose: np.ndarray, flow_inter: np.ndarray, confirmed: np.ndarray | None = None,
                 pose_flow: np.ndarray | None = None) -> tuple[float, float]:
    """(score, consistency in crop px) of the refined ``pose`` of one object: ``flow_inter``
    (2, S/s, S/s) is the network's last intermediate flow, its own estimate of where every
    rendered cell lies in the target; ``pose`` induces where the rigid object puts it.  When the
    refinement converged on the object they agree on the cells the image confirms, and most
    cells are confirmed; when it failed (wrong object, heavy clutter, lost track) they do not.
    ``confirmed`` and ``pose_flow`` (S/s, S/s, 2) are computed here unless given."""
    if confirmed is None:
        confirmed = confirmed_cells(p.projector, flow_inter, p.render_rgb, p.target_crop)
    if pose_flow is None:
        pose_flow = p.projector.coarse_flow(pose)
    return confirmed_score(flow_inter, pose_flow, p.projector, confirmed)


def confirmed_score(flow_inter: np.ndarray, pose_flow: np.ndarray, projector: geo.CoarseFlowProjector,
                    confirmed: np.ndarray) -> tuple[float, float]:
    """(score, consistency in crop px): exp(-c / SCORE_SCALE_PX) times the confirmed share of
    the rendered cells, c the mean |f_inter - pose flow| over the confirmed cells (every cell
    where fewer than MIN_VISIBLE_CELLS are).  A pose that the image confirms on few cells is
    scored low even where the flow agrees with it.  On synth-v1 at N = 4 this separates right
    from wrong poses with AUROC 0.86 against 0.82 for the plain consistency over every cell
    (256², ``flow_pnp_visible`` against the head readout), 0.83 against 0.75 (128², head
    readout)."""
    diff = np.linalg.norm(flow_inter.transpose(1, 2, 0)[projector.coarse_mask] - pose_flow[projector.coarse_mask],
                          axis=-1) * projector.stride  # (C,) crop pixels, cell_correspondences order
    cells = cells_to_fit(confirmed)
    consistency = float(diff[cells].mean() if cells is not None else diff.mean()) if len(diff) else float("inf")
    return score_from_consistency(consistency) * float(confirmed.mean() if len(confirmed) else 0.0), consistency


def score_from_consistency(consistency_px: float) -> float:
    return float(np.exp(-consistency_px / SCORE_SCALE_PX)) if np.isfinite(consistency_px) else 0.0
