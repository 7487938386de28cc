"""``TrackPose``: a bidirectional stream over a short generated video of one object moving
smoothly; each frame is refined from the previous result, ``reset_pose`` restarts from a given
pose, and malformed streams are refused with their documented codes."""

from __future__ import annotations

from dataclasses import dataclass

import grpc
import numpy as np
import pytest

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service import geometry as geo
from service.client import camera_message, image_message, pose_array, pose_message
from service.config import ServerConfig
from service.rendering import Lighting, Renderer, SceneItem
from service.scenes import FOCAL, HEIGHT, WIDTH, background, perturb, random_rotation
from tests.support import ServerProcess, pose_error, scrape_metrics

SERVER_WORKERS = 1  # the conftest server fixture: one worker, calls run one at a time

OBJECT_ID = "2"
NUM_FRAMES = 8
TIMEOUT_S = 60.0
STEP_ROTATION_DEG = 2.0  # motion between consecutive frames
STEP_TRANSLATION_M = np.array([0.004, -0.002, 0.005])


@dataclass
class Video:
    frames: list[np.ndarray]  # (H, W, 3) uint8 RGB
    poses_gt: list[np.ndarray]  # 4x4 object-to-camera per frame
    K: np.ndarray
    initial_pose: np.ndarray  # perturbed pose of frame 0 (what the robot knows at start)


def make_video(catalog, seed: int = 5, gone_from: int | None = None) -> Video:
    """The object turning about a fixed axis and drifting, on a fixed cluttered background; from
    frame ``gone_from`` on (if given) the object has left the image: only the background is seen."""
    rng = np.random.default_rng(seed)
    K = np.array([[FOCAL, 0, WIDTH / 2 - 0.5], [0, FOCAL, HEIGHT / 2 - 0.5], [0, 0, 1.0]])
    axis = rng.normal(size=3)
    step_rotation = geo.euler_to_matrix(np.radians(STEP_ROTATION_DEG) * axis / np.linalg.norm(axis))
    pose = geo.make_pose(random_rotation(rng), np.array([-0.02, 0.01, 0.55]))
    mesh = catalog.get(OBJECT_ID).mesh
    backdrop = background(rng)
    frames, poses = [], []
    with Renderer(WIDTH, HEIGHT) as renderer:
        for _ in range(NUM_FRAMES):
            rendered = renderer.render([SceneItem(OBJECT_ID, mesh, pose)], K, WIDTH, HEIGHT, lighting=Lighting())
            gone = gone_from is not None and len(frames) >= gone_from
            image = np.where(rendered.mask[..., None] & (not gone), rendered.rgb, backdrop).astype(np.float64)
            frames.append(np.clip(image + rng.normal(scale=3.0, size=image.shape), 0, 255).astype(np.uint8))
            poses.append(pose)
            pose = geo.make_pose(step_rotation @ pose[:3, :3], pose[:3, 3] + STEP_TRANSLATION_M)
    initial = perturb(poses[0], rng, rot_sigma_deg=5.0, trans_sigma_m=(0.005, 0.005, 0.02))
    return Video(frames, poses, K, initial)


@pytest.fixture(scope="module")
def video(demo_catalog) -> Video:
    return make_video(demo_catalog)


def start_message(video: Video, iterations: int = 0, object_id: str = OBJECT_ID,
                  polish_iterations: int | None = None) -> pb.TrackPoseRequest:
    return pb.TrackPoseRequest(start=pb.TrackStart(object_id=object_id, camera=camera_message(video.K),
                                                   initial_pose=pose_message(video.initial_pose),
                                                   iterations=iterations, polish_iterations=polish_iterations))


def frame_message(video: Video, index: int, reset_pose: np.ndarray | None = None) -> pb.TrackPoseRequest:
    frame = pb.TrackFrame(image=image_message(video.frames[index]), frame_id=1000 + index)
    if reset_pose is not None:
        frame.reset_pose.CopyFrom(pose_message(reset_pose))
    return pb.TrackPoseRequest(frame=frame)


def track(stub, video: Video) -> tuple[grpc.Call, list]:
    requests = [start_message(video)] + [frame_message(video, i) for i in range(NUM_FRAMES)]
    call = stub.TrackPose(iter(requests), timeout=TIMEOUT_S)
    return call, list(call)


