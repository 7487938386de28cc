"""Admission of bad input over a real channel: each malformed request gets its documented
status code and a message that starts with the offending field's path (the proto's error
contract), and none disturbs the requests around it.  The INTERNAL mapping, which no valid
client input can reach, is unit-tested on the interceptor with a fake handler context."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Callable

import grpc
import numpy as np
import pytest

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service import errors
from service.client import pose_array
from service.interceptor import ErrorMappingInterceptor
from service.telemetry import Telemetry
from tests.support import ServerProcess, encode_image, make_scenes, refine_request, scrape_metrics

MAX_ITERATIONS = 8
MAX_PASSES = 4  # the server default
MAX_POLISH = 3  # the server default
MAX_OBJECTS = 3
MAX_PIXELS = 640 * 480
MAX_MESSAGE_MB = 1  # a raw 640x480 image (0.92 MB) still fits
TIMEOUT_S = 30.0
INVALID = grpc.StatusCode.INVALID_ARGUMENT


@pytest.fixture(scope="module")
def server(shipped_model_dir):
    with ServerProcess("--max-iterations", str(MAX_ITERATIONS), "--max-objects-per-request", str(MAX_OBJECTS),
                       "--max-image-pixels", str(MAX_PIXELS), "--max-message-mb", str(MAX_MESSAGE_MB),
                       model=shipped_model_dir, workers=2) as proc:
        yield proc


@pytest.fixture(scope="module")
def channel(server):
    # The client may send more than the server accepts: the server must refuse it itself.
    with server.channel(options=[("grpc.max_send_message_length", 64 * 2**20)]) as ch:
        yield ch


@pytest.fixture(scope="module")
def stub(channel):
    return pb_grpc.PoseRefinerStub(channel)


@pytest.fixture(scope="module")
def scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=11)[0]


@pytest.fixture(scope="module")
def baseline(stub, scene) -> np.ndarray:
    """The answer to a valid request before any bad one: later answers must equal it."""
    return pose_array(stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S).pose)


def assert_valid_request_unaffected(stub, scene, baseline: np.ndarray) -> None:
    resp = stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S)
    np.testing.assert_allclose(pose_array(resp.pose), baseline, atol=1e-9)


# ----------------------------------------------------------------------------- RefinePose


def _rotation(scene) -> np.ndarray:
    return scene.poses_init[0][:3, :3]


def _set_pose(req: pb.RefinePoseRequest, rotation: np.ndarray | list, translation: np.ndarray | list) -> None:
    req.initial_pose.CopyFrom(pb.Pose(rotation=np.asarray(rotation, dtype=float).reshape(-1).tolist(),
                                      translation=np.asarray(translation, dtype=float).tolist()))


def _set_encoded(data: bytes) -> Callable:
    def mutate(req, scene):
        req.image.encoded = data
    return mutate


def _truncated_png(req, scene):
    png = encode_image(scene.image, ".png")
    req.image.encoded = png[: len(png) // 2]


def _png_over_pixel_limit(req, scene):
    req.image.encoded = encode_image(np.zeros((700, 700, 3), np.uint8), ".png")  # 490k px, a few kB


def _raw(width: int, height: int, nbytes: int | None = None) -> Callable:
    def mutate(req, scene):
        size = width * height * 3 if nbytes is None else nbytes
        req.image.CopyFrom(pb.Image(raw=pb.RawImage(width=width, height=height, rgb8=b"\x80" * size)))
    return mutate


def _raw_short_by_one(req, scene):
    req.image.raw.rgb8 = req.image.raw.rgb8[:-1]


def _rotation_with(transform: Callable[[np.ndarray], np.ndarray]) -> Callable:
    def mutate(req, scene):
        _set_pose(req, transform(_rotation(scene)), scene.poses_init[0][:3, 3])
    return mutate


def _translation(t: list[float]) -> Callable:
    def mutate(req, scene):
        _set_pose(req, _rotation(scene), t)
    return mutate


def _camera(**values: float) -> Callable:
    def mutate(req, scene):
        for name, v in values.items():
            setattr(req.camera, name, v)
    return mutate


def _nan_at(index: int) -> Callable[[np.ndarray], np.ndarray]:
    def transform(rot):
        out = rot.reshape(-1).copy()
        out[index] = np.nan
        return out
    return transform


@dataclass(frozen=True)
class Case:
    name: str
    mutate: Callable
    code: grpc.StatusCode
    field: str  # the message must start with it (INVALID_ARGUMENT) or contain it (others)
    says: str = ""  # and say this


def _set(attr: str, value) -> Callable:
    def mutate(req, scene):
        setattr(req, attr, value)
    return mutate


def _clear(attr: str) -> Callable:
    def mutate(req, scene):
        req.ClearField(attr)
    return mutate


REFINE_POSE_CASES = [
    Case("undecodable image", _set_encoded(b"definitely not a PNG or a JPEG"), INVALID, "image.encoded"),
    Case("truncated PNG", _truncated_png, INVALID, "image.encoded"),
    Case("PNG magic then garbage", _set_encoded(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40), INVALID, "image.encoded"),
    Case("empty encoded image", _set_encoded(b""), INVALID, "image.encoded"),
    Case("no image at all", _clear("image"), INVALID, "image"),
    Case("raw bytes one short", _raw_short_by_one, INVALID, "image.raw.rgb8"),
    Case("raw bytes for another size", _raw(320, 240, nbytes=640 * 480 * 3 // 4 + 3), INVALID, "image.raw.rgb8"),
    Case("raw image 0x0", _raw(0, 0), INVALID, "image.raw"),
    Case("raw image over the pixel limit", _raw(1000, 1000, nbytes=0), INVALID, "image.raw", "exceeds the limit"),
    Case("encoded image over the pixel limit", _png_over_pixel_limit, INVALID, "image.encoded", "exceeds the limit"),
    Case("NaN in rotation", _rotation_with(_nan_at(4)), INVALID, "initial_pose.rotation"),
    Case("inf in rotation", _rotation_with(lambda r: np.where(np.eye(3) > 0, np.inf, r)), INVALID, "initial_pose.rotation"),
    Case("inf in translation", _translation([0.0, np.inf, 0.5]), INVALID, "initial_pose.translation"),
    Case("NaN in translation", _translation([np.nan, 0.0, 0.5]), INVALID, "initial_pose.translation"),
    Case("8 rotation values", _rotation_with(lambda r: r.reshape(-1)[:8]), INVALID, "initial_pose.rotation"),
    Case("2 translation values", _translation([0.0, 0.5]), INVALID, "initial_pose.translation"),
    Case("non-orthonormal rotation (scaled 1.1)", _rotation_with(lambda r: 1.1 * r), INVALID, "initial_pose.rotation",
         "not a rotation"),
    Case("non-orthonormal rotation (sheared)", _rotation_with(lambda r: r + 0.05 * np.triu(np.ones((3, 3)), 1)),
         INVALID, "initial_pose.rotation"),
    Case("reflection (det < 0)", _rotation_with(lambda r: -r), INVALID, "initial_pose.rotation", "determinant"),
    Case("t_z = 0", _translation([0.0, 0.0, 0.0]), INVALID, "initial_pose.translation", "t_z"),
    Case("t_z < 0", _translation([0.0, 0.0, -0.5]), INVALID, "initial_pose.translation", "t_z"),
    Case("object projecting wholly outside the image", _translation([3.0, 0.0, 0.5]), INVALID, "initial_pose", "outside"),
    Case("fx = 0", _camera(fx=0.0), INVALID, "camera.fx"),
    Case("fy < 0", _camera(fy=-572.4), INVALID, "camera.fy"),
    Case("fx NaN", _camera(fx=float("nan")), INVALID, "camera.fx"),
    Case("no camera", _clear("camera"), INVALID, "camera.fx"),
    Case("missing initial_pose", _clear("initial_pose"), INVALID, "initial_pose"),
    Case("empty object_id", _set("object_id", ""), INVALID, "object_id"),
    Case("unknown object", _set("object_id", "999"), grpc.StatusCode.NOT_FOUND, "object_id"),
    Case("path-like object id", _set("object_id", "../1"), grpc.StatusCode.NOT_FOUND, "object_id"),
    Case("iterations above the maximum", _set("iterations", MAX_ITERATIONS + 1), INVALID, "iterations",
         f"maximum of {MAX_ITERATIONS}"),
    Case("iterations near 2^32", _set("iterations", 2**32 - 1), INVALID, "iterations"),
    Case("passes above the maximum", _set("passes", MAX_PASSES + 1), INVALID, "passes", f"maximum of {MAX_PASSES}"),
    Case("polish iterations above the maximum", _set("polish_iterations", MAX_POLISH + 1), INVALID,
         "polish_iterations", f"maximum of {MAX_POLISH}"),
]


def assert_status(err: grpc.RpcError, code: grpc.StatusCode, field: str) -> None:
    assert err.code() == code, f"{err.code()}: {err.details()}"
    if code == INVALID:
        assert err.details().startswith(field + ":") or err.details().startswith(field + "."), err.details()
    else:
        assert field in err.details(), err.details()


@pytest.mark.parametrize("case", REFINE_POSE_CASES, ids=lambda c: c.name)
def test_refine_pose_refuses_bad_input(stub, scene, baseline, case: Case):
    request = refine_request(scene)
    case.mutate(request, scene)
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePose(request, timeout=TIMEOUT_S)
    assert_status(err.value, case.code, case.field)
    assert case.says in err.value.details()
    assert_valid_request_unaffected(stub, scene, baseline)


def test_rotation_within_tolerance_is_reorthonormalised(stub, scene):
    """Float32-rounded or slightly drifted rotations are accepted and cleaned (SVD)."""
    rng = np.random.default_rng(0)
    drifted = _rotation(scene) + rng.uniform(-2e-3, 2e-3, size=(3, 3))
    assert np.abs(drifted @ drifted.T - np.eye(3)).max() > 1e-4  # really not orthonormal
    request = refine_request(scene, iterations=1)
    _set_pose(request, drifted, scene.poses_init[0][:3, 3])
    rot = pose_array(stub.RefinePose(request, timeout=TIMEOUT_S).pose)[:3, :3]
    # The update composes with the cleaned rotation, so the answer is a proper rotation.
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)


def test_message_over_the_size_limit_is_refused_before_decoding(stub, server, scene, baseline):
    before = scrape_metrics(server.metrics_url).value("grpc_server_started_total", grpc_method="RefinePose")
    request = refine_request(scene, image=pb.Image(encoded=b"\x89PNG" + b"\x00" * (2 * MAX_MESSAGE_MB * 2**20)))
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePose(request, timeout=TIMEOUT_S)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, err.value.details()
    # gRPC refused it at the transport: the handler (and so the image decoder) never ran.
    after = scrape_metrics(server.metrics_url).value("grpc_server_started_total", grpc_method="RefinePose")
    assert after == before
    assert_valid_request_unaffected(stub, scene, baseline)


def test_bytes_that_are_not_a_request_message_are_invalid_argument(channel, stub, scene, baseline):
    call = channel.unary_unary("/gmflow.v1.PoseRefiner/RefinePose")  # identity (de)serialisers
    for garbage in (b"\xff\xff\xff\xff", b"\x0a\x05ab", b"\x12\x80\x80\x80\x80\x80\x80\x80\x80\x80\x01"):
        with pytest.raises(grpc.RpcError) as err:
            call(garbage, timeout=TIMEOUT_S)
        assert_status(err.value, INVALID, "request")
    assert_valid_request_unaffected(stub, scene, baseline)


# ----------------------------------------------------------------------------- RefinePoses


def _poses_request(scene, count: int) -> pb.RefinePosesRequest:
    single = refine_request(scene)
    return pb.RefinePosesRequest(image=single.image, camera=single.camera, objects=[
        pb.ObjectPose(object_id=single.object_id, initial_pose=single.initial_pose) for _ in range(count)])


def test_refine_poses_refuses_too_many_objects(stub, scene, baseline):
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePoses(_poses_request(scene, MAX_OBJECTS + 1), timeout=TIMEOUT_S)
    assert_status(err.value, INVALID, "objects")
    assert str(MAX_OBJECTS) in err.value.details()
    assert len(stub.RefinePoses(_poses_request(scene, MAX_OBJECTS), timeout=TIMEOUT_S).results) == MAX_OBJECTS
    assert_valid_request_unaffected(stub, scene, baseline)


def test_refine_poses_refuses_an_empty_object_list(stub, scene):
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePoses(_poses_request(scene, 0), timeout=TIMEOUT_S)
    assert_status(err.value, INVALID, "objects")


def test_refine_poses_names_the_bad_object(stub, scene):
    request = _poses_request(scene, 3)
    request.objects[1].initial_pose.rotation[0] = 5.0
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePoses(request, timeout=TIMEOUT_S)
    assert_status(err.value, INVALID, "objects[1].initial_pose.rotation")

    request = _poses_request(scene, 3)
    request.objects[2].object_id = "4242"
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePoses(request, timeout=TIMEOUT_S)
    assert_status(err.value, grpc.StatusCode.NOT_FOUND, "4242")

    request = _poses_request(scene, 2)
    request.objects[1].ClearField("initial_pose")
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePoses(request, timeout=TIMEOUT_S)
    assert_status(err.value, INVALID, "objects[1].initial_pose")


def test_refine_poses_refuses_iterations_above_the_maximum(stub, scene):
    request = _poses_request(scene, 1)
    request.iterations = MAX_ITERATIONS + 1
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePoses(request, timeout=TIMEOUT_S)
    assert_status(err.value, INVALID, "iterations")


# ----------------------------------------------------------------------------- isolation


def test_bad_requests_interleaved_with_good_ones_do_not_disturb_them(stub, scene, baseline):
    """Good and bad requests at the same time from several threads: every good one gets the
    baseline answer, every bad one its error."""
    bad = [refine_request(scene) for _ in REFINE_POSE_CASES]
    for request, case in zip(bad, REFINE_POSE_CASES):
        case.mutate(request, scene)
    good_poses: list[np.ndarray] = []
    bad_codes: list[grpc.StatusCode] = []
    lock = threading.Lock()

    def send_good() -> None:
        for _ in range(3):
            pose = pose_array(stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S).pose)
            with lock:
                good_poses.append(pose)

    def send_bad(requests: list[pb.RefinePoseRequest]) -> None:
        for request in requests:
            try:
                stub.RefinePose(request, timeout=TIMEOUT_S)
            except grpc.RpcError as err:
                with lock:
                    bad_codes.append(err.code())

    threads = [threading.Thread(target=send_good) for _ in range(2)]
    threads += [threading.Thread(target=send_bad, args=(bad[i::2],)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(good_poses) == 6
    for pose in good_poses:
        np.testing.assert_allclose(pose, baseline, atol=1e-9)
    assert sorted(c.name for c in bad_codes) == sorted(c.code.name for c in REFINE_POSE_CASES)


# ----------------------------------------------------------------------------- interceptor (unit)


class FakeContext:
    """The part of grpc.ServicerContext the interceptor uses; abort raises like gRPC's."""

    def __init__(self) -> None:
        self.code: grpc.StatusCode | None = None
        self.details = ""

    def abort(self, code: grpc.StatusCode, details: str):
        self.code, self.details = code, details
        raise Exception()  # gRPC raises a bare Exception from abort

    def is_active(self) -> bool:
        return True

    def time_remaining(self) -> float | None:
        return None


