"""The score and the never-worse guard through the API: a real server, the shipped model and its
calibration (docs/api.md, "Score" and "Never worse")."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.calibration import CALIBRATED_KIND, CALIBRATION_FILE
from service.client import camera_message, image_message, pose_array, pose_message
from service.config import ServerConfig
from service.scenes import background
from tests.support import ServerProcess, make_scenes, refine_request

SERVER_WORKERS = 1
TIMEOUT_S = 60.0
# docs/api.md's re-detect band (score < 0.1): a client told the object is missing looks again
MISSING_OBJECT_MAX_SCORE = 0.1


@pytest.fixture(scope="module")
def scenes(demo_catalog):
    """Plain scenes, occluded ones and far-off starts: refinements that end better and worse."""
    return (make_scenes(demo_catalog, 4, seed=300) + make_scenes(demo_catalog, 4, seed=310, occluded=True)
            + make_scenes(demo_catalog, 6, seed=320, rot_sigma_deg=45.0))


def test_server_info_says_what_the_score_means(stub):
    info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
    assert info.score_kind == CALIBRATED_KIND  # the shipped model folder has a calibration for its readout
    assert info.never_worse is False  # --never-worse is off by default
    assert info.track_lost_score == pytest.approx(ServerConfig().track_lost_score)


def test_the_readout_without_the_contour_stage_serves_its_own_calibrated_score(shipped_model_dir, stub, scenes):
    """``--pose-readout flow_pnp_visible_aligned`` (faster, no contour stage) on the default
    model: the folder's calibration for that readout, so the score is still a probability, and
    a different one from the default readout's for the same request."""
    with ServerProcess("--pose-readout", "flow_pnp_visible_aligned", model=shipped_model_dir, workers=1) as proc, \
            proc.channel() as channel:
        aligned = pb_grpc.PoseRefinerStub(channel)
        info = aligned.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
        assert (info.pose_readout, info.score_kind) == ("flow_pnp_visible_aligned", CALIBRATED_KIND)
        fast = aligned.RefinePose(refine_request(scenes[0]), timeout=TIMEOUT_S)
    default = stub.RefinePose(refine_request(scenes[0]), timeout=TIMEOUT_S)
    assert fast.timings.contour_ms == 0 and default.timings.contour_ms > 0
    assert 0.0 <= fast.score <= 1.0 and fast.score != default.score


def test_a_missing_object_scores_near_zero(stub, scenes):
    """The image holds only background where the initial pose puts the object."""
    for seed, scene in enumerate(scenes[:3]):
        empty = np.clip(background(np.random.default_rng(seed)) + np.random.default_rng(seed).normal(
            scale=3.0, size=scene.image.shape), 0, 255).astype(np.uint8)
        response = stub.RefinePose(refine_request(scene, image=image_message(empty)), timeout=TIMEOUT_S)
        assert response.score < MISSING_OBJECT_MAX_SCORE, response.score


def test_never_worse_returns_the_initial_pose_exactly_when_it_says_so(stub, scenes):
    """The shipped calibration's guard: a result is the initial pose exactly when initial_kept
    says so, and otherwise the very pose the unguarded request gets (whichever of the two the
    scenes give; the guarded server below makes sure the first happens)."""
    for scene in scenes:
        plain = stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S)
        guarded = stub.RefinePose(refine_request(scene, never_worse=True), timeout=TIMEOUT_S)
        assert not plain.initial_kept
        assert guarded.initial_better == plain.initial_better  # the same judgment, whether acted on or not
        assert guarded.initial_kept == guarded.initial_better
        if guarded.initial_kept:
            np.testing.assert_allclose(pose_array(guarded.pose), scene.poses_init[0], atol=1e-9)
        else:
            np.testing.assert_array_equal(pose_array(guarded.pose), pose_array(plain.pose))
            assert guarded.score == plain.score
        explicit_off = stub.RefinePose(refine_request(scene, never_worse=False), timeout=TIMEOUT_S)
        np.testing.assert_array_equal(pose_array(explicit_off.pose), pose_array(plain.pose))


def _guard_always(source: Path, target: Path) -> Path:
    """The model folder with its calibration's worse head answering 1 for everything: every
    refinement is judged worse than its start (the sha256 in the manifest updated)."""
    target.mkdir()
    for path in source.iterdir():
        if path.suffix == ".onnx":
            os.symlink(path, target / path.name)
        elif path.name.startswith("score_calibration-"):  # the other readouts' calibrations, as they are
            (target / path.name).write_bytes(path.read_bytes())
    calibration = json.loads((source / CALIBRATION_FILE).read_text())
    worse = calibration["heads"]["worse"]
    worse["iso_y"] = [1.0] * len(worse["iso_y"])
    (target / CALIBRATION_FILE).write_text(json.dumps(calibration))
    manifest = json.loads((source / "manifest.json").read_text())
    manifest["sha256"][CALIBRATION_FILE] = hashlib.sha256((target / CALIBRATION_FILE).read_bytes()).hexdigest()
    (target / "manifest.json").write_text(json.dumps(manifest))
    return target


@pytest.fixture(scope="module")
def guarded_stub(shipped_model_dir, tmp_path_factory):
    """A server whose guard judges every start pose better, with --never-worse on by default."""
    model = _guard_always(shipped_model_dir, tmp_path_factory.mktemp("guard") / "model")
    with ServerProcess("--never-worse", "true", model=model, workers=1) as proc, proc.channel() as channel:
        yield pb_grpc.PoseRefinerStub(channel)


def test_a_kept_initial_pose_is_returned_exactly_and_flagged(guarded_stub, scenes):
    assert guarded_stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S).never_worse
    for scene in scenes[:4]:
        unset = guarded_stub.RefinePose(refine_request(scene, return_trace=True), timeout=TIMEOUT_S)  # the default: on
        assert unset.initial_kept and unset.initial_better
        np.testing.assert_allclose(pose_array(unset.pose), scene.poses_init[0], atol=1e-9)
        assert len(unset.trace) == unset.iterations_run  # the trace is still the refinement's
        off = guarded_stub.RefinePose(refine_request(scene, never_worse=False, return_trace=True), timeout=TIMEOUT_S)
        assert not off.initial_kept and off.initial_better
        np.testing.assert_array_equal(pose_array(off.pose), pose_array(off.trace[-1]))
        np.testing.assert_array_equal(pose_array(unset.trace[-1]), pose_array(off.trace[-1]))


def test_never_worse_is_per_object_in_refine_poses(guarded_stub, scenes):
    """The same object three times in one batch: guarded, unset (this server's default: on), off."""
    scene = scenes[0]
    pose = pose_message(scene.poses_init[0])
    objects = [pb.ObjectPose(object_id=scene.object_ids[0], initial_pose=pose, never_worse=True),
               pb.ObjectPose(object_id=scene.object_ids[0], initial_pose=pose),
               pb.ObjectPose(object_id=scene.object_ids[0], initial_pose=pose, never_worse=False)]
    response = guarded_stub.RefinePoses(pb.RefinePosesRequest(image=image_message(scene.image),
                                                              camera=camera_message(scene.K), objects=objects),
                                        timeout=TIMEOUT_S)
    assert [r.initial_kept for r in response.results] == [True, True, False]
    assert all(r.initial_better for r in response.results)
    for r in response.results[:2]:
        np.testing.assert_allclose(pose_array(r.pose), scene.poses_init[0], atol=1e-9)
    assert not np.allclose(pose_array(response.results[2].pose), scene.poses_init[0])