def test_tracking_follows_the_motion_without_losing_the_object(stub, video, demo_catalog):
    """What the shipped model achieves (README, issue 3): each frame's refinement absorbs the
    motion since the previous frame, and the error stays bounded (no drift, not lost)."""
    diameter = demo_catalog.info(OBJECT_ID).diameter
    call, responses = track(stub, video)
    assert call.code() == grpc.StatusCode.OK
    refined = [pose_array(r.pose) for r in responses]
    errors = np.array([pose_error(demo_catalog, OBJECT_ID, p, gt) for p, gt in zip(refined, video.poses_gt)])
    # carried over unrefined: the previous frame's result (frame 0: the initial pose) against this frame's truth
    carried = np.array([pose_error(demo_catalog, OBJECT_ID, p, gt)
                        for p, gt in zip([video.initial_pose] + refined[:-1], video.poses_gt)])
    summary = f"ADD (mm) refined {np.round(1e3 * errors, 1)}, carried over {np.round(1e3 * carried, 1)}"
    assert errors.mean() < carried.mean(), summary
    assert errors.max() < 0.3 * diameter, summary


@pytest.mark.parametrize("iterations", [
    pytest.param(0, id="server-default"),  # --track-iterations, 8
    pytest.param(4, id="N4"),  # RefinePose's default; the stage-5 weights drifted past 0.1 d here
])
def test_tracking_keeps_the_error_low_frame_after_frame(stub, server, video, demo_catalog, iterations):
    diameter = demo_catalog.info(OBJECT_ID).diameter
    before = scrape_metrics(server.metrics_url).value("grpc_server_handled_total", grpc_method="TrackPose",
                                                      grpc_code="OK")
    requests = [start_message(video, iterations)] + [frame_message(video, i) for i in range(NUM_FRAMES)]
    call = stub.TrackPose(iter(requests), timeout=TIMEOUT_S)
    responses = list(call)
    assert call.code() == grpc.StatusCode.OK  # the stream ended cleanly
    assert [r.frame_id for r in responses] == [1000 + i for i in range(NUM_FRAMES)]
    errors = [pose_error(demo_catalog, OBJECT_ID, pose_array(r.pose), gt) for r, gt in zip(responses, video.poses_gt)]
    # Motion per frame (2 deg, ~7 mm) is what tracking must absorb; the ADD-0.1d criterion holds
    # on every frame, so the track neither drifts nor gets lost.
    assert max(errors) < 0.1 * diameter, f"ADD per frame (mm): {np.round(1e3 * np.array(errors), 1)}"
    # The fixture's server runs the defaults, and GetServerInfo reports TrackPose's.
    reported_default = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S).default_track_iterations
    assert reported_default == ServerConfig().track_iterations
    expected_iterations = iterations or reported_default
    for r in responses:
        assert r.iterations_run == expected_iterations and 0.0 <= r.score <= 1.0 and r.timings.total_ms > 0
    after = scrape_metrics(server.metrics_url).value("grpc_server_handled_total", grpc_method="TrackPose",
                                                     grpc_code="OK")
    assert after == before + 1


def test_tracking_with_the_polish_follows_closer(shipped_model_dir, video, demo_catalog):
    """polish_iterations in TrackStart: every frame is polished and the next starts from the
    polished pose.  On this video (textured, fully visible) the polish must lower the mean error
    of the pose head's readout.  (With the aligned readout the default model ships, the frames
    are already tracked to ~0.6 mm here and one polish iteration does not get closer: 0.58
    against 0.65 mm mean when measured, so that pairing is not asserted.)"""
    with ServerProcess("--pose-readout", "head", model=shipped_model_dir, workers=1) as proc, \
            proc.channel() as channel:
        stub = pb_grpc.PoseRefinerStub(channel)

        def run(polish):
            requests = [start_message(video, 4, polish_iterations=polish)] + [frame_message(video, i)
                                                                              for i in range(NUM_FRAMES)]
            call = stub.TrackPose(iter(requests), timeout=TIMEOUT_S)
            responses = list(call)
            assert call.code() == grpc.StatusCode.OK
            errors = [pose_error(demo_catalog, OBJECT_ID, pose_array(r.pose), gt)
                      for r, gt in zip(responses, video.poses_gt)]
            return np.array(errors), responses

        plain, plain_responses = run(None)
        polished, responses = run(1)
    assert all(r.polish_updates == 0 and r.timings.polish_ms == 0 for r in plain_responses)
    assert all(r.timings.polish_ms > 0 and r.polish_updates <= 1 for r in responses)
    summary = f"ADD (mm) N=4 {np.round(1e3 * plain, 1)}, + polish {np.round(1e3 * polished, 1)}"
    print("\n" + summary)
    assert polished.mean() < plain.mean(), summary


