"""The PoseRefiner RPCs end to end: a real ``gmflow serve`` subprocess, real renders of
generated scenes, the shipped ONNX model, over a real channel."""

from __future__ import annotations

import json

import grpc
import numpy as np
import pytest

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service import __version__
from service.client import camera_message, image_message, pose_array, pose_message
from tests.support import ServerProcess, encode_image, make_scenes, pose_error, refine_errors, refine_request

NUM_SCENES = 20
TIMEOUT_S = 30.0
MIN_GAIN_M = 1e-4  # an improvement is at least 0.1 mm of ADD, not float noise


@pytest.fixture(scope="module")
def scenes(demo_catalog):
    """Single-object scenes, seeds 100..119 (the training noise model on the initial pose)."""
    return make_scenes(demo_catalog, NUM_SCENES, seed=100)


@pytest.fixture(scope="module")
def multi_scene(demo_catalog):
    """One image holding three different objects side by side."""
    return make_scenes(demo_catalog, 1, seed=7, object_ids=["1", "3", "5"])[0]


@pytest.fixture(scope="module")
def manifest(shipped_model_dir) -> dict:
    return json.loads((shipped_model_dir / "manifest.json").read_text())


def test_refinement_reduces_add_on_most_scenes(stub, scenes, demo_catalog):
    """The product claim: refined poses are closer to the truth than the initial ones."""
    before, after = refine_errors(stub, demo_catalog, scenes, TIMEOUT_S)
    improved, total = int(np.sum(after < before - MIN_GAIN_M)), len(scenes)
    summary = f"ADD(-S) mm before {np.round(1e3 * before, 1)}, after {np.round(1e3 * after, 1)}"
    print(f"\n{improved}/{total} improved; {summary}")
    assert improved >= 0.8 * total, f"only {improved}/{total} improved; {summary}"
    assert np.median(after) < np.median(before), summary


def test_refine_poses_batch_returns_one_result_per_object_in_order(stub, multi_scene):
    scene = multi_scene
    objects = [pb.ObjectPose(object_id=o, initial_pose=pose_message(p)) for o, p in zip(scene.object_ids, scene.poses_init)]
    request = pb.RefinePosesRequest(image=image_message(scene.image), camera=camera_message(scene.K), objects=objects,
                                    iterations=3, return_trace=True)
    forward = stub.RefinePoses(request, timeout=TIMEOUT_S)
    assert [r.object_id for r in forward.results] == scene.object_ids
    assert forward.iterations_run == 3
    assert all(len(r.trace) == 3 for r in forward.results)

    # Reversing the request reverses the results: each result belongs to its own object.
    request_reversed = pb.RefinePosesRequest()
    request_reversed.CopyFrom(request)
    del request_reversed.objects[:]
    request_reversed.objects.extend(reversed(objects))
    backward = stub.RefinePoses(request_reversed, timeout=TIMEOUT_S)
    assert [r.object_id for r in backward.results] == scene.object_ids[::-1]

    # Batched refinement gives each object the answer it gets alone (same crop, same render).
    for i, result in enumerate(forward.results):
        single = stub.RefinePose(refine_request(scene, i, iterations=3), timeout=TIMEOUT_S)
        batched, alone = pose_array(result.pose), pose_array(single.pose)
        np.testing.assert_allclose(batched[:3, :3], alone[:3, :3], atol=1e-3)
        np.testing.assert_allclose(batched[:3, 3], alone[:3, 3], atol=1e-4)
        np.testing.assert_allclose(pose_array(backward.results[2 - i].pose), batched, atol=1e-4)


