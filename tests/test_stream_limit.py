"""Open TrackPose streams are bounded (``--max-streams``).

A stream holds one of the server's RPC threads for as long as it is open, idle between frames
included.  Unbounded, a handful of idle tracking clients took every thread: health checks and
every other call were refused by gRPC itself ("Concurrent RPC limit exceeded"), so a liveness
probe would restart the pod under tracking load.  Now the stream past the limit is refused
with RESOURCE_EXHAUSTED naming the flag, and the server keeps answering everything else.
Keepalive pings, both ways, free a stream whose other end stopped answering with its
connection left open."""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
import threading
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.client import PoseRefinerClient, camera_message, image_message, pose_message
from tests.support import REPO_ROOT, ServerProcess, make_scenes, refine_request, scrape_metrics, wait_until

MAX_STREAMS = 2
WORKERS, QUEUE = 1, 1
# More streams than the server has RPC threads (workers + queue + streams + its reserve of 8),
# so this flood would have taken every thread before the bound.
FLOOD = 16
TIMEOUT_S = 60.0


class OpenStream:
    """A TrackPose call fed from a queue: it stays open, idle, until ``close``."""

    def __init__(self, stub, scene) -> None:
        self.scene = scene
        self.requests: queue.Queue = queue.Queue()
        self.requests.put(pb.TrackPoseRequest(start=pb.TrackStart(
            object_id=scene.object_ids[0], camera=camera_message(scene.K),
            initial_pose=pose_message(scene.poses_init[0]), iterations=2)))
        self.call = stub.TrackPose(iter(self.requests.get, None), timeout=TIMEOUT_S)

    def track_one_frame(self, frame_id: int) -> pb.TrackPoseResponse:
        self.requests.put(pb.TrackPoseRequest(frame=pb.TrackFrame(image=image_message(self.scene.image),
                                                                  frame_id=frame_id)))
        return next(self.call)

    def close(self) -> None:
        self.requests.put(None)


def assert_a_new_stream_tracks(stub, scene, frame_id: int) -> None:
    """A stream opened now is admitted, refines a frame and ends cleanly (OK) when closed."""
    stream = OpenStream(stub, scene)
    try:
        assert stream.track_one_frame(frame_id).frame_id == frame_id
    finally:
        stream.close()
    assert list(stream.call) == []


@pytest.fixture(scope="module")
def server():
    with ServerProcess("--max-streams", str(MAX_STREAMS), workers=WORKERS, queue_size=QUEUE) as proc:
        yield proc


@pytest.fixture(scope="module")
def scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=41)[0]


def streams_open(server: ServerProcess) -> float:
    return scrape_metrics(server.metrics_url).value("gmflow_track_streams_open")


def test_streams_past_the_limit_are_refused_and_everything_else_is_still_answered(server, scene):
    with server.channel() as channel:
        stub = pb_grpc.PoseRefinerStub(channel)
        assert stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S).max_streams == MAX_STREAMS
        held = [OpenStream(stub, scene) for _ in range(MAX_STREAMS)]
        try:
            first = held[0].track_one_frame(1)  # the stream is up and tracking
            assert first.frame_id == 1
            wait_until(lambda: streams_open(server) == MAX_STREAMS, 10.0, "both streams counted")
            flood = [OpenStream(stub, scene) for _ in range(FLOOD)]
            for extra in flood:
                with pytest.raises(grpc.RpcError) as err:
                    next(extra.call)
                assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
                assert f"--max-streams {MAX_STREAMS}" in err.value.details()
                extra.close()
            # With the streams still open: health, unary calls and the open streams' frames.
            assert server.health() == health_pb2.HealthCheckResponse.SERVING
            assert stub.ListObjects(pb.ListObjectsRequest(), timeout=TIMEOUT_S).objects
            assert stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S).iterations_run > 0
            assert held[1].track_one_frame(2).frame_id == 2
            assert streams_open(server) == MAX_STREAMS
        finally:
            for stream in held:
                stream.close()
        for stream in held:
            assert list(stream.call) == []  # ended cleanly, OK
        wait_until(lambda: streams_open(server) == 0, 10.0, "the closed streams released")
        assert_a_new_stream_tracks(stub, scene, 3)  # a slot freed is a slot reusable


