"""Render-and-refine passes in the pipeline itself (the shipped ONNX model, real renders): pass
1 is the single-render refinement unchanged, every further pass renders once more per object,
and an object whose refined pose left the image keeps its result instead of failing the call."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from service import geometry as geo
from service.model import OnnxRefinerModel
from service.pipeline import RefinementPipeline, RefineOptions, RefineTarget
from service.rendering import RendererPool
from tests.support import make_scenes

ITERATIONS = 3


class CountingRenderers(RendererPool):
    """The service's pool, counting the renders asked of it."""

    def __init__(self, width: int, height: int) -> None:
        super().__init__(width, height)
        self.calls = 0

    def get(self):
        self.calls += 1
        return super().get()


@pytest.fixture(scope="module")
def pipeline(shipped_model_dir, demo_catalog):
    model = OnnxRefinerModel(str(shipped_model_dir), intra_op_threads=2)
    renderers = CountingRenderers(model.spec.input_size, model.spec.input_size)
    yield RefinementPipeline(model, demo_catalog, renderers)
    renderers.close()


@pytest.fixture(scope="module")
def scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=21, object_ids=["2", "4"])[0]


def _targets(scene) -> list[RefineTarget]:
    return [RefineTarget(oid, pose) for oid, pose in zip(scene.object_ids, scene.poses_init)]


def test_the_first_pass_is_the_single_render_refinement(pipeline, scene):
    single, _, _ = pipeline.refine(scene.image, scene.K, _targets(scene), RefineOptions(ITERATIONS, return_trace=True))
    before = pipeline.renderers.calls
    multi, _, ran = pipeline.refine(scene.image, scene.K, _targets(scene),
                                      RefineOptions(ITERATIONS, passes=3, return_trace=True))
    assert ran == ITERATIONS
    assert pipeline.renderers.calls - before == 3 * len(scene.object_ids)  # one render per object and pass
    for one, three in zip(single, multi):
        assert (one.passes, three.passes) == (1, 3)
        assert len(three.trace) == 3 * ITERATIONS
        np.testing.assert_allclose(three.trace[ITERATIONS - 1], one.pose, atol=1e-9)
        np.testing.assert_array_equal(three.trace[-1], three.pose)
        assert not np.allclose(three.pose, one.pose)  # the later passes moved it


def test_an_object_whose_refined_pose_left_the_image_keeps_its_result(pipeline, scene):
    results, _, _ = pipeline.refine(scene.image, scene.K, _targets(scene), RefineOptions(ITERATIONS))
    lost = replace(results[0], pose=geo.make_pose(results[0].pose[:3, :3], [5.0, 0.0, 0.5]))  # far left of the camera
    out, took = pipeline.another_pass(scene.image, scene.K, [lost, results[1]], ITERATIONS)
    assert took == 1
    assert out[0] is lost and out[0].passes == 1
    assert out[1].passes == 2 and not np.allclose(out[1].pose, results[1].pose)
