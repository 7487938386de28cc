"""Admission's compute threads: the admitted work of every call runs on one of ``workers``
threads (service/admission.py), so what the pipeline keeps per thread stays bounded."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from service import logs
from service.admission import AdmissionController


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