def test_list_objects_describes_the_catalog(stub, demo_catalog):
    objects = stub.ListObjects(pb.ListObjectsRequest(), timeout=TIMEOUT_S).objects
    assert [o.object_id for o in objects] == demo_catalog.ids()
    for desc in objects:
        obj = demo_catalog.get(desc.object_id)
        assert desc.name == obj.info.name
        assert desc.diameter == pytest.approx(obj.info.diameter)
        assert 0.01 < desc.diameter < 1.0  # metres, not millimetres
        assert desc.symmetric == obj.info.symmetric
        assert desc.discrete_symmetries == len(obj.info.symmetries_discrete)
        assert desc.continuous_symmetries == len(obj.info.symmetries_continuous)
        assert desc.vertex_count == obj.vertex_count > 0
        assert desc.face_count == obj.face_count > 0


def test_server_info_reports_model_and_limits(stub, manifest):
    info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
    assert info.model == manifest["name"]
    assert info.input_size == manifest["input_size"]
    assert info.default_iterations == manifest["default_iterations"]
    assert len(info.model_sha256) == 64 and int(info.model_sha256, 16) >= 0
    assert info.max_iterations >= info.default_iterations
    assert 0 < info.default_track_iterations <= info.max_iterations
    assert info.max_image_pixels > 640 * 480
    assert info.max_objects_per_request >= 3
    assert info.version == __version__
    assert info.default_passes == 1  # the paper's one render per request
    assert info.max_passes >= 2
    assert info.default_polish_iterations == 0  # the polish is opt-in
    assert info.max_polish_iterations >= 1
    assert info.pose_readout == manifest.get("pose_readout", "head")


def test_return_trace_gives_the_pose_after_every_iteration(stub, scenes):
    resp = stub.RefinePose(refine_request(scenes[0], iterations=5, return_trace=True), timeout=TIMEOUT_S)
    assert resp.iterations_run == 5
    assert len(resp.trace) == 5
    np.testing.assert_array_equal(pose_array(resp.trace[-1]), pose_array(resp.pose))
    for p in resp.trace:
        rot = pose_array(p)[:3, :3]
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)

    without = stub.RefinePose(refine_request(scenes[0], iterations=5), timeout=TIMEOUT_S)
    assert len(without.trace) == 0
    np.testing.assert_array_equal(pose_array(without.pose), pose_array(resp.pose))


def test_timings_score_and_request_id_are_filled(stub, scenes, manifest):
    resp = stub.RefinePose(refine_request(scenes[1], request_id="robot-7-frame-42"), timeout=TIMEOUT_S)
    t = resp.timings
    for stage in ("decode_ms", "crop_ms", "render_ms", "encode_ms", "step_ms", "project_ms", "score_ms"):
        assert getattr(t, stage) > 0, stage
    assert t.queue_ms >= 0
    stages = t.decode_ms + t.crop_ms + t.render_ms + t.encode_ms + t.step_ms + t.project_ms + t.align_ms + t.score_ms
    assert stages <= t.total_ms * 1.01 + 0.1
    assert 0.0 <= resp.score <= 1.0
    assert resp.request_id == "robot-7-frame-42"
    assert resp.model == manifest["name"]

    generated = stub.RefinePose(refine_request(scenes[1]), timeout=TIMEOUT_S)
    assert len(generated.request_id) >= 8  # the server makes one when the client sends none


def test_pose_readout_flag_serves_the_head_readout(shipped_model_dir, scenes, demo_catalog, stub):
    """The default model reads out ``flow_pnp_visible_aligned_contour`` (its manifest);
    ``--pose-readout head`` serves the pose head's pose instead: no alignment runs (its stage
    time is 0, the default server's is not), the poses differ, and they still refine most scenes."""
    with ServerProcess("--pose-readout", "head", model=shipped_model_dir) as proc, proc.channel() as channel:
        head_stub = pb_grpc.PoseRefinerStub(channel)
        head = head_stub.RefinePose(refine_request(scenes[1]), timeout=TIMEOUT_S)
        aligned = stub.RefinePose(refine_request(scenes[1]), timeout=TIMEOUT_S)
        assert aligned.timings.align_ms > 0 and head.timings.align_ms == 0
        assert aligned.timings.contour_ms > 0 and head.timings.contour_ms == 0
        assert not np.array_equal(pose_array(aligned.pose), pose_array(head.pose))
        info = head_stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
        assert info.pose_readout == "head" and info.model == aligned.model
        # the calibration was fitted for the contour readout: the head readout serves the former score
        assert info.score_kind == "confirmed_consistency"
        before, after = refine_errors(head_stub, demo_catalog, scenes[:10], TIMEOUT_S)
    improved = int(np.sum(after < before - MIN_GAIN_M))
    assert improved >= 8, f"only {improved}/10 improved: before {before}, after {after}"


