"""The classical polish in the pipeline (real renders, the demo objects): it must fix a depth
error that the network leaves, keep the network's pose where the image has nothing to lock on
to, and stop when the request's deadline passes."""

from __future__ import annotations

import numpy as np
import pytest

from service import geometry as geo
from service.errors import DeadlineExceeded
from service.model import OnnxRefinerModel
from service.pipeline import PassPolicy, RefinementPipeline, RefinementResult, RefineOptions, RefineTarget, StageTimes
from service.rendering import RendererPool
from tests.support import make_scenes, pose_error


@pytest.fixture(scope="module")
def pipeline(shipped_model_dir, demo_catalog):
    model = OnnxRefinerModel(str(shipped_model_dir), intra_op_threads=2)
    renderers = RendererPool(model.spec.input_size, model.spec.input_size)
    # every pass asked for runs (the default policy stops an object that already scores high)
    pipe = RefinementPipeline(model, demo_catalog, renderers, passes=PassPolicy(answer="last", stop_score=0.0))
    yield pipe
    renderers.close()
    pipe.polish_renderers.close()


@pytest.fixture(scope="module")
def scenes(demo_catalog):
    return make_scenes(demo_catalog, 4, seed=5)


def _result(object_id: str, pose: np.ndarray) -> RefinementResult:
    return RefinementResult(object_id, pose, [], score=0.5, flow_consistency_px=1.0)


def _deeper(pose: np.ndarray, scale: float) -> np.ndarray:
    """``pose`` slid along its viewing ray: the same image position, ``scale`` x the depth (the
    error a single-render refinement leaves, README "Where the failures are")."""
    return geo.make_pose(pose[:3, :3], pose[:3, 3] * scale)


def test_the_polish_fixes_a_depth_error_on_visible_objects(pipeline, scenes, demo_catalog):
    before, after, updates = [], [], []
    for scene in scenes:
        object_id, gt = scene.object_ids[0], scene.poses_gt[0]
        start = _deeper(gt, 1.04)
        times = StageTimes()
        out = pipeline.polish(scene.image, scene.K, [_result(object_id, start)], 2, return_trace=True, times=times)[0]
        assert len(out.trace) == 2 and 0 <= out.polish_updates <= 2
        assert times.ms["polish"] > 0
        assert out.score == 0.5  # the network's score is kept
        before.append(pose_error(demo_catalog, object_id, start, gt))
        after.append(pose_error(demo_catalog, object_id, out.pose, gt))
        updates.append(out.polish_updates)
    print(f"\nADD mm before {np.round(1e3 * np.array(before), 1)}, after {np.round(1e3 * np.array(after), 1)}, "
          f"updates {updates}")
    assert np.median(after) < 0.5 * np.median(before)
    assert sum(updates) > 0


def test_the_polish_keeps_the_pose_when_the_image_has_nothing_to_match(pipeline, scenes):
    scene = scenes[0]
    blank = np.full_like(scene.image, 90)  # no object, no texture: the render matches nothing
    start = _deeper(scene.poses_gt[0], 1.04)
    out = pipeline.polish(blank, scene.K, [_result(scene.object_ids[0], start)], 2)[0]
    assert out.polish_updates == 0
    np.testing.assert_array_equal(out.pose, start)


def test_the_polish_stops_when_the_check_raises(pipeline, scenes):
    scene = scenes[0]

    def deadline_passed() -> None:
        raise DeadlineExceeded("deadline exceeded during refinement")

    with pytest.raises(DeadlineExceeded):
        pipeline.polish(scene.image, scene.K, [_result(scene.object_ids[0], scene.poses_gt[0])], 2,
                        check=deadline_passed)


def test_refine_runs_the_polish_after_the_passes(pipeline, scenes):
    scene = scenes[1]
    target = [RefineTarget(scene.object_ids[0], scene.poses_init[0])]
    plain, _, _ = pipeline.refine(scene.image, scene.K, target, RefineOptions(2, passes=2, return_trace=True))
    polished, times, _ = pipeline.refine(scene.image, scene.K, target,
                                         RefineOptions(2, passes=2, polish_iterations=1, return_trace=True))
    assert len(polished[0].trace) == len(plain[0].trace) + 1
    np.testing.assert_allclose(polished[0].trace[3], plain[0].pose, atol=1e-9)
    assert polished[0].passes == 2 and times.ms["polish"] > 0
