"""Fuzzing the live server with malformed requests (hypothesis).

Strategies cover the proto fields (garbage, truncated and bit-flipped images, raw images of
wrong sizes, NaN / infinity / huge / empty numbers, wrong list lengths, odd object ids and
iteration counts) and raw wire bytes sent through identity (de)serialisers.  Every call must
end, within a short deadline, with a documented status (OK, INVALID_ARGUMENT or NOT_FOUND for
a single client), and afterwards the server is healthy and gives a valid request the same
answer as before the fuzzing.  The examples are derandomised, so CI fuzzes the same calls."""

from __future__ import annotations

import math
from collections import Counter

import cv2
import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.client import camera_message, pose_array, pose_message
from tests.support import ServerProcess, encode_image, make_scenes, scrape_metrics

CALL_DEADLINE_S = 10.0  # a valid call takes well under a second: hitting this means a hang
DOCUMENTED = {grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND}
FUZZ_SETTINGS = settings(deadline=None, derandomize=True, database=None, print_blob=True,
                         suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
OBJECT_IDS = ["1", "2", "3", "4", "5", "6"]

# ----------------------------------------------------------------------------- the valid case


class ValidCase:
    """A small valid request (320x240 scene) that the strategies start from and corrupt."""

    def __init__(self, scene) -> None:
        self.object_id = scene.object_ids[0]
        self.image = cv2.resize(scene.image, (320, 240), interpolation=cv2.INTER_AREA)
        # Halving the image: pixel centres at integer coordinates map as u' = (u + 0.5) / 2 - 0.5.
        K = scene.K.copy()
        K[:2, :2] *= 0.5
        K[:2, 2] = (K[:2, 2] + 0.5) * 0.5 - 0.5
        self.K = K
        self.pose = scene.poses_init[0]
        self.png = encode_image(self.image, ".png")
        self.jpeg = encode_image(self.image, ".jpg")

    def raw(self) -> pb.Image:
        return pb.Image(raw=pb.RawImage(width=320, height=240, rgb8=self.image.tobytes()))

    def request(self) -> pb.RefinePoseRequest:
        return pb.RefinePoseRequest(object_id=self.object_id, image=self.raw(), camera=camera_message(self.K),
                                    initial_pose=pose_message(self.pose), iterations=2)


# ----------------------------------------------------------------------------- strategies

odd_floats = st.one_of(
    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 1e6, 1e-9, -1.0]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-2.0, 2.0),
)
odd_uint32 = st.one_of(st.integers(0, 20), st.sampled_from([2**31 - 1, 2**31, 2**32 - 1]), st.integers(0, 2**32 - 1))
object_ids = st.one_of(st.sampled_from(OBJECT_IDS + ["0", "7", "-1", "../1", "1 ", "01", "x" * 65]),
                       st.text(max_size=80))


def _flip(data: bytes, index: int, mask: int) -> bytes:
    out = bytearray(data)
    out[index % len(out)] ^= mask
    return bytes(out)


def images(valid: ValidCase) -> st.SearchStrategy[pb.Image | None]:
    encoded = st.one_of(
        st.binary(max_size=2048),
        st.integers(0, len(valid.png)).map(lambda n: valid.png[:n]),
        st.integers(0, len(valid.jpeg)).map(lambda n: valid.jpeg[:n]),
        st.tuples(st.integers(0, 10**6), st.integers(1, 255)).map(lambda f: _flip(valid.png, *f)),
        st.tuples(st.integers(0, 10**6), st.integers(1, 255)).map(lambda f: _flip(valid.jpeg, *f)),
        st.binary(max_size=64).map(lambda tail: b"\x89PNG\r\n\x1a\n" + tail),
        st.binary(max_size=64).map(lambda tail: b"\xff\xd8" + tail),
    ).map(lambda data: pb.Image(encoded=data))
    raw = st.builds(
        lambda w, h, n, fill: pb.Image(raw=pb.RawImage(width=w, height=h, rgb8=bytes([fill]) * n)),
        st.one_of(st.integers(0, 400), odd_uint32), st.one_of(st.integers(0, 300), odd_uint32),
        st.one_of(st.integers(0, 4096), st.just(320 * 240 * 3)), st.integers(0, 255))
    return st.one_of(st.just(valid.raw()), st.just(pb.Image(encoded=valid.png)), encoded, raw,
                     st.just(pb.Image()), st.none())