@dataclass(frozen=True)
class CallDetails:
    method: str = "/gmflow.v1.PoseRefiner/RefinePose"
    invocation_metadata: tuple = ()


def _call_through_interceptor(raise_exc: BaseException, telemetry: Telemetry, request: bytes | None = None):
    def behaviour(req, context):
        raise raise_exc

    handler = grpc.unary_unary_rpc_method_handler(behaviour, pb.RefinePoseRequest.FromString,
                                                  pb.RefinePoseResponse.SerializeToString)
    wrapped = ErrorMappingInterceptor(telemetry).intercept_service(lambda details: handler, CallDetails())
    context = FakeContext()
    payload = pb.RefinePoseRequest(request_id="rid-123").SerializeToString() if request is None else request
    with pytest.raises(Exception):
        wrapped.unary_unary(payload, context)
    return context


@pytest.mark.parametrize(("exc", "code"), [
    (errors.InvalidArgument("camera.fx", "must be > 0"), grpc.StatusCode.INVALID_ARGUMENT),
    (errors.NotFound("object_id '9' is not in the catalog"), grpc.StatusCode.NOT_FOUND),
    (errors.Overloaded("at capacity"), grpc.StatusCode.RESOURCE_EXHAUSTED),
    (errors.ShuttingDown("draining"), grpc.StatusCode.UNAVAILABLE),
    (errors.DeadlineExceeded("deadline"), grpc.StatusCode.DEADLINE_EXCEEDED),
    (errors.Cancelled("client went away"), grpc.StatusCode.CANCELLED),
    (errors.ModelError("mesh broken"), grpc.StatusCode.FAILED_PRECONDITION),
], ids=lambda v: getattr(v, "name", type(v).__name__))
def test_interceptor_maps_each_domain_error(exc, code):
    telemetry = Telemetry()
    context = _call_through_interceptor(exc, telemetry)
    assert context.code == code
    assert context.details == str(exc)
    handled = telemetry.registry.get_sample_value(
        "grpc_server_handled_total", {"grpc_service": "gmflow.v1.PoseRefiner", "grpc_method": "RefinePose",
                                      "grpc_code": code.name})
    assert handled == 1.0


def test_unexpected_exception_is_internal_with_a_generic_message_and_a_logged_traceback(caplog):
    secret = "KeyError at /opt/secret/path.py line 12"
    with caplog.at_level(logging.ERROR, logger="service.interceptor"):
        context = _call_through_interceptor(RuntimeError(secret), Telemetry())
    assert context.code == grpc.StatusCode.INTERNAL
    assert secret not in context.details
    assert "rid-123" in context.details  # the request id lets an operator find the traceback
    record = next(r for r in caplog.records if r.name == "service.interceptor")
    assert record.exc_info is not None and secret in str(record.exc_info[1])


def test_interceptor_maps_undecodable_bytes_to_invalid_argument():
    telemetry = Telemetry()
    context = _call_through_interceptor(AssertionError("the handler must not run"), telemetry, request=b"\xff\xff")
    assert context.code == grpc.StatusCode.INVALID_ARGUMENT
    assert context.details.startswith("request:")
