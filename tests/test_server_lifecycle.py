"""Server lifecycle over a real process: health at start and at SIGTERM, graceful drain,
deadlines and cancellation, the Prometheus endpoint, reflection, and a clean failure when the
model folder does not verify."""

from __future__ import annotations

import json
import shutil
import signal
import threading
import time
from pathlib import Path

import grpc
import pytest
from google.protobuf.descriptor_pool import DescriptorPool
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.pipeline import STAGES
from tests.support import DEMO_OBJECTS, ServerProcess, make_scenes, refine_request, scrape_metrics, wait_until

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING
SERVICE = "gmflow.v1.PoseRefiner"
LONG_ITERATIONS = 64  # a call long enough to still be running when the test acts on it (~0.2 s here)
QUEUE_TEST_ITERATIONS = 256  # ~0.7 s: the queued call's 0.2 s deadline surely passes behind it
GRACE_S = 30.0  # ample for the drained work (3 long calls); the server exits as soon as it is done
TIMEOUT_S = 60.0


class HealthWatch:
    """``grpc.health.v1.Health/Watch`` in a background thread, recording every status sent."""

    def __init__(self, channel: grpc.Channel, service: str = "") -> None:
        self.statuses: list[int] = []
        self._call = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(service=service))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for response in self._call:
                self.statuses.append(response.status)
        except grpc.RpcError:
            pass  # cancelled by us, or the server went away

    def cancel(self) -> None:
        self._call.cancel()
        self._thread.join(10)


def _gauge(server: ServerProcess, name: str) -> float:
    return scrape_metrics(server.metrics_url).value(name)


def _long_request(scene) -> pb.RefinePoseRequest:
    return refine_request(scene, iterations=LONG_ITERATIONS)


@pytest.fixture(scope="module")
def scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=21)[0]


@pytest.fixture(scope="module")
def server(shipped_model_dir):
    """One worker, so a long call holds the only slot while the test queues another."""
    with ServerProcess("--max-iterations", str(QUEUE_TEST_ITERATIONS), model=shipped_model_dir, workers=1,
                       queue_size=4) as proc:
        yield proc


# ----------------------------------------------------------------------------- start


@pytest.fixture()
def slow_loading_objects(tmp_path) -> Path:
    """The demo objects plus copies under new ids: warm-up loads every mesh before SERVING,
    which keeps the server NOT_SERVING for a few seconds after it binds."""
    folder = tmp_path / "objects"
    shutil.copytree(DEMO_OBJECTS, folder)
    info = json.loads((folder / "models_info.json").read_text())
    for copy in range(7, 25):
        source = str((copy - 1) % 6 + 1)
        info[str(copy)] = {**info[source], "name": f"{info[source]['name']}-copy{copy}"}
        shutil.copy(folder / f"obj_{int(source):06d}.ply", folder / f"obj_{copy:06d}.ply")
    (folder / "models_info.json").write_text(json.dumps(info))
    return folder


def test_health_is_not_serving_until_the_model_is_loaded(shipped_model_dir, slow_loading_objects):
    proc = ServerProcess(model=shipped_model_dir, objects=slow_loading_objects, workers=1)
    try:
        proc.start(wait_serving=False)
        with proc.channel() as channel:
            watch = HealthWatch(channel, SERVICE)
            first = wait_until(lambda: watch.statuses[:1], 30, "the first health status")[0]
            assert first == NOT_SERVING
            assert proc.health(SERVICE, on_health_port=True) == NOT_SERVING  # one status, both ports
            # While loading, RPCs are refused with UNAVAILABLE (retryable), not served half-ready.
            with pytest.raises(grpc.RpcError) as err:
                pb_grpc.PoseRefinerStub(channel).GetServerInfo(pb.GetServerInfoRequest(), timeout=5)
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE
            wait_until(lambda: SERVING in watch.statuses, 120, "SERVING")
            watch.cancel()
            assert watch.statuses[0] == NOT_SERVING and watch.statuses[-1] == SERVING
            assert proc.health("") == SERVING
            assert proc.health(SERVICE, on_health_port=True) == SERVING
            info = pb_grpc.PoseRefinerStub(channel).GetServerInfo(pb.GetServerInfoRequest(), timeout=5)
            assert info.model
    finally:
        proc.stop()


def _append_a_byte_to_the_encoder(model: Path) -> None:
    with open(model / "encoder.onnx", "ab") as f:
        f.write(b"\x00")  # the manifest's sha256 no longer matches


def _drop_the_step_digest(model: Path) -> None:
    manifest = json.loads((model / "manifest.json").read_text())
    del manifest["sha256"]["step.onnx"]  # an unverified graph must not be loaded either
    (model / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(("tamper", "logged"), [
    (_append_a_byte_to_the_encoder, ("encoder.onnx", "sha256")),
    (_drop_the_step_digest, ("step.onnx", "sha256 table must cover")),
], ids=["changed encoder.onnx", "step.onnx digest missing"])
def test_unverifiable_model_makes_the_server_fail_cleanly(shipped_model_dir, tmp_path, tamper, logged):
    model = tmp_path / "tampered-model"
    shutil.copytree(shipped_model_dir, model)
    tamper(model)
    proc = ServerProcess(model=model, workers=1)
    exit_code, seen, log = proc.run_until_exit(SERVICE)
    assert exit_code != 0
    assert SERVING not in seen
    assert all(text in log for text in logged), log[-2000:]
    assert "model loading failed" in log


# ----------------------------------------------------------------------------- shutdown


def test_sigterm_drains_in_flight_calls_and_refuses_new_ones(shipped_model_dir, scene):
    proc = ServerProcess("--max-iterations", "64", "--grace-s", str(GRACE_S), model=shipped_model_dir,
                         workers=1, queue_size=2)
    with proc:
        with proc.channel() as channel:
            stub = pb_grpc.PoseRefinerStub(channel)
            watch = HealthWatch(channel, "")
            wait_until(lambda: SERVING in watch.statuses, 30, "SERVING")
            # One call computing, two admitted and waiting for the worker.
            calls = [stub.RefinePose.future(_long_request(scene), timeout=TIMEOUT_S) for _ in range(3)]
            wait_until(lambda: _gauge(proc, "gmflow_requests_in_flight") == 1
                       and _gauge(proc, "gmflow_requests_queued") == 2, 30, "1 running + 2 queued")
            t_signal = time.monotonic()
            proc.signal(signal.SIGTERM)

            wait_until(lambda: NOT_SERVING in watch.statuses, 10, "NOT_SERVING after SIGTERM")
            watch.cancel()  # a Watch is an in-flight call too; a client drops it when told
            assert proc.health("", on_health_port=True) == NOT_SERVING  # probes there see the drain
            assert not all(c.done() for c in calls), "the drain must still have work in flight"
            with pytest.raises(grpc.RpcError) as err:
                stub.RefinePose(refine_request(scene), timeout=10)
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE, err.value.details()

            for call in calls:  # every admitted call completes within the grace period
                assert call.result(timeout=GRACE_S).iterations_run == LONG_ITERATIONS
        exit_code = proc.proc.wait(GRACE_S + 10)
        elapsed = time.monotonic() - t_signal
        assert exit_code == 0, proc.log()[-2000:]
    assert elapsed < GRACE_S + 2.0, f"exit {elapsed:.1f} s after SIGTERM"

    with proc.channel() as channel, pytest.raises(grpc.RpcError) as err:
        pb_grpc.PoseRefinerStub(channel).ListObjects(pb.ListObjectsRequest(), timeout=5)
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE


def test_sigint_drains_like_sigterm(shipped_model_dir, scene):
    with ServerProcess("--max-iterations", "64", "--grace-s", str(GRACE_S), model=shipped_model_dir,
                       workers=1) as proc:
        with proc.channel() as channel:
            stub = pb_grpc.PoseRefinerStub(channel)
            call = stub.RefinePose.future(_long_request(scene), timeout=TIMEOUT_S)
            wait_until(lambda: _gauge(proc, "gmflow_requests_in_flight") == 1, 30, "a call in flight")
            proc.signal(signal.SIGINT)
            assert call.result(timeout=GRACE_S).iterations_run == LONG_ITERATIONS
        assert proc.proc.wait(GRACE_S + 10) == 0
        assert "SIGINT" in proc.log()


# ----------------------------------------------------------------------------- deadlines


def _handled(server: ServerProcess, code: str, method: str = "RefinePose") -> float:
    return scrape_metrics(server.metrics_url).value("grpc_server_handled_total", grpc_method=method, grpc_code=code)


def _assert_healthy(server: ServerProcess, stub, scene) -> None:
    wait_until(lambda: _gauge(server, "gmflow_requests_in_flight") == 0, 30, "no call in flight")
    assert server.health(SERVICE) == SERVING
    assert stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S).iterations_run > 0


def test_too_short_deadline_is_deadline_exceeded_and_the_server_stays_healthy(server, stub, scene):
    before = _handled(server, "DEADLINE_EXCEEDED")
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePose(refine_request(scene, iterations=64), timeout=0.25)
    assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    # The server noticed between steps and reported the same code (not CANCELLED).
    wait_until(lambda: _handled(server, "DEADLINE_EXCEEDED") == before + 1, 30, "the server-side DEADLINE_EXCEEDED")
    _assert_healthy(server, stub, scene)


def test_deadline_passing_in_the_queue_is_deadline_exceeded(server, stub, scene):
    long_call = stub.RefinePose.future(refine_request(scene, iterations=QUEUE_TEST_ITERATIONS), timeout=TIMEOUT_S)
    wait_until(lambda: _gauge(server, "gmflow_requests_in_flight") == 1, 30, "the long call running")
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePose(refine_request(scene), timeout=0.2)
    assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert long_call.result(timeout=TIMEOUT_S).iterations_run == QUEUE_TEST_ITERATIONS
    _assert_healthy(server, stub, scene)


def test_cancelled_call_stops_its_work(server, stub, scene):
    before = _handled(server, "CANCELLED")
    call = stub.RefinePose.future(refine_request(scene, iterations=64), timeout=TIMEOUT_S)
    wait_until(lambda: _gauge(server, "gmflow_requests_in_flight") == 1, 30, "the call running")
    assert call.cancel()
    wait_until(lambda: _handled(server, "CANCELLED") == before + 1, 30, "the server-side CANCELLED")
    _assert_healthy(server, stub, scene)


# ----------------------------------------------------------------------------- metrics


def test_metrics_expose_the_families_with_counts_matching_the_calls(server, stub, scene, demo_catalog):
    default_iterations = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S).default_iterations
    before = scrape_metrics(server.metrics_url)
    ok_calls, invalid_calls = 3, 2
    for _ in range(ok_calls):
        stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S)
    for _ in range(invalid_calls):
        bad = refine_request(scene)
        bad.initial_pose.translation[2] = -1.0
        with pytest.raises(grpc.RpcError):
            stub.RefinePose(bad, timeout=TIMEOUT_S)
    with pytest.raises(grpc.RpcError):
        stub.RefinePose(refine_request(scene, object_id="777"), timeout=TIMEOUT_S)
    objects = stub.ListObjects(pb.ListObjectsRequest(), timeout=TIMEOUT_S).objects
    after = scrape_metrics(server.metrics_url)

    def delta(name: str, **labels: str) -> float:
        return after.value(name, **labels) - before.value(name, **labels)

    rp = {"grpc_service": SERVICE, "grpc_method": "RefinePose"}
    assert delta("grpc_server_handled_total", **rp, grpc_code="OK") == ok_calls
    assert delta("grpc_server_handled_total", **rp, grpc_code="INVALID_ARGUMENT") == invalid_calls
    assert delta("grpc_server_handled_total", **rp, grpc_code="NOT_FOUND") == 1
    assert delta("grpc_server_handled_total", grpc_method="ListObjects", grpc_code="OK") == 1
    assert delta("grpc_server_handling_seconds_count", **rp) == ok_calls + invalid_calls + 1
    assert delta("grpc_server_handling_seconds_bucket", **rp, le="+Inf") == ok_calls + invalid_calls + 1
    assert delta("grpc_server_handling_seconds_sum", **rp) > 0
    assert after.label_values("gmflow_stage_seconds_count", "stage") == set(STAGES)
    for stage in STAGES:  # one observation per stage per refined request (refused ones do no stages)
        assert delta("gmflow_stage_seconds_count", stage=stage) == ok_calls, stage
    assert delta("gmflow_stage_seconds_sum", stage="step") > 0
    assert delta("gmflow_refined_objects_total") == ok_calls
    assert delta("gmflow_iterations_total") == ok_calls * default_iterations
    assert delta("gmflow_score_count") == ok_calls
    assert after.value("gmflow_requests_in_flight") == 0
    assert after.value("gmflow_requests_queued") == 0
    assert after.value("gmflow_ready") == 1
    # Every mesh was loaded once at warm-up; each refinement and each listed object is a hit.
    assert after.value("gmflow_mesh_cache_misses_total") == len(demo_catalog.ids())
    assert delta("gmflow_mesh_cache_misses_total") == 0
    assert delta("gmflow_mesh_cache_hits_total") == ok_calls + len(objects)
    assert after.value("gmflow_mesh_cache_bytes") > 0
    assert 1 <= after.value("gmflow_renderers")


def test_reflection_lists_the_pose_refiner(server):
    with server.channel() as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        services = set(database.get_services())
        assert {SERVICE, "grpc.health.v1.Health"} <= services
        service = DescriptorPool(database).FindServiceByName(SERVICE)
        assert {m.name for m in service.methods} == {"RefinePose", "RefinePoses", "ListObjects", "TrackPose",
                                                      "GetServerInfo"}
        refine = service.methods_by_name["RefinePose"].input_type
        assert {"object_id", "image", "camera", "initial_pose", "iterations"} <= set(refine.fields_by_name)
