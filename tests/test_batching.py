"""Dynamic batching (service.batching) with the shipped ONNX model and real renders: concurrent
calls merged into one batch get the poses they would get alone, a member whose deadline passes
inside a batch is answered with its own error while the others finish, a call whose deadline
passes while it waits leaves the queue, and a real server with --max-batch reports its batches."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.batching import BatchingConfig
from service.errors import DeadlineExceeded
from service.model import OnnxRefinerModel
from service.pipeline import RefinementPipeline, RefineOptions, RefineTarget, StageTimes
from service.rendering import RendererPool
from tests.support import ServerProcess, make_scenes, refine_request, scrape_metrics

ITERATIONS = 3
CALLS = 4


@pytest.fixture(scope="module")
def model(shipped_model_dir):
    return OnnxRefinerModel(str(shipped_model_dir), intra_op_threads=2)


@pytest.fixture(scope="module")
def scenes(demo_catalog):
    return make_scenes(demo_catalog, CALLS, seed=31)


def _pipeline(model, catalog, batching=None, observe=lambda objects, calls: None):
    renderers = RendererPool(model.spec.input_size, model.spec.input_size)
    return RefinementPipeline(model, catalog, renderers, batching=batching, observe_batch=observe), renderers


def _targets(scene):
    return [RefineTarget(oid, pose) for oid, pose in zip(scene.object_ids, scene.poses_init)]


def _close_poses(a: np.ndarray, b: np.ndarray) -> None:
    np.testing.assert_allclose(a[:3, :3], b[:3, :3], atol=1e-5, rtol=0)  # per rotation entry
    np.testing.assert_allclose(a[:3, 3], b[:3, 3], atol=1e-6, rtol=0)  # metres


@pytest.fixture(scope="module")
def alone(model, demo_catalog, scenes):
    """Each scene refined on its own, no batcher."""
    pipeline, renderers = _pipeline(model, demo_catalog)
    try:
        return [pipeline.refine(s.image, s.K, _targets(s), RefineOptions(ITERATIONS))[0] for s in scenes]
    finally:
        renderers.close()


def test_concurrent_calls_merged_into_one_batch_get_the_poses_they_get_alone(model, demo_catalog, scenes, alone):
    batches = []
    # a long delay, so that every call joins the first batch
    pipeline, renderers = _pipeline(model, demo_catalog, BatchingConfig(max_objects=16, max_delay_s=2.0),
                                    lambda objects, calls: batches.append((objects, calls)))
    try:
        with ThreadPoolExecutor(CALLS) as pool:
            futures = [pool.submit(pipeline.refine, s.image, s.K, _targets(s), RefineOptions(ITERATIONS)) for s in scenes]
            outcomes = [f.result(timeout=120) for f in futures]
    finally:
        pipeline.close()
        renderers.close()
    assert sum(calls for _, calls in batches) == CALLS and max(calls for _, calls in batches) > 1
    for (results, times, n), expected in zip(outcomes, alone):
        assert n == ITERATIONS and times.ms["step"] > 0
        for got, want in zip(results, expected):
            _close_poses(got.pose, want.pose)
            assert got.score == pytest.approx(want.score, abs=1e-4)


def test_a_batch_never_exceeds_its_object_bound(model, demo_catalog, scenes):
    batches = []
    pipeline, renderers = _pipeline(model, demo_catalog, BatchingConfig(max_objects=2, max_delay_s=0.5),
                                    lambda objects, calls: batches.append(objects))
    try:
        with ThreadPoolExecutor(CALLS) as pool:
            list(pool.map(lambda s: pipeline.refine(s.image, s.K, _targets(s), RefineOptions(1)), scenes))
    finally:
        pipeline.close()
        renderers.close()
    assert sum(batches) == CALLS and max(batches) <= 2


def test_a_member_whose_deadline_passes_inside_a_batch_gets_its_error_and_the_others_finish(
        model, demo_catalog, scenes, alone):
    pipeline, renderers = _pipeline(model, demo_catalog, BatchingConfig(max_objects=16, max_delay_s=2.0))
    checks = {"count": 0}

    def expires_after_the_first_step():
        checks["count"] += 1
        if checks["count"] > 2:  # the loop checks before the encoder and before each step
            raise DeadlineExceeded("deadline exceeded during refinement")

    try:
        with ThreadPoolExecutor(CALLS) as pool:
            doomed = pool.submit(pipeline.refine, scenes[0].image, scenes[0].K, _targets(scenes[0]),
                                 RefineOptions(ITERATIONS), expires_after_the_first_step)
            others = [pool.submit(pipeline.refine, s.image, s.K, _targets(s), RefineOptions(ITERATIONS))
                      for s in scenes[1:]]
            with pytest.raises(DeadlineExceeded):
                doomed.result(timeout=120)
            for f, expected in zip(others, alone[1:]):
                for got, want in zip(f.result(timeout=120)[0], expected):
                    _close_poses(got.pose, want.pose)
    finally:
        pipeline.close()
        renderers.close()


def test_a_call_whose_deadline_passes_while_it_waits_leaves_the_queue(model, demo_catalog, scenes):
    batches = []
    pipeline, renderers = _pipeline(model, demo_catalog, BatchingConfig(max_objects=16, max_delay_s=1.0),
                                    lambda objects, calls: batches.append(calls))
    prepared = pipeline.prepare(scenes[0].image, scenes[0].K, _targets(scenes[0])[0], StageTimes())
    waited = threading.Event()

    def expired():
        waited.set()
        raise DeadlineExceeded("deadline exceeded while queued")

    try:
        with pytest.raises(DeadlineExceeded):
            pipeline.iterate([prepared], ITERATIONS, check=expired)
        assert waited.is_set()
        # the next call is batched alone: the expired one is not in its batch
        results, _, _ = pipeline.iterate([prepared], 1)
        assert len(results) == 1 and batches == [1]
    finally:
        pipeline.close()
        renderers.close()


def _served_poses(shipped_model_dir, scenes, *flags: str):
    """The poses a server with ``flags`` returns for ``scenes``, called concurrently, and its metrics."""
    with ServerProcess(*flags, model=shipped_model_dir, workers=CALLS, ort_threads=2) as proc:
        with proc.channel() as channel:
            stub = pb_grpc.PoseRefinerStub(channel)
            with ThreadPoolExecutor(CALLS) as pool:
                responses = list(pool.map(lambda s: stub.RefinePose(refine_request(s, iterations=ITERATIONS),
                                                                     timeout=60), scenes))
        metrics = scrape_metrics(proc.metrics_url)
    poses = []
    for response in responses:
        pose = np.eye(4)
        pose[:3, :3] = np.reshape(response.pose.rotation, (3, 3))
        pose[:3, 3] = response.pose.translation
        poses.append(pose)
    return poses, metrics


def test_a_server_with_batching_answers_concurrent_calls_and_reports_its_batches(shipped_model_dir, scenes):
    """Against the same server unbatched: the request path (the pose through the proto and its
    orthonormalisation) changes the inputs by rounding, which a refinement near a RANSAC or an
    alignment decision can turn into a different result; batching must change nothing more."""
    unbatched, _ = _served_poses(shipped_model_dir, scenes, "--max-batch", "1")
    batched, metrics = _served_poses(shipped_model_dir, scenes, "--max-batch", "8", "--max-batch-delay-ms", "100")
    for pose, expected in zip(batched, unbatched):
        _close_poses(pose, expected)
    assert metrics.value("gmflow_batch_calls_count") >= 1
    assert metrics.value("gmflow_batch_calls_sum") == CALLS
    assert metrics.value("gmflow_batch_objects_count") < CALLS  # some calls shared a batch
