"""Admission's compute threads: the admitted work of every call runs on one of ``workers``
threads (service/admission.py), so what the pipeline keeps per thread stays bounded; and the
server's stop never closes the renderers under work still running there."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import grpc
import pytest
from grpc_health.v1 import health

from service import logs
from service import server as server_module
from service.admission import AdmissionController
from service.config import ServerConfig


def test_admitted_work_runs_on_the_workers_compute_threads():
    """Whatever thread carries a call, its work runs on one of ``workers`` compute threads (so
    per-thread renderers stay one per worker), with the caller's context variables, and its
    exception comes back to the caller."""
    admission = AdmissionController(workers=2, queue_size=30)

    def call(i: int) -> tuple[str, str]:
        logs.request_id.set(f"req-{i}")
        with admission.admit(10.0):
            return admission.run(lambda: (threading.current_thread().name, logs.request_id.get()))

    with ThreadPoolExecutor(max_workers=16) as rpc_threads:  # many carriers, as gRPC's pool
        seen = list(rpc_threads.map(call, range(64)))
    assert {request for _, request in seen} == {f"req-{i}" for i in range(64)}
    assert all(request == f"req-{i}" for i, (_, request) in enumerate(seen))
    assert 1 <= len({thread for thread, _ in seen}) <= 2 and all(t.startswith("compute") for t, _ in seen)
    with admission.admit(10.0), pytest.raises(ZeroDivisionError):
        admission.run(lambda: 1 / 0)
    admission.shutdown()


class RecordingStack:
    """Stands in for the RefinementStack: records whether (and while what) it was closed."""

    def __init__(self, work_running: threading.Event) -> None:
        self.work_running = work_running
        self.closed_while_running: bool | None = None

    def close(self) -> None:
        self.closed_while_running = self.work_running.is_set()


@pytest.mark.parametrize("work_s, closed", [(0.3, True), (30.0, False)])
def test_stop_never_closes_the_renderers_under_work_still_computing(work_s, closed, monkeypatch):
    """A call computing past the grace period (its RPC cancelled, its thread not interruptible)
    may be rendering: stop() waits a little for it and closes the stack only once no work
    runs; work that outlasts that wait leaves the stack open for process exit."""
    monkeypatch.setattr(server_module, "STACK_CLOSE_WAIT_S", 1.0)
    admission = AdmissionController(workers=1, queue_size=0)
    running, release = threading.Event(), threading.Event()

    def work() -> None:
        running.set()
        release.wait(work_s)
        running.clear()

    def call() -> None:
        with admission.admit(10.0):
            admission.run(work)

    caller = threading.Thread(target=call)
    caller.start()
    assert running.wait(5)
    stack = RecordingStack(running)
    grpc_server = grpc.server(ThreadPoolExecutor(max_workers=1))
    handle = server_module.ServerHandle(server=grpc_server, port=0, config=ServerConfig(grace_s=0.1),
                                        servicer=None, health=health.HealthServicer(), admission=admission,
                                        telemetry=None, stack=stack)
    handle.stop()
    if closed:
        assert stack.closed_while_running is False  # closed, after the work had ended
    else:
        assert stack.closed_while_running is None  # never closed while it ran
    release.set()
    caller.join(5)