def test_zero_iterations_uses_the_server_default(stub, scenes):
    default = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S).default_iterations
    implicit = stub.RefinePose(refine_request(scenes[2], iterations=0), timeout=TIMEOUT_S)
    explicit = stub.RefinePose(refine_request(scenes[2], iterations=default), timeout=TIMEOUT_S)
    assert implicit.iterations_run == default
    np.testing.assert_array_equal(pose_array(implicit.pose), pose_array(explicit.pose))
    two = stub.RefinePose(refine_request(scenes[2], iterations=2), timeout=TIMEOUT_S)
    assert two.iterations_run == 2


def test_more_passes_render_again_and_continue_the_trace(stub, scenes, demo_catalog):
    """passes = 3: up to three render-and-refine passes of N steps each, the trace running on
    across them; pass 1 of it is the single-pass answer, an object whose pass scores
    ServerInfo.pass_stop_score stops there, and the best-scored pass answers.  On these scenes
    the extra passes must help on the whole (synth-v1: README); the per-scene ADD is printed
    for the record."""
    info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
    assert (info.pass_answer, info.pass_stop_score) == ("best_score", pytest.approx(0.9))
    one_pass, three_pass, passes_run = [], [], []
    for i, scene in enumerate(scenes[:8]):
        single = stub.RefinePose(refine_request(scene, iterations=4), timeout=TIMEOUT_S)
        resp = stub.RefinePose(refine_request(scene, iterations=4, passes=3, return_trace=True), timeout=TIMEOUT_S)
        assert single.passes_run == 1 and 1 <= resp.passes_run <= 3 and resp.iterations_run == 4
        assert len(resp.trace) == 4 * resp.passes_run
        np.testing.assert_allclose(pose_array(resp.trace[3]), pose_array(single.pose), atol=1e-6)
        pass_ends = [pose_array(resp.trace[4 * k + 3]) for k in range(resp.passes_run)]
        assert any(np.allclose(end, pose_array(resp.pose), atol=1e-9) for end in pass_ends)  # one pass answers
        if resp.passes_run == 1:
            assert single.score >= info.pass_stop_score - 1e-6  # it stopped because it already scored high
        else:
            assert resp.timings.render_ms > single.timings.render_ms  # rendered again
            assert resp.score >= single.score - 1e-6  # the best-scored pass answers, pass 1 included
        object_id, gt = scene.object_ids[0], scene.poses_gt[0]
        one_pass.append(pose_error(demo_catalog, object_id, pose_array(single.pose), gt))
        three_pass.append(pose_error(demo_catalog, object_id, pose_array(resp.pose), gt))
        passes_run.append(resp.passes_run)
    print(f"\nADD(-S) mm, 1 pass {np.round(1e3 * np.array(one_pass), 1)}, "
          f"3 passes {np.round(1e3 * np.array(three_pass), 1)}, passes run {passes_run}")
    assert max(passes_run) > 1
    assert np.median(three_pass) < np.median(one_pass)

    many = stub.RefinePoses(pb.RefinePosesRequest(image=image_message(scenes[0].image), camera=camera_message(scenes[0].K),
                                                  objects=[pb.ObjectPose(object_id=scenes[0].object_ids[0],
                                                                         initial_pose=pose_message(scenes[0].poses_init[0]))],
                                                  passes=2), timeout=TIMEOUT_S)
    assert [r.passes_run for r in many.results] == [min(passes_run[0], 2)]


