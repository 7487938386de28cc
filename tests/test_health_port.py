"""The health port (``--health-port``): grpc.health.v1 alone, on its own threads and RPC limit.

On the main port health checks count against the same ``maximum_concurrent_rpcs`` backstop as
the traffic, so a flood past it refuses them too ("Concurrent RPC limit exceeded"), and a
liveness probe there would restart a pod that is busy, not broken.  The flood here is open
``Health.Watch`` streams: each is an RPC in flight for as long as it is open, and they cost the
server nothing else, so the test fills the limit without computing anything."""

from __future__ import annotations

import socket

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.server import EXTRA_THREADS, HEALTH_THREADS, SERVICE_NAME as SERVICE
from tests.support import ServerProcess, run_healthprobe, wait_until

SERVING = health_pb2.HealthCheckResponse.SERVING
WORKERS, QUEUE, MAX_STREAMS = 1, 1, 0
MAIN_PORT_LIMIT = WORKERS + QUEUE + MAX_STREAMS + EXTRA_THREADS  # server.py's maximum_concurrent_rpcs


@pytest.fixture(scope="module")
def small_server():
    with ServerProcess("--max-streams", str(MAX_STREAMS), workers=WORKERS, queue_size=QUEUE) as proc:
        yield proc


def test_health_port_answers_while_a_flood_fills_the_main_port(small_server):
    proc = small_server
    with proc.channel() as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        watches = []
        try:
            # One at a time, each admitted before the next opens (opened at once, gRPC admits
            # them in any order), until they hold every RPC slot of the main port.
            for _ in range(MAIN_PORT_LIMIT):
                watches.append(stub.Watch(health_pb2.HealthCheckRequest(service="")))
                assert next(watches[-1]).status == SERVING

            with pytest.raises(grpc.RpcError) as err:  # the main port's backstop refuses health too
                stub.Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=5)
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED

            for service in ("", SERVICE):
                assert proc.health(service, timeout_s=5, on_health_port=True) == SERVING
            # The probe the Dockerfile and compose run looks at the health port by default.
            env = {"GMFLOW_HEALTH_PORT": str(proc.health_port)}
            default = run_healthprobe("--service", SERVICE, "--timeout", "3", env=env)
            assert default.returncode == 0, default.stderr
            assert f"127.0.0.1:{proc.health_port}" in default.stdout
            main = run_healthprobe("--target", proc.target, "--service", SERVICE, "--timeout", "3", env=env)
            assert main.returncode == 1 and "RESOURCE_EXHAUSTED" in main.stderr
        finally:
            for watch in watches:
                watch.cancel()
    # The flood gone, the main port answers again.
    wait_until(lambda: _main_port_health(proc) == SERVING, 10, "the main port's health after the flood")


def _main_port_health(proc: ServerProcess) -> int | None:
    try:
        return proc.health(SERVICE)
    except grpc.RpcError:
        return None


def test_health_port_serves_health_and_nothing_else(small_server):
    with grpc.insecure_channel(f"127.0.0.1:{small_server.health_port}") as channel:
        with pytest.raises(grpc.RpcError) as err:
            pb_grpc.PoseRefinerStub(channel).ListObjects(pb.ListObjectsRequest(), timeout=5)
    assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED
    with pytest.raises(grpc.RpcError) as err:
        small_server.health("no.such.Service", on_health_port=True)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_open_watches_do_not_hold_the_health_ports_threads(small_server):
    """The health port has HEALTH_THREADS threads; Watch streams (Envoy and kubelet keep none,
    but a client may) must not take them from the probes' Checks."""
    with grpc.insecure_channel(f"127.0.0.1:{small_server.health_port}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        watches = [stub.Watch(health_pb2.HealthCheckRequest(service=SERVICE)) for _ in range(3 * HEALTH_THREADS)]
        try:
            assert [next(watch).status for watch in watches] == [SERVING] * len(watches)
            assert stub.Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=5).status == SERVING
        finally:
            for watch in watches:
                watch.cancel()


def test_health_port_off():
    with ServerProcess("--health-port", "-1", workers=1) as proc:
        assert proc.health_port == 0  # the port file's "off"
        assert proc.health(SERVICE) == SERVING  # the main port still serves health


@pytest.mark.parametrize("flag", ["--health-port", "--port"])
def test_a_port_in_use_is_a_clean_exit_naming_the_flag(flag):
    with socket.socket() as taken:  # bound and listening: the port is in use
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = ServerProcess(flag, str(taken.getsockname()[1]), workers=1)
        try:
            with pytest.raises(RuntimeError) as err:  # the process exits before writing its ports
                busy.start(wait_serving=False)
        finally:
            busy.stop()
    assert busy.proc.returncode == 2
    log = str(err.value)
    assert f"cannot start: could not bind {flag} 127.0.0.1:" in log and "Traceback" not in log, log[-2000:]