def cameras(valid: ValidCase) -> st.SearchStrategy[pb.CameraIntrinsics | None]:
    good = camera_message(valid.K)
    return st.one_of(
        st.just(good),
        st.builds(pb.CameraIntrinsics, fx=odd_floats, fy=odd_floats, cx=odd_floats, cy=odd_floats),
        st.tuples(st.sampled_from(["fx", "fy", "cx", "cy"]), odd_floats).map(
            lambda kv: pb.CameraIntrinsics(**{**{f: getattr(good, f) for f in ("fx", "fy", "cx", "cy")}, kv[0]: kv[1]})),
        st.none())


def poses(valid: ValidCase) -> st.SearchStrategy[pb.Pose | None]:
    rotation = valid.pose[:3, :3]
    noisy_rotation = st.tuples(st.floats(0, 0.5), st.integers(0, 2**16)).map(
        lambda a: (rotation + a[0] * np.random.default_rng(a[1]).normal(size=(3, 3))).reshape(-1).tolist())
    return st.one_of(
        st.just(pose_message(valid.pose)),
        st.builds(lambda r, t: pb.Pose(rotation=r, translation=t), st.lists(odd_floats, max_size=12),
                  st.lists(odd_floats, max_size=5)),
        st.builds(lambda r, t: pb.Pose(rotation=r, translation=t), noisy_rotation,
                  st.lists(odd_floats, min_size=3, max_size=3)),
        st.builds(lambda t: pb.Pose(rotation=rotation.reshape(-1).tolist(), translation=t),
                  st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3)),
        st.none())


def refine_pose_requests(valid: ValidCase) -> st.SearchStrategy[pb.RefinePoseRequest]:
    def build(object_id, image, camera, pose, iterations, trace, request_id, passes, polish):
        req = pb.RefinePoseRequest(object_id=object_id, iterations=iterations, return_trace=trace, request_id=request_id,
                                   passes=passes, polish_iterations=polish)  # None: unset
        for name, value in (("image", image), ("camera", camera), ("initial_pose", pose)):
            if value is not None:
                getattr(req, name).CopyFrom(value)
        return req

    anything = st.builds(build, st.one_of(st.just(valid.object_id), object_ids), images(valid), cameras(valid),
                         poses(valid), odd_uint32, st.booleans(), st.text(max_size=40), odd_uint32,
                         st.one_of(st.none(), odd_uint32))
    # One field corrupted, the rest valid: reaches the checks behind the first one (and the
    # pipeline itself) far more often than all fields drawn at random.
    base = dict(object_id=st.just(valid.object_id), image=st.just(valid.raw()), camera=st.just(camera_message(valid.K)),
                pose=st.just(pose_message(valid.pose)), iterations=st.integers(0, 3), trace=st.booleans(),
                request_id=st.just(""), passes=st.integers(0, 2), polish=st.none())
    fuzzed = dict(object_id=object_ids, image=images(valid), camera=cameras(valid), pose=poses(valid),
                  iterations=odd_uint32, request_id=st.text(max_size=40), passes=odd_uint32,
                  polish=st.one_of(st.none(), odd_uint32))
    one_field = st.sampled_from(sorted(fuzzed)).flatmap(
        lambda name: st.builds(build, **{**base, name: fuzzed[name]}))
    return st.one_of(anything, one_field)


def refine_poses_requests(valid: ValidCase) -> st.SearchStrategy[pb.RefinePosesRequest]:
    def build(image, camera, objects, iterations):
        req = pb.RefinePosesRequest(iterations=iterations)
        if image is not None:
            req.image.CopyFrom(image)
        if camera is not None:
            req.camera.CopyFrom(camera)
        for object_id, pose in objects:
            obj = req.objects.add(object_id=object_id)
            if pose is not None:
                obj.initial_pose.CopyFrom(pose)
        return req

    objects = st.lists(st.tuples(st.one_of(st.just(valid.object_id), object_ids), poses(valid)), max_size=20)
    return st.builds(build, images(valid), cameras(valid), objects, odd_uint32)


