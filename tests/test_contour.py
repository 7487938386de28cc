"""The contour alignment (service.contour) and its readout on real renders of flat-coloured demo
objects: it converges from a perturbed pose, its gradient is the energy's, the scene's lighting
does not move it, an occluder pulls it less with the occlusion handling than without, and a
wrong object or an empty image scores below the lowest threshold the docs recommend."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from model_export.synth import flat_coloured
from service import geometry as geo
from service.alignment import perturbed
from service.contour import (ContourAlignment, ContourConfig, LineEnergy, ObjectColours, align_contour)
from service.contour_templates import (POINTS_PER_VIEW, TEMPLATE_RENDER_PX, VIEW_SUBDIVISIONS, ContourTemplates,
                                       TemplateBuilder, renderer_depth, view_directions)
from service.metrics import add
from service.model import OnnxRefinerModel
from service.pipeline import RefinementLoop, RefineTarget, prepare_rendered
from service.rendering import FIXED_LIGHTING, Lighting, Renderer, SceneItem
from service.scenes import perturb, random_rotation
from service.catalog import ObjectCatalog
from tests.support import DEMO_OBJECTS, model_dir

SIZE = 128
OBJECTS = ("4", "6")  # housing, valve: no rotational symmetry their outline could not tell apart
BACKGROUND = (70, 90, 150)  # clutter-free
# docs/api.md: "re-detect: the pose is almost surely wrong" below 0.1 (the calibrated score), and
# clients of the former score (which this readout serves) thresholded it at 0.1-0.3
LOWEST_RECOMMENDED_THRESHOLD = 0.1


@pytest.fixture(scope="module")
def renderer():
    with Renderer(SIZE, SIZE) as r:
        yield r


@pytest.fixture(scope="module")
def template_renderer():
    with Renderer(TEMPLATE_RENDER_PX, TEMPLATE_RENDER_PX) as r:
        yield r


class LocalTemplates:
    """Each scene's object's templates from the default views within ``NEAR_DEG`` of the scene's
    (what the stage reaches from a start a few degrees off): the same templates the service
    builds there, in a tenth of the time."""

    NEAR_DEG = 30.0

    def __init__(self, catalog, renderer) -> None:
        self.catalog, self.renderer = catalog, renderer
        self._built: dict[tuple[str, int], ContourTemplates] = {}

    def __call__(self, scene: FlatScene) -> ContourTemplates:
        key = (scene.object_id, scene.seed)
        if key not in self._built:
            mesh = self.catalog.get(scene.object_id).mesh
            builder = TemplateBuilder(np.asarray(mesh.vertices), np.asarray(mesh.faces))
            camera = -scene.true[:3, :3].T @ scene.true[:3, 3] - builder.centre
            views = view_directions(VIEW_SUBDIVISIONS)
            views = views[views @ (camera / np.linalg.norm(camera)) > np.cos(np.radians(self.NEAR_DEG))]
            self._built[key] = builder.build(views, POINTS_PER_VIEW,
                                             renderer_depth(self.renderer, ("templates", scene.object_id), mesh))
        return self._built[key]


@pytest.fixture(scope="module")
def templates(demo_catalog, template_renderer):
    return LocalTemplates(demo_catalog, template_renderer)


class FlatScene:
    """A demo object painted one colour at a true pose, seen in a crop on a plain background."""

    def __init__(self, catalog, renderer, object_id: str, seed: int, lighting: Lighting = FIXED_LIGHTING) -> None:
        rng = np.random.default_rng(seed)
        self.seed = seed
        self.obj = catalog.get(object_id)
        self.object_id = object_id
        self.mesh = flat_coloured(self.obj.mesh, np.array([190, 70, 50]))
        self.true = geo.make_pose(random_rotation(rng), [0.0, 0.0, 0.7])
        f = 0.75 * SIZE * 0.7 / self.obj.info.diameter  # the object spans ~75 % of the crop
        self.K = np.array([[f, 0.0, SIZE / 2 - 0.5], [0.0, f, SIZE / 2 - 0.5], [0.0, 0.0, 1.0]])
        self.renderer = renderer
        self.target = self.image(self.true, lighting)
        self.rng = rng

    def render(self, pose: np.ndarray, lighting: Lighting = FIXED_LIGHTING):
        return self.renderer.render([SceneItem(("flat", self.object_id), self.mesh, pose)], self.K, SIZE, SIZE,
                                    lighting=lighting)

    def image(self, pose: np.ndarray, lighting: Lighting) -> np.ndarray:
        rendered = self.render(pose, lighting)
        return np.where(rendered.mask[..., None], rendered.rgb, np.array(BACKGROUND, np.uint8)).astype(np.uint8)

    def start(self, min_error_d: float = 0.08) -> np.ndarray:
        """A pose as a readout leaves it: a few degrees, a few mm and a few % in depth off, and
        at least ``min_error_d`` (ADD) from the truth."""
        while True:
            pose = perturb(self.true, self.rng, rot_sigma_deg=2.5, trans_sigma_m=(0.003, 0.003, 0.02), max_deg=6.0)
            if self.error_d(pose) >= min_error_d:
                return pose

    def error_d(self, pose: np.ndarray) -> float:
        return add(pose, self.true, self.obj.points) / self.obj.info.diameter


@pytest.mark.parametrize("object_id", OBJECTS)
def test_a_perturbed_pose_of_a_flat_object_converges_to_the_silhouette(demo_catalog, renderer, templates, object_id):
    for seed in range(3):
        scene = FlatScene(demo_catalog, renderer, object_id, seed)
        start = scene.start()
        result = align_contour(templates(scene), scene.target, scene.K, start)
        assert result.moved
        assert scene.error_d(result.pose) <= 0.05, (seed, scene.error_d(start), scene.error_d(result.pose))


def test_a_solve_over_some_scales_keeps_the_start_it_is_given(demo_catalog, renderer, templates):
    """``solve(scales=..., start=...)``, the coarse-then-fine split the probes use: the coarse
    scales move the pose, and a fine solve whose result is refused returns the ``start`` it was
    given, not the pose it began from."""
    scene = FlatScene(demo_catalog, renderer, OBJECTS[0], 50)
    start = scene.start()
    coarse = ContourAlignment(templates(scene), scene.target, scene.K).solve(start, scales=(4, 2))
    assert coarse.moved and not np.array_equal(coarse.pose, start)
    no_turning = replace(ContourConfig(), max_rotation_deg=0.0)  # any result turned from the start is refused
    refused = ContourAlignment(templates(scene), scene.target, scene.K, no_turning).solve(coarse.pose, scales=(1,),
                                                                                          start=start)
    assert not refused.moved and np.array_equal(refused.pose, start)


def test_a_scale_ends_once_its_steps_no_longer_move_the_outline(demo_catalog, renderer, templates):
    """ContourConfig.converged_px: once an accepted step moves the outline by less than that
    (per segment), the scale's remaining iterations are skipped: fewer line evaluations, and
    the pose within 0.01 d of the one every iteration reaches."""
    default = ContourConfig()
    assert default.converged_px > 0
    for seed in range(2):
        scene = FlatScene(demo_catalog, renderer, OBJECTS[1], 80 + seed)
        start = scene.start()
        evaluations, poses = {}, {}
        for px in (0.0, default.converged_px):
            alignment = ContourAlignment(templates(scene), scene.target, scene.K, replace(default, converged_px=px))
            calls, distributions = [], alignment.lines.distributions
            alignment.lines.distributions = lambda *args, calls=calls, f=distributions: calls.append(1) or f(*args)
            poses[px] = alignment.solve(start).pose
            evaluations[px] = len(calls)
        assert evaluations[default.converged_px] < evaluations[0.0], evaluations
        assert add(poses[default.converged_px], poses[0.0], scene.obj.points) / scene.obj.info.diameter < 0.01


def test_the_outcome_says_how_well_the_outline_explains_the_image(demo_catalog, renderer, templates):
    """ContourResult's fit, centred and line shares (the score's contour features): higher where
    the object is where the pose puts it than where the image shows it 15 % of the crop away,
    and the pose the stage started from kept."""
    compared = 0
    for seed in range(2):
        scene = FlatScene(demo_catalog, renderer, OBJECTS[0], 90 + seed)
        start = scene.start()
        right = align_contour(templates(scene), scene.target, scene.K, start)
        shifted = np.roll(scene.target, int(0.15 * SIZE), axis=1)
        shifted[:, : int(0.15 * SIZE)] = BACKGROUND
        wrong = align_contour(templates(scene), shifted, scene.K, start)
        assert np.array_equal(right.started_at, start) and np.array_equal(wrong.started_at, start)
        assert right.moved and 0.0 < right.line_share <= 1.0
        if wrong.moved:  # (a wrong object's result is refused as often as not)
            assert wrong.fit < right.fit and wrong.centred < right.centred, (right, wrong)
            compared += 1
    assert compared


def test_the_score_sees_the_contour_stage_only_where_the_readout_runs_it(demo_catalog, renderer, templates):
    from model_export.calibrate import RecordingScorer  # noqa: PLC0415 - the recording scorer, for this test
    from service.score_features import FEATURE_NAMES  # noqa: PLC0415

    model = OnnxRefinerModel(model_dir(), intra_op_threads=1)
    scene = FlatScene(demo_catalog, renderer, OBJECTS[1], 60)
    start = scene.start()
    render = scene.render(start)
    contour = [FEATURE_NAMES.index(n) for n in FEATURE_NAMES if n.startswith("contour_")]
    for readout in ("flow_pnp_visible_aligned", "flow_pnp_visible_aligned_contour"):
        recorder = RecordingScorer()
        prepared = prepare_rendered(RefineTarget(OBJECTS[1], start), scene.K, scene.target, render.rgb,
                                    render.depth, contour_templates=templates(scene))
        RefinementLoop(model, readout, scorer=recorder).iterate([prepared], 4)
        features = recorder.features[0][contour]
        if readout.endswith("_contour"):  # assessed: contour_kept 0, the rest measured
            assert features[:-1].any() and features[-1] == 0.0 and np.isfinite(features).all(), features
        else:  # unassessed
            assert not features[:-1].any() and features[-1] == 1.0, features


def test_the_gradient_is_the_energy_s(demo_catalog, renderer, templates):
    """LineEnergy's analytic gradient against central differences in ``perturbed``'s parameters."""
    scene = FlatScene(demo_catalog, renderer, OBJECTS[0], 5)
    pose = scene.start()
    alignment = ContourAlignment(templates(scene), scene.target, scene.K)
    outline = alignment.outline(pose)
    lines = alignment.lines.distributions(alignment.colours.fit(outline), outline, 2)
    energy = LineEnergy(outline, lines, lines.valid.astype(float), scene.K)
    _, gradient, hessian = energy.derivatives(pose)
    steps = np.array([np.radians(0.05)] * 3 + [0.05, 0.05, 5e-4])
    numeric = np.array([(energy.value(perturbed(pose, h * e, scene.K)) - energy.value(perturbed(pose, -h * e, scene.K)))
                        / (2 * h) for h, e in zip(steps, np.eye(6))])
    np.testing.assert_allclose(gradient, numeric, rtol=2e-3, atol=1e-6 * np.abs(numeric).max())
    assert np.all(np.linalg.eigvalsh(hessian) >= -1e-9)  # Gauss-Newton: positive semi-definite


def test_the_scene_s_lighting_does_not_move_the_optimum(demo_catalog, renderer, templates):
    """The colour models come from the target itself: dim side light or bright warm light, the
    same start ends in the same place (and on the object)."""
    dim = Lighting(ambient=0.3, directional=1.2, direction_cam=(-0.6, 0.3, 0.75))
    warm = Lighting(ambient=0.8, directional=3.0, direction_cam=(0.5, -0.4, 0.77), colour=(1.0, 0.85, 0.8))
    object_id = OBJECTS[1]
    for seed in range(2):
        scene = FlatScene(demo_catalog, renderer, object_id, 10 + seed, dim)
        start = scene.start()
        first = align_contour(templates(scene), scene.target, scene.K, start).pose
        second = align_contour(templates(scene), scene.image(scene.true, warm), scene.K, start).pose
        assert scene.error_d(first) <= 0.05 and scene.error_d(second) <= 0.05
        assert add(first, second, scene.obj.points) / scene.obj.info.diameter < 0.02


def test_an_occluder_over_a_third_of_the_outline_moves_the_result_less_with_the_occlusion_handling(
        demo_catalog, renderer, templates):
    """A box of the background's colour over the right third of the object: the lines there see
    its edge as the object's, inside the true outline.  With the handling they are recognised
    (their object side shows none of the render's colours) and dropped, so the occluder moves
    the result (from where the same start ends without it) less than without the handling."""
    moved = {True: [], False: []}
    object_id = OBJECTS[1]
    for seed in range(3):
        scene = FlatScene(demo_catalog, renderer, object_id, 20 + seed)
        mask = scene.render(scene.true).mask
        cols = np.flatnonzero(mask.any(axis=0))
        cut = int(cols[0] + 0.62 * (cols[-1] - cols[0]))  # the right ~third of the object's width
        occluded = scene.target.copy()
        occluded[:, cut:] = np.array(BACKGROUND) + 6  # a hair off the background: the same histogram bins
        start = scene.start()
        colours = ObjectColours(scene.render(start).rgb, scene.render(start).mask, ContourConfig())
        for handling in (True, False):
            config = replace(ContourConfig(), occlusion=handling)
            align = lambda image: align_contour(templates(scene), image, scene.K, start, config=config,
                                                object_colours=colours).pose
            clean = align(scene.target)
            moved[handling].append(add(align(occluded), clean, scene.obj.points) / scene.obj.info.diameter)
    assert np.mean(moved[True]) < np.mean(moved[False]), moved


def test_a_wrong_object_or_an_empty_image_scores_below_the_lowest_recommended_threshold(demo_catalog, renderer,
                                                                                        templates):
    model = OnnxRefinerModel(model_dir(), intra_op_threads=1)
    loop = RefinementLoop(model, "flow_pnp_visible_aligned_contour")
    assert loop.readout.needs_contour_templates
    scene = FlatScene(demo_catalog, renderer, OBJECTS[0], 30)
    start = scene.start()
    render = scene.render(start)
    other = demo_catalog.get("1")  # the bracket, textured, where the housing should be
    wrong = renderer.render([SceneItem("1", other.mesh, scene.true)], scene.K, SIZE, SIZE)
    wrong_image = np.where(wrong.mask[..., None], wrong.rgb, np.array(BACKGROUND, np.uint8)).astype(np.uint8)
    empty = np.full((SIZE, SIZE, 3), 128, np.uint8)
    prepared = [prepare_rendered(RefineTarget(OBJECTS[0], start), scene.K, image, render.rgb, render.depth,
                                 contour_templates=templates(scene)) for image in (wrong_image, empty)]
    results, times, _ = loop.iterate(prepared, 4)
    assert times.ms["contour"] > 0
    for r in results:
        assert r.score < LOWEST_RECOMMENDED_THRESHOLD, [x.score for x in results]


def test_the_pipeline_times_the_contour_stage_and_keeps_the_templates_with_the_mesh(demo_catalog, renderer, templates):
    """Through RefinementPipeline: the readout's objects get their templates from the catalog
    (counted against its bound), the stage has its own timing, the response and the metrics
    carry it."""
    from service.convert import timings_to_proto  # noqa: PLC0415 - the generated stubs, for this test only
    from service.pipeline import RefinementPipeline, RefineOptions  # noqa: PLC0415
    from service.rendering import RendererPool  # noqa: PLC0415
    from service.telemetry import Telemetry  # noqa: PLC0415

    object_id = OBJECTS[0]
    scene = FlatScene(demo_catalog, renderer, object_id, 40)
    catalog = ObjectCatalog(DEMO_OBJECTS)  # its own: the session's is shared
    catalog.get(object_id)
    before = catalog.cached_bytes
    # the fixture's templates stand in for the build (the same function over every view, seconds per mesh)
    catalog.derived(object_id, "contour_templates", lambda obj: templates(scene))
    assert catalog.cached_bytes == before + templates(scene).nbytes
    model = OnnxRefinerModel(model_dir(), intra_op_threads=1)
    pipeline = RefinementPipeline(model, catalog, RendererPool(SIZE, SIZE), pose_readout="flow_pnp_visible_aligned_contour")
    results, times, _ = pipeline.refine(scene.target, scene.K, [RefineTarget(object_id, scene.start())],
                                        RefineOptions(iterations=4))
    assert times.ms["contour"] > 0 and times.ms["align"] > 0
    assert timings_to_proto(times, 1.0).contour_ms == times.ms["contour"]
    telemetry = Telemetry()
    telemetry.observe_stages(times)
    assert telemetry.registry.get_sample_value("gmflow_stage_seconds_count", {"stage": "contour"}) == 1
    assert np.isfinite(results[0].pose).all()
    pipeline.renderers.close()