def test_polish_iterations_run_the_classical_polish_after_the_last_pass(stub, scenes, demo_catalog):
    """polish_iterations = 2 after (up to) three passes: the trace gets the polish's poses after
    the passes' steps, the polish starts at the passes' answer, its time is reported, and an
    unset field means the server default (off).  On these well-visible scenes the polish must
    not make the median error worse (synth-v1's measured gain: README, "Polish"); the
    per-scene ADD is printed for the record."""
    passes, polished = [], []
    for scene in scenes[:6]:
        plain = stub.RefinePose(refine_request(scene, iterations=4, passes=3), timeout=TIMEOUT_S)
        assert plain.polish_updates == 0 and plain.timings.polish_ms == 0  # unset: the server default, off
        off = stub.RefinePose(refine_request(scene, iterations=4, passes=3, polish_iterations=0), timeout=TIMEOUT_S)
        np.testing.assert_array_equal(pose_array(off.pose), pose_array(plain.pose))
        resp = stub.RefinePose(refine_request(scene, iterations=4, passes=3, polish_iterations=2, return_trace=True),
                               timeout=TIMEOUT_S)
        assert resp.passes_run == plain.passes_run and 0 <= resp.polish_updates <= 2
        assert len(resp.trace) == 4 * resp.passes_run + 2  # the passes' steps, then the polish's
        np.testing.assert_array_equal(pose_array(resp.trace[-1]), pose_array(resp.pose))
        assert resp.timings.polish_ms > 0
        if resp.polish_updates == 0:
            np.testing.assert_allclose(pose_array(resp.pose), pose_array(plain.pose), atol=1e-9)
        object_id, gt = scene.object_ids[0], scene.poses_gt[0]
        passes.append(pose_error(demo_catalog, object_id, pose_array(plain.pose), gt))
        polished.append(pose_error(demo_catalog, object_id, pose_array(resp.pose), gt))
    print(f"\nADD(-S) mm, 3 passes {np.round(1e3 * np.array(passes), 1)}, + polish {np.round(1e3 * np.array(polished), 1)}")
    assert np.median(polished) <= np.median(passes)


def test_raw_png_and_jpeg_inputs(stub, scenes, demo_catalog):
    scene = scenes[3]
    raw = stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S)
    png = stub.RefinePose(refine_request(scene, image=pb.Image(encoded=encode_image(scene.image, ".png"))),
                          timeout=TIMEOUT_S)
    jpeg = stub.RefinePose(refine_request(scene, image=pb.Image(encoded=encode_image(scene.image, ".jpg"))),
                           timeout=TIMEOUT_S)
    # PNG is lossless: the server sees the very same pixels as the raw upload.
    np.testing.assert_allclose(pose_array(png.pose), pose_array(raw.pose), atol=1e-9)
    # JPEG changes pixels a little, and an iterative refinement carries that through its steps:
    # the answer moves by a fraction of the accuracy threshold (0.1 d), not to another solution.
    object_id, diameter = scene.object_ids[0], demo_catalog.info(scene.object_ids[0]).diameter
    for resp in (raw, jpeg):
        assert pose_error(demo_catalog, object_id, pose_array(resp.pose), scene.poses_gt[0]) < 0.1 * diameter
    assert pose_error(demo_catalog, object_id, pose_array(jpeg.pose), pose_array(raw.pose)) < 0.05 * diameter


def test_unknown_rpc_method_is_unimplemented(server):
    with server.channel() as channel:
        call = channel.unary_unary("/gmflow.v1.PoseRefiner/NoSuchMethod")
        with pytest.raises(grpc.RpcError) as err:
            call(b"", timeout=TIMEOUT_S)
    assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED
