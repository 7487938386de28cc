"""Typed Python client for ``gmflow.v1.PoseRefiner``.

Retries on UNAVAILABLE use gRPC's own retry policy (service config), with deadlines per call::

    with PoseRefinerClient("localhost:50051") as client:
        result = client.refine_pose(image_rgb, K, "1", initial_pose_4x4)
        print(result.pose, result.score)
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc

SERVICE = "gmflow.v1.PoseRefiner"


def _service_config(max_attempts: int) -> str:
    return json.dumps({"methodConfig": [{
        "name": [{"service": SERVICE}],
        "retryPolicy": {"maxAttempts": max_attempts, "initialBackoff": "0.05s", "maxBackoff": "1s",
                        "backoffMultiplier": 2, "retryableStatusCodes": ["UNAVAILABLE"]},
    }]})


@dataclass
class Refined:
    pose: np.ndarray  # 4x4
    score: float
    trace: list[np.ndarray]
    timings: dict[str, float]
    iterations_run: int
    request_id: str = ""
    object_id: str = ""
    passes_run: int = 1
    polish_updates: int = 0  # classical polish iterations that moved the pose


def pose_message(pose: np.ndarray) -> pb.Pose:
    pose = np.asarray(pose, dtype=np.float64)
    return pb.Pose(rotation=pose[:3, :3].reshape(-1).tolist(), translation=pose[:3, 3].tolist())


def pose_array(msg: pb.Pose) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(msg.rotation, dtype=np.float64).reshape(3, 3)
    pose[:3, 3] = np.asarray(msg.translation, dtype=np.float64)
    return pose


def image_message(image: np.ndarray | bytes) -> pb.Image:
    """RGB uint8 array -> raw image; bytes -> encoded (PNG/JPEG)."""
    if isinstance(image, (bytes, bytearray)):
        return pb.Image(encoded=bytes(image))
    img = np.ascontiguousarray(image, dtype=np.uint8)
    return pb.Image(raw=pb.RawImage(width=img.shape[1], height=img.shape[0], rgb8=img.tobytes()))


def camera_message(K: np.ndarray) -> pb.CameraIntrinsics:
    return pb.CameraIntrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]))


def _timings(msg: pb.StageTimings) -> dict[str, float]:
    return {f.name: getattr(msg, f.name) for f in msg.DESCRIPTOR.fields}


def make_channel(target: str, tls_ca: str = "", tls_cert: str = "", tls_key: str = "", max_attempts: int = 3,
                 max_message_mb: int = 16, server_name: str = "", keepalive_s: float = 30.0,
                 keepalive_timeout_s: float = 10.0) -> grpc.Channel:
    """``keepalive_s``: while a call is open, ping the server after this long without traffic
    and fail the call (UNAVAILABLE) when no answer comes within ``keepalive_timeout_s``.  A
    TrackPose stream without a deadline then notices a server that died with its connection
    open, instead of waiting for TCP to give up; 0 = off.  The server accepts pings every 10 s
    or slower (``service.server``)."""
    options = [("grpc.enable_retries", 1), ("grpc.service_config", _service_config(max_attempts)),
               ("grpc.max_send_message_length", max_message_mb * 2**20),
               ("grpc.max_receive_message_length", max_message_mb * 2**20)]
    if keepalive_s > 0:
        timeout_ms = int(keepalive_timeout_s * 1e3)
        options += [("grpc.keepalive_time_ms", int(keepalive_s * 1e3)), ("grpc.keepalive_timeout_ms", timeout_ms),
                    ("grpc.http2.ping_timeout_ms", timeout_ms),  # what gRPC core times the ping with
                    ("grpc.http2.max_pings_without_data", 0)]  # keep pinging a stream idle between frames
    if server_name:
        options.append(("grpc.ssl_target_name_override", server_name))
    if tls_ca or tls_cert:
        creds = grpc.ssl_channel_credentials(
            root_certificates=Path(tls_ca).read_bytes() if tls_ca else None,
            private_key=Path(tls_key).read_bytes() if tls_key else None,
            certificate_chain=Path(tls_cert).read_bytes() if tls_cert else None)
        return grpc.secure_channel(target, creds, options=options)
    return grpc.insecure_channel(target, options=options)


class PoseRefinerClient:
    def __init__(self, target: str = "localhost:50051", timeout_s: float = 10.0, channel: grpc.Channel | None = None,
                 **channel_kwargs) -> None:
        self.channel = channel or make_channel(target, **channel_kwargs)
        self.stub = pb_grpc.PoseRefinerStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.channel)
        self.timeout_s = timeout_s

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "PoseRefinerClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Block until health reports SERVING (the model is loaded and warmed up)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                status = self.health.Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=2.0).status
                if status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("server did not become SERVING in time")
            time.sleep(0.2)

    def refine_pose(self, image: np.ndarray | bytes, K: np.ndarray, object_id: str, initial_pose: np.ndarray,
                    iterations: int = 0, return_trace: bool = False, timeout_s: float | None = None,
                    request_id: str = "", passes: int = 0, polish_iterations: int | None = None) -> Refined:
        """``passes`` 0 and ``polish_iterations`` None ask for the server's defaults."""
        req = pb.RefinePoseRequest(object_id=object_id, image=image_message(image), camera=camera_message(K),
                                   initial_pose=pose_message(initial_pose), iterations=iterations,
                                   return_trace=return_trace, request_id=request_id, passes=passes,
                                   polish_iterations=polish_iterations)
        resp = self.stub.RefinePose(req, timeout=timeout_s or self.timeout_s)
        return Refined(pose_array(resp.pose), resp.score, [pose_array(p) for p in resp.trace], _timings(resp.timings),
                       resp.iterations_run, resp.request_id, object_id, resp.passes_run, resp.polish_updates)

    def refine_poses(self, image: np.ndarray | bytes, K: np.ndarray, objects: Iterable[tuple[str, np.ndarray]],
                     iterations: int = 0, return_trace: bool = False, timeout_s: float | None = None,
                     passes: int = 0, polish_iterations: int | None = None) -> list[Refined]:
        req = pb.RefinePosesRequest(image=image_message(image), camera=camera_message(K), iterations=iterations,
                                    return_trace=return_trace, passes=passes, polish_iterations=polish_iterations,
                                    objects=[pb.ObjectPose(object_id=o, initial_pose=pose_message(p)) for o, p in objects])
        resp = self.stub.RefinePoses(req, timeout=timeout_s or self.timeout_s)
        timings = _timings(resp.timings)
        return [Refined(pose_array(r.pose), r.score, [pose_array(p) for p in r.trace], timings, resp.iterations_run,
                        resp.request_id, r.object_id, r.passes_run, r.polish_updates) for r in resp.results]

    def list_objects(self) -> list[pb.ObjectDescription]:
        return list(self.stub.ListObjects(pb.ListObjectsRequest(), timeout=self.timeout_s).objects)

    def server_info(self) -> pb.ServerInfo:
        return self.stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=self.timeout_s)

    def track(self, object_id: str, K: np.ndarray, initial_pose: np.ndarray, frames: Iterable[np.ndarray | bytes],
              iterations: int = 0, timeout_s: float | None = None) -> Iterator[Refined]:
        """Refine a video: yields one result per frame, each refined from the previous one."""
        def requests():
            yield pb.TrackPoseRequest(start=pb.TrackStart(object_id=object_id, camera=camera_message(K),
                                                          initial_pose=pose_message(initial_pose), iterations=iterations))
            for i, frame in enumerate(frames):
                yield pb.TrackPoseRequest(frame=pb.TrackFrame(image=image_message(frame), frame_id=i))

        for resp in self.stub.TrackPose(requests(), timeout=timeout_s):
            yield Refined(pose_array(resp.pose), resp.score, [], _timings(resp.timings), resp.iterations_run)
