"""Multi-start refinement (service.starts): the starting poses, the consensus pick, and the
pipeline keeping one result per object built from them (the shipped ONNX model, real renders)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service import geometry as geo
from service.errors import InvalidArgument
from service.model import OnnxRefinerModel
from service.pipeline import RefinementPipeline, RefineTarget, StageTimes
from service.rendering import RendererPool
from service.starts import MAX_STARTS, START_TURN_DEG, consensus_pick, start_poses
from tests.support import make_scenes

ITERATIONS = 3


def test_start_poses_turn_the_initial_rotation_out_of_plane_and_keep_the_translation():
    init = geo.make_pose(geo.euler_to_matrix(np.deg2rad([10.0, -20.0, 30.0])), [0.05, -0.02, 0.7])
    starts = start_poses(init, MAX_STARTS)
    assert len(starts) == MAX_STARTS == 5
    np.testing.assert_array_equal(starts[0], init)
    axes = []
    for pose in starts[1:]:
        np.testing.assert_array_equal(pose[:3, 3], init[:3, 3])
        assert geo.rotation_angle_deg(pose[:3, :3], init[:3, :3]) == pytest.approx(START_TURN_DEG)
        rotvec = cv2.Rodrigues(pose[:3, :3] @ init[:3, :3].T)[0].ravel()  # the turn, camera frame
        axes.append(np.round(rotvec / np.linalg.norm(rotvec)).astype(int).tolist())
    assert axes == [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]  # about camera +x, -x, +y, -y
    assert len(start_poses(init, 1)) == 1 and len(start_poses(init, 3)) == 3
    for bad in (0, MAX_STARTS + 1):
        with pytest.raises(ValueError, match="starts"):
            start_poses(init, bad)


def test_the_consensus_pick_is_the_pose_most_results_agree_with():
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    diameter = 0.1
    right = geo.make_pose(np.eye(3), [0.0, 0.0, 0.7])
    near = geo.make_pose(np.eye(3), [0.002, 0.0, 0.7])  # 0.02 d from `right`: agrees with it
    off = geo.make_pose(np.eye(3), [0.03, 0.0, 0.7])  # 0.3 d away
    far = geo.make_pose(np.eye(3), [0.0, 0.03, 0.8])
    # the wrong poses score higher, yet two results agree on the right one
    assert consensus_pick([off, right, far, near], [0.9, 0.3, 0.8, 0.2], points, diameter, False) == 1
    # no two agree: the highest score
    assert consensus_pick([off, right, far], [0.2, 0.3, 0.8], points, diameter, False) == 2


@pytest.fixture(scope="module")
def pipeline(shipped_model_dir, demo_catalog):
    model = OnnxRefinerModel(str(shipped_model_dir), intra_op_threads=2)
    renderers = RendererPool(model.spec.input_size, model.spec.input_size)
    yield RefinementPipeline(model, demo_catalog, renderers)
    renderers.close()


def test_the_pipeline_refines_every_start_and_keeps_the_consensus(pipeline, demo_catalog):
    scene = make_scenes(demo_catalog, 1, seed=23, object_ids=["2", "4"])[0]
    targets = [RefineTarget(oid, pose) for oid, pose in zip(scene.object_ids, scene.poses_init)]
    picked, times, ran = pipeline.refine(scene.image, scene.K, targets, ITERATIONS, starts=3)
    assert ran == ITERATIONS and [r.object_id for r in picked] == scene.object_ids
    for target, result in zip(targets, picked):
        # the same starts refined one by one, and the same pick
        prepared = [pipeline.prepare(scene.image, scene.K, RefineTarget(target.object_id, s), StageTimes())
                    for s in start_poses(target.initial_pose, 3)]
        alone, _, _ = pipeline.iterate(prepared, ITERATIONS)
        obj = demo_catalog.get(target.object_id)
        k = consensus_pick([r.pose for r in alone], [r.score for r in alone], obj.points, obj.info.diameter,
                           obj.info.symmetric)
        np.testing.assert_allclose(result.pose, alone[k].pose, atol=1e-6)
        assert result.score == pytest.approx(alone[k].score, abs=1e-6)
    assert all(r.passes == 1 for r in picked) and times.ms["render"] > 0
    plain, _, _ = pipeline.refine(scene.image, scene.K, targets, ITERATIONS)
    one, _, _ = pipeline.refine(scene.image, scene.K, targets, ITERATIONS, starts=1)  # one start: the plain refinement
    for a, b in zip(plain, one):
        np.testing.assert_array_equal(a.pose, b.pose)


class InitialOnlyPipeline(RefinementPipeline):
    """The real pipeline, except that every pose but the scene's initial ones cannot be
    prepared, as a turned start whose object leaves the image cannot."""

    initial: list[np.ndarray] = []

    def prepare(self, image, K, target, times, field_prefix="initial_pose"):
        if not any(np.array_equal(target.initial_pose, p) for p in self.initial):
            raise InvalidArgument(field_prefix, "the object projects wholly outside the image")
        return super().prepare(image, K, target, times, field_prefix)


def test_a_start_that_cannot_be_prepared_is_skipped_not_fatal(pipeline, demo_catalog):
    scene = make_scenes(demo_catalog, 1, seed=24, object_ids=["1"])[0]
    only = InitialOnlyPipeline(pipeline.model, demo_catalog, pipeline.renderers)
    only.initial = [scene.poses_init[0]]
    target = [RefineTarget("1", scene.poses_init[0])]
    skipped, _, _ = only.refine(scene.image, scene.K, target, ITERATIONS, starts=MAX_STARTS)
    plain, _, _ = pipeline.refine(scene.image, scene.K, target, ITERATIONS)
    np.testing.assert_allclose(skipped[0].pose, plain[0].pose, atol=1e-9)  # the initial start alone