def track_streams(valid: ValidCase) -> st.SearchStrategy[list[pb.TrackPoseRequest]]:
    def start(object_id, camera, pose, iterations):
        msg = pb.TrackStart(object_id=object_id, iterations=iterations)
        if camera is not None:
            msg.camera.CopyFrom(camera)
        if pose is not None:
            msg.initial_pose.CopyFrom(pose)
        return pb.TrackPoseRequest(start=msg)

    def frame(image, frame_id, reset):
        msg = pb.TrackFrame(frame_id=frame_id)
        if image is not None:
            msg.image.CopyFrom(image)
        if reset is not None:
            msg.reset_pose.CopyFrom(reset)
        return pb.TrackPoseRequest(frame=msg)

    starts = st.builds(start, st.one_of(st.just(valid.object_id), object_ids), cameras(valid), poses(valid),
                       st.integers(0, 3))
    frames = st.builds(frame, images(valid), st.integers(0, 2**64 - 1), st.one_of(st.none(), poses(valid)))
    return st.lists(st.one_of(starts, frames, st.just(pb.TrackPoseRequest())), max_size=4)


def wire_payloads(valid: ValidCase) -> st.SearchStrategy[bytes]:
    serialized = valid.request().SerializeToString()
    return st.one_of(
        st.binary(max_size=4096),
        st.integers(0, len(serialized)).map(lambda n: serialized[:n]),
        st.tuples(st.integers(0, 10**7), st.integers(1, 255)).map(lambda f: _flip(serialized, *f)),
        st.binary(min_size=1, max_size=16).map(lambda head: head + serialized),
    )


METHODS = {  # name -> request streaming
    "/gmflow.v1.PoseRefiner/RefinePose": False,
    "/gmflow.v1.PoseRefiner/RefinePoses": False,
    "/gmflow.v1.PoseRefiner/ListObjects": False,
    "/gmflow.v1.PoseRefiner/GetServerInfo": False,
    "/gmflow.v1.PoseRefiner/TrackPose": True,
    "/grpc.health.v1.Health/Check": False,
}

# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def channel(server):
    with server.channel() as ch:
        yield ch


@pytest.fixture(scope="module")
def stub(channel):
    return pb_grpc.PoseRefinerStub(channel)


@pytest.fixture(scope="module")
def valid(demo_catalog) -> ValidCase:
    return ValidCase(make_scenes(demo_catalog, 1, seed=41)[0])


@pytest.fixture(scope="module")
def baseline(stub, valid) -> np.ndarray:
    """The valid request's answer before any fuzzing."""
    return pose_array(stub.RefinePose(valid.request(), timeout=CALL_DEADLINE_S).pose)


@pytest.fixture(scope="module")
def outcomes() -> Counter:
    return Counter()


def assert_server_unharmed(server: ServerProcess, stub, valid: ValidCase, baseline: np.ndarray) -> None:
    assert server.proc.poll() is None, server.log()[-2000:]
    assert server.health() == health_pb2.HealthCheckResponse.SERVING
    again = pose_array(stub.RefinePose(valid.request(), timeout=CALL_DEADLINE_S).pose)
    np.testing.assert_allclose(again, baseline, atol=1e-9)


def outcome_of(call) -> grpc.StatusCode:
    """Run ``call``; its status code, which must be one of the documented ones."""
    try:
        call()
        code = grpc.StatusCode.OK
    except grpc.RpcError as err:
        code = err.code()
        assert code in DOCUMENTED, f"{code}: {err.details()}"
        if code == grpc.StatusCode.INVALID_ARGUMENT:
            assert err.details(), "INVALID_ARGUMENT must name the field"
    return code


# ----------------------------------------------------------------------------- tests