def test_a_track_whose_object_leaves_the_image_is_lost_and_does_not_drift(stub, demo_catalog):
    """Frames 0-3 show the object, 4-7 only the background: the empty frames are reported lost
    and return the last trusted pose (frame 3's) unchanged; a reset_pose re-seeds the track."""
    video = make_video(demo_catalog, gone_from=4)
    requests = [start_message(video)] + [frame_message(video, i) for i in range(NUM_FRAMES)] + [
        frame_message(video, 0, reset_pose=video.initial_pose)]
    responses = list(stub.TrackPose(iter(requests), timeout=TIMEOUT_S))
    info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
    scores = [round(r.score, 3) for r in responses]
    assert [r.lost for r in responses] == [False] * 4 + [True] * 4 + [False], f"scores {scores}"
    assert all(r.score < info.track_lost_score for r in responses[4:8]), scores
    trusted = pose_array(responses[3].pose)
    for r in responses[4:8]:
        np.testing.assert_array_equal(pose_array(r.pose), trusted)  # kept, not drifting over the background
    diameter = demo_catalog.info(OBJECT_ID).diameter
    assert pose_error(demo_catalog, OBJECT_ID, trusted, video.poses_gt[3]) < 0.1 * diameter
    assert pose_error(demo_catalog, OBJECT_ID, pose_array(responses[8].pose), video.poses_gt[0]) < 0.1 * diameter


def test_each_frame_is_refined_from_the_previous_result_and_reset_pose_restarts(stub, video):
    """Frame k of a stream gives exactly what RefinePose gives on (frame k, previous result);
    a frame with ``reset_pose`` is refined from that pose instead."""
    iterations = 2
    reset_to = video.poses_gt[1]
    requests = [start_message(video, iterations), frame_message(video, 0), frame_message(video, 1, reset_to),
                frame_message(video, 2)]
    responses = list(stub.TrackPose(iter(requests), timeout=TIMEOUT_S))
    assert len(responses) == 3

    def refine(index: int, pose: np.ndarray) -> np.ndarray:
        req = pb.RefinePoseRequest(object_id=OBJECT_ID, image=image_message(video.frames[index]),
                                   camera=camera_message(video.K), initial_pose=pose_message(pose),
                                   iterations=iterations)
        return pose_array(stub.RefinePose(req, timeout=TIMEOUT_S).pose)

    tracked = [pose_array(r.pose) for r in responses]
    np.testing.assert_allclose(tracked[0], refine(0, video.initial_pose), atol=1e-6)
    np.testing.assert_allclose(tracked[1], refine(1, reset_to), atol=1e-6)
    np.testing.assert_allclose(tracked[2], refine(2, tracked[1]), atol=1e-6)
    assert all(r.iterations_run == iterations for r in responses)


def test_a_stream_with_only_a_start_ends_cleanly(stub, video):
    call = stub.TrackPose(iter([start_message(video)]), timeout=TIMEOUT_S)
    assert list(call) == []
    assert call.code() == grpc.StatusCode.OK


def _refused(stub, requests: list[pb.TrackPoseRequest]) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as err:
        list(stub.TrackPose(iter(requests), timeout=TIMEOUT_S))
    return err.value


def test_a_frame_before_the_start_is_invalid_argument(stub, video):
    err = _refused(stub, [frame_message(video, 0), start_message(video)])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith("message[0]") and "start" in err.details()


def test_an_empty_message_is_invalid_argument(stub, video):
    err = _refused(stub, [pb.TrackPoseRequest()])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith("message[0]")


def test_a_bad_start_is_refused_with_its_field(stub, video):
    err = _refused(stub, [start_message(video, object_id="31337"), frame_message(video, 0)])
    assert err.code() == grpc.StatusCode.NOT_FOUND

    no_pose = start_message(video)
    no_pose.start.ClearField("initial_pose")
    err = _refused(stub, [no_pose, frame_message(video, 0)])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith("start.initial_pose")

    too_many = start_message(video, iterations=10_000)
    err = _refused(stub, [too_many])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("iterations")

    too_much_polish = start_message(video, polish_iterations=10_000)
    err = _refused(stub, [too_much_polish])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("start.polish_iterations")


def test_a_bad_frame_is_refused_after_the_good_ones_were_answered(stub, video):
    bad_frame = frame_message(video, 1)
    bad_frame.frame.image.encoded = b"garbage"
    call = stub.TrackPose(iter([start_message(video, 1), frame_message(video, 0), bad_frame]), timeout=TIMEOUT_S)
    answered = []
    with pytest.raises(grpc.RpcError) as err:
        for response in call:
            answered.append(response.frame_id)
    assert answered == [1000]
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith("image.encoded")

    bad_reset = frame_message(video, 1, reset_pose=video.poses_gt[1])
    bad_reset.frame.reset_pose.rotation[0] = float("nan")
    err = _refused(stub, [start_message(video, 1), bad_reset])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith("frame.reset_pose.rotation")
