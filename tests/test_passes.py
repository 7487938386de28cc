"""Render-and-refine passes in the pipeline itself (the shipped ONNX model, real renders): pass
1 is the single-render refinement unchanged, every further pass renders once more per object,
an object whose refined pose left the image keeps its result instead of failing the call, and
the pass policy answers with the best-scored pass and stops objects that already score high."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from service import geometry as geo
from service.model import OnnxRefinerModel
from service.pipeline import PassPolicy, RefinementPipeline, RefinementResult, RefineOptions, RefineTarget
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


EVERY_PASS_LAST = PassPolicy(answer="last", stop_score=0.0)  # each pass asked for runs, the last answers


@pytest.fixture(scope="module")
def pipeline(shipped_model_dir, demo_catalog):
    model = OnnxRefinerModel(str(shipped_model_dir), intra_op_threads=2)
    renderers = CountingRenderers(model.spec.input_size, model.spec.input_size)
    yield RefinementPipeline(model, demo_catalog, renderers, passes=EVERY_PASS_LAST)
    renderers.close()


def _with_policy(pipeline: RefinementPipeline, policy: PassPolicy) -> RefinementPipeline:
    """The same model, catalog and renderers under another pass policy."""
    return RefinementPipeline(pipeline.model, pipeline.catalog, pipeline.renderers, passes=policy)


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


def _result(score: float, tag: float, passes: int = 1) -> RefinementResult:
    pose = np.eye(4)
    pose[0, 3] = tag
    return RefinementResult("1", pose, [pose] * passes, score, 0.0, passes=passes)


def test_the_best_scored_pass_answers_with_the_newest_trace():
    policy = PassPolicy(answer="best_score", stop_score=0.0)
    first, worse, better = _result(0.6, 1.0), _result(0.3, 2.0, passes=2), _result(0.8, 3.0, passes=3)
    kept = policy.answer_after(first, worse)
    assert kept.pose[0, 3] == 1.0 and kept.score == 0.6  # the first pass still answers
    assert kept.passes == 2 and len(kept.trace) == 2  # ... with the trace and count of all passes run
    assert policy.answer_after(kept, better) is better
    assert PassPolicy(answer="last").answer_after(first, worse) is worse


def test_an_object_scoring_the_stop_score_takes_no_further_pass():
    policy = PassPolicy(stop_score=0.9)
    assert not policy.goes_on(_result(0.95, 0.0))
    assert policy.goes_on(_result(0.5, 0.0))
    assert PassPolicy(stop_score=0.0).goes_on(_result(0.99, 0.0))
    with pytest.raises(ValueError, match="pass answer 'first'"):
        PassPolicy(answer="first")


class RecordingPipeline(RefinementPipeline):
    """The pipeline, keeping each pass's newest results (before the policy picks its answer)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.passes_seen: list[list[RefinementResult]] = []

    def iterate(self, prepared, iterations, return_trace=False, check=lambda: None, times=None):
        results, times, n = super().iterate(prepared, iterations, return_trace, check, times)
        if not self.passes_seen:
            self.passes_seen.append(results)  # pass 1; later loops run inside another_pass, recorded there
        return results, times, n

    def another_pass(self, *args, **kwargs):
        results, took = super().another_pass(*args, **kwargs)
        self.passes_seen.append(results)
        return results, took


def test_the_pipeline_returns_the_best_scored_of_its_passes(pipeline, scene):
    best = RecordingPipeline(pipeline.model, pipeline.catalog, pipeline.renderers,
                             passes=PassPolicy(answer="best_score", stop_score=0.0))
    answers, _, _ = best.refine(scene.image, scene.K, _targets(scene),
                                RefineOptions(ITERATIONS, passes=3, return_trace=True))
    assert len(best.passes_seen) == 3
    for i, answer in enumerate(answers):
        scores = [results[i].score for results in best.passes_seen]
        latest_best = len(scores) - 1 - int(np.argmax(scores[::-1]))  # a tie goes to the later pass
        np.testing.assert_array_equal(answer.pose, best.passes_seen[latest_best][i].pose)
        assert answer.score == max(scores) and answer.passes == 3
        assert len(answer.trace) == 3 * ITERATIONS  # every pass's steps, whichever pass answers
        np.testing.assert_array_equal(answer.trace, best.passes_seen[-1][i].trace)


def test_objects_at_the_stop_score_render_once(pipeline, scene):
    stopping = _with_policy(pipeline, PassPolicy(answer="best_score", stop_score=1e-6))  # every object stops
    before = pipeline.renderers.calls
    results, _, _ = stopping.refine(scene.image, scene.K, _targets(scene), RefineOptions(ITERATIONS, passes=3))
    assert pipeline.renderers.calls - before == len(scene.object_ids)
    assert all(r.passes == 1 for r in results)