def test_fuzzed_refine_pose_requests(server, stub, valid, baseline, outcomes, record_property):
    seen: Counter = Counter()

    @settings(FUZZ_SETTINGS, max_examples=150)
    @given(request=refine_pose_requests(valid))
    def fuzz(request: pb.RefinePoseRequest) -> None:
        seen[outcome_of(lambda: stub.RefinePose(request, timeout=CALL_DEADLINE_S)).name] += 1

    fuzz()
    outcomes.update({f"RefinePose {k}": v for k, v in seen.items()})
    record_property("fuzzed_calls", sum(seen.values()))
    assert sum(seen.values()) >= 150
    assert seen["INVALID_ARGUMENT"] > 0 and seen["OK"] > 0, seen  # the strategies reach both sides
    assert_server_unharmed(server, stub, valid, baseline)


def test_fuzzed_refine_poses_requests(server, stub, valid, baseline, outcomes, record_property):
    seen: Counter = Counter()

    @settings(FUZZ_SETTINGS, max_examples=40)
    @given(request=refine_poses_requests(valid))
    def fuzz(request: pb.RefinePosesRequest) -> None:
        seen[outcome_of(lambda: stub.RefinePoses(request, timeout=CALL_DEADLINE_S)).name] += 1

    fuzz()
    outcomes.update({f"RefinePoses {k}": v for k, v in seen.items()})
    record_property("fuzzed_calls", sum(seen.values()))
    assert sum(seen.values()) >= 40
    assert_server_unharmed(server, stub, valid, baseline)


def test_fuzzed_track_streams(server, stub, valid, baseline, outcomes, record_property):
    seen: Counter = Counter()

    @settings(FUZZ_SETTINGS, max_examples=30)
    @given(messages=track_streams(valid))
    def fuzz(messages: list[pb.TrackPoseRequest]) -> None:
        seen[outcome_of(lambda: list(stub.TrackPose(iter(messages), timeout=CALL_DEADLINE_S))).name] += 1

    fuzz()
    outcomes.update({f"TrackPose {k}": v for k, v in seen.items()})
    record_property("fuzzed_calls", sum(seen.values()))
    assert sum(seen.values()) >= 30
    assert_server_unharmed(server, stub, valid, baseline)


def test_fuzzed_wire_bytes_to_every_method(server, channel, stub, valid, baseline, outcomes, record_property):
    """Raw bytes through identity (de)serialisers: what a broken or hostile client sends."""
    seen: Counter = Counter()
    calls = {name: (channel.stream_stream(name) if streaming else channel.unary_unary(name))
             for name, streaming in METHODS.items()}

    @settings(FUZZ_SETTINGS, max_examples=80)
    @given(method=st.sampled_from(sorted(METHODS)), payloads=st.lists(wire_payloads(valid), min_size=1, max_size=3))
    def fuzz(method: str, payloads: list[bytes]) -> None:
        if METHODS[method]:
            code = outcome_of(lambda: list(calls[method](iter(payloads), timeout=CALL_DEADLINE_S)))
        else:
            code = outcome_of(lambda: calls[method](payloads[0], timeout=CALL_DEADLINE_S))
        seen[code.name] += 1

    fuzz()
    outcomes.update({f"wire {k}": v for k, v in seen.items()})
    record_property("fuzzed_calls", sum(seen.values()))
    assert sum(seen.values()) >= 80
    assert seen["INVALID_ARGUMENT"] > 0, seen
    assert_server_unharmed(server, stub, valid, baseline)


def test_the_fuzzing_left_the_server_counting_every_call(server, outcomes, record_property):
    """Every fuzzed call reached the interceptor (counted in grpc_server_handled_total), so
    garbage is accounted for in the metrics like any other call; ``-s`` prints the totals."""
    total = sum(outcomes.values())
    record_property("fuzzed_calls_total", total)
    print(f"\nfuzzed {total} calls: {dict(sorted(outcomes.items()))}")
    handled = scrape_metrics(server.metrics_url).value("grpc_server_handled_total")
    assert handled >= total
    assert server.health() == health_pb2.HealthCheckResponse.SERVING