def test_a_stream_cancelled_while_idle_gives_its_slot_back(server, scene):
    with server.channel() as channel:
        stub = pb_grpc.PoseRefinerStub(channel)
        wait_until(lambda: streams_open(server) == 0, 10.0, "no stream left from before")
        streams = [OpenStream(stub, scene) for _ in range(MAX_STREAMS)]
        streams[0].track_one_frame(1)
        wait_until(lambda: streams_open(server) == MAX_STREAMS, 10.0, "both streams counted")
        for stream in streams:
            stream.call.cancel()  # idle: the server's generator is not running when it goes
        wait_until(lambda: streams_open(server) == 0, 10.0, "cancelled streams released")
        assert_a_new_stream_tracks(stub, scene, 2)


# A tracking client whose process stops answering without closing its connection (what a power
# cut or a pulled cable looks like from the server): it opens a stream, says so, and idles.
VANISHING_CLIENT = """
import sys, threading
import grpc
from gmflow.v1 import refiner_pb2 as pb, refiner_pb2_grpc as pb_grpc
stub = pb_grpc.PoseRefinerStub(grpc.insecure_channel(sys.argv[1]))
start = pb.TrackPoseRequest(start=pb.TrackStart(object_id=sys.argv[2], camera=pb.CameraIntrinsics(
    fx=572.4, fy=572.4, cx=319.5, cy=239.5), initial_pose=pb.Pose(rotation=[1, 0, 0, 0, 1, 0, 0, 0, 1],
    translation=[0, 0, 0.6])))
forever = threading.Event()


def requests():
    yield start
    forever.wait()


call = stub.TrackPose(requests())
print("open", flush=True)
forever.wait()
"""


def test_a_vanished_client_is_found_by_keepalive_and_its_slot_given_back(scene):
    with ServerProcess("--max-streams", "1", "--keepalive-s", "1", "--keepalive-timeout-s", "1",
                       workers=WORKERS, queue_size=QUEUE) as server:
        client = subprocess.Popen([sys.executable, "-c", VANISHING_CLIENT, server.target, scene.object_ids[0]],
                                  stdout=subprocess.PIPE, text=True, cwd=REPO_ROOT)
        try:
            assert client.stdout.readline().strip() == "open"
            wait_until(lambda: streams_open(server) == 1, 20.0, "the client's stream counted")
            client.send_signal(signal.SIGSTOP)  # no more HTTP/2 ping acks; the TCP connection stays
            wait_until(lambda: streams_open(server) == 0, 20.0, "keepalive closing the dead connection")
            with server.channel() as channel:
                assert_a_new_stream_tracks(pb_grpc.PoseRefinerStub(channel), scene, 1)
        finally:
            client.kill()
            client.wait()


def test_a_tracking_client_notices_a_server_that_stopped_answering(scene):
    """The other side of keepalive: the typed client's stream fails with UNAVAILABLE soon after
    the server stops answering with the connection left open, instead of hanging."""
    with ServerProcess(workers=WORKERS, queue_size=QUEUE) as server:
        frames_wanted = threading.Event()

        def frames():
            yield scene.image
            frames_wanted.wait()  # idle after the first frame, as between camera frames

        with PoseRefinerClient(server.target, keepalive_s=1.0, keepalive_timeout_s=1.0) as client:
            track = client.track(scene.object_ids[0], scene.K, scene.poses_init[0], frames(), iterations=2)
            next(track)
            server.signal(signal.SIGSTOP)
            try:
                t0 = time.monotonic()
                with pytest.raises(grpc.RpcError) as err:
                    next(track)
                assert err.value.code() == grpc.StatusCode.UNAVAILABLE
                assert time.monotonic() - t0 < 15.0
            finally:
                server.signal(signal.SIGCONT)
                frames_wanted.set()
