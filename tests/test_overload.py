"""Overload and shutdown under load (reliability suite).

The documented overload answer is RESOURCE_EXHAUSTED: at most ``workers`` calls compute and
``queue_size`` wait; the rest are refused at once (service/admission.py), so admitted calls
keep a bounded latency instead of queueing without end.  At SIGTERM no admitted call is lost:
each completes, and new ones are refused up front with UNAVAILABLE."""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2

from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from tests.support import ServerProcess, make_scenes, refine_request, scrape_metrics, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

WORKERS, QUEUE = 1, 2
CAPACITY = WORKERS + QUEUE
CONCURRENCY = 4 * CAPACITY  # the burst: four times what the server admits
BURST_S = 8.0
DEADLINE_S = 10.0
BACKOFF_S = 0.05  # what the proto asks of a client refused with RESOURCE_EXHAUSTED
GRACE_S = 30.0  # ample for the admitted work; the server exits as soon as it is done
OK, EXHAUSTED, UNAVAILABLE = grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE
# UNAVAILABLE messages of calls refused before any work: admission closed, the listener closed,
# or the transport refusing a new stream after GOAWAY.
CANCELLED = grpc.StatusCode.CANCELLED
REFUSED_UP_FRONT = ("shutting down", "failed to connect", "Connection refused", "GOAWAY")


@dataclass(frozen=True)
class Call:
    start: float  # time.monotonic()
    end: float
    code: grpc.StatusCode
    details: str
    compute_s: float = 0.0  # OK calls: server time outside the admission queue (total - queue)

    @property
    def latency(self) -> float:
        return self.end - self.start


class ClosedLoop:
    """``concurrency`` clients, each sending its next call when the previous one returns
    (after ``BACKOFF_S`` when refused); a client leaves on UNAVAILABLE (server gone)."""

    def __init__(self, stub, request, concurrency: int) -> None:
        self.stub, self.request = stub, request
        self.calls: list[Call] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._client, daemon=True) for _ in range(concurrency)]

    def _client(self) -> None:
        while not self._stop.is_set():
            start = time.monotonic()
            compute_s = 0.0
            try:
                timings = self.stub.RefinePose(self.request, timeout=DEADLINE_S).timings
                code, details, compute_s = OK, "", (timings.total_ms - timings.queue_ms) / 1e3
            except grpc.RpcError as err:
                code, details = err.code(), err.details() or ""
            with self._lock:
                self.calls.append(Call(start, time.monotonic(), code, details, compute_s))
            if code == UNAVAILABLE:
                return
            if code == EXHAUSTED:
                self._stop.wait(BACKOFF_S)

    def start(self) -> "ClosedLoop":
        for t in self._threads:
            t.start()
        return self

    def count(self, code: grpc.StatusCode) -> int:
        with self._lock:
            return sum(c.code == code for c in self.calls)

    def stop(self, timeout_s: float = 60.0) -> list[Call]:
        self._stop.set()
        return self.join(timeout_s)

    def join(self, timeout_s: float = 60.0) -> list[Call]:
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        assert not any(t.is_alive() for t in self._threads), "a client never got its answer"
        return list(self.calls)


def lost_at_sigterm(calls: list[Call], t_signal: float) -> list[str]:
    """The calls of a load that SIGTERM at ``t_signal`` treated wrongly (empty: none lost).

    Every call ends OK, RESOURCE_EXHAUSTED, or UNAVAILABLE refused before any work; a call in
    flight at the signal was admitted (so it completed) or refused by admission (full, or
    closing), nothing in between."""
    wrong = []
    for c in calls:
        if c.code == CANCELLED:
            # the transport's own refusal of a call that reached it as it closed: sent after
            # SIGTERM and never admitted (no compute), so nothing admitted was lost
            if not (c.start > t_signal and c.compute_s == 0.0 and c.end - c.start < 0.5):
                wrong.append(f"CANCELLED after computing or before the signal: {c}")
        elif c.code not in (OK, EXHAUSTED, UNAVAILABLE):
            wrong.append(f"{c.code.name}: {c.details}")
        elif c.code == UNAVAILABLE and not any(s in c.details for s in REFUSED_UP_FRONT):
            wrong.append(f"UNAVAILABLE, not refused up front: {c.details}")
    spanning = [c for c in calls if c.start < t_signal < c.end]
    wrong += [f"in flight at SIGTERM and dropped: {c}" for c in spanning
              if not (c.code in (OK, EXHAUSTED) or "shutting down" in c.details)]
    return wrong


@pytest.fixture(scope="module")
def scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=51)[0]


def _admission_gauges(server: ServerProcess) -> tuple[float, float]:
    m = scrape_metrics(server.metrics_url)
    return m.value("gmflow_requests_in_flight"), m.value("gmflow_requests_queued")


def test_burst_at_four_times_capacity(shipped_model_dir, scene):
    request = refine_request(scene)
    with ServerProcess(model=shipped_model_dir, workers=WORKERS, queue_size=QUEUE) as server:
        with server.channel() as channel:
            stub = pb_grpc.PoseRefinerStub(channel)
            load = ClosedLoop(stub, request, CONCURRENCY).start()
            peak_in_flight = peak_queued = 0.0
            end = time.monotonic() + BURST_S
            while time.monotonic() < end:  # watch admission from the server's side meanwhile
                in_flight, queued = _admission_gauges(server)
                peak_in_flight, peak_queued = max(peak_in_flight, in_flight), max(peak_queued, queued)
                time.sleep(0.05)
            calls = load.stop()

            codes = {c.code for c in calls}
            assert codes <= {OK, EXHAUSTED}, {c.code.name: c.details for c in calls if c.code not in (OK, EXHAUSTED)}
            admitted = [c.latency for c in calls if c.code == OK]
            compute = [c.compute_s for c in calls if c.code == OK]
            refused = [c for c in calls if c.code == EXHAUSTED]
            assert len(admitted) >= 5 and refused, f"{len(admitted)} admitted, {len(refused)} refused"
            assert max(c.latency for c in calls) < DEADLINE_S  # none ran past its deadline
            assert peak_in_flight <= WORKERS and peak_queued <= QUEUE
            # An admitted call waits for at most the calls ahead of it (one running, QUEUE - 1
            # queued), so its latency is at most CAPACITY service times, whatever the offered
            # load; an unbounded queue would make it grow with CONCURRENCY.  Service time is
            # measured under the same load (the load generator shares the CPU), with one
            # service time and 0.4 s as slack for transport and thread wake-ups: the ~150
            # refused calls a second still have their 0.9 MB raw images received and parsed,
            # in Python threads that share the GIL with the worker (every burst client reaches
            # the servicer since the thread pool also holds room for --max-streams streams;
            # 0.2 s was exceeded by 0.09 s once in five runs).  An unbounded queue would give
            # about CONCURRENCY service times, 1.7 s here.
            p99 = float(np.percentile(admitted, 99))
            service = float(np.percentile(compute, 99))
            bound = (CAPACITY + 1) * service + 0.4
            assert p99 < bound, f"p99 {p99:.3f} s vs bound {bound:.3f} s (service p99 {service:.3f} s)"
            # Refused by admission, or by gRPC's own concurrency backstop (same code).
            by_admission = [c for c in refused if "capacity" in c.details]
            assert all(c in by_admission or "Concurrent RPC limit" in c.details for c in refused), \
                {c.details for c in refused}
            print(f"\nburst: {len(calls)} calls, {len(admitted)} OK, {len(refused)} RESOURCE_EXHAUSTED, "
                  f"p50 {np.median(admitted):.3f} s, p99 {p99:.3f} s (bound {bound:.3f} s), service p99 {service:.3f} s")

            # Healthy afterwards: nothing stuck in admission, health SERVING, calls served.
            wait_until(lambda: _admission_gauges(server) == (0.0, 0.0), 30, "admission to drain")
            assert server.health() == health_pb2.HealthCheckResponse.SERVING
            stub.RefinePose(request, timeout=DEADLINE_S)
            handled = scrape_metrics(server.metrics_url)
            assert handled.value("grpc_server_handled_total", grpc_method="RefinePose",
                                 grpc_code="RESOURCE_EXHAUSTED") == len(by_admission)


def test_sigterm_under_load_loses_no_admitted_call(shipped_model_dir, scene):
    request = refine_request(scene)
    with ServerProcess("--grace-s", str(GRACE_S), model=shipped_model_dir, workers=WORKERS,
                       queue_size=QUEUE) as server:
        with server.channel() as channel:
            load = ClosedLoop(pb_grpc.PoseRefinerStub(channel), request, CONCURRENCY).start()
            wait_until(lambda: load.count(OK) >= 3, 60, "the load to run")
            wait_until(lambda: _admission_gauges(server) == (WORKERS, QUEUE), 30, "admission full")
            t_signal = time.monotonic()
            server.signal(signal.SIGTERM)
            calls = load.join(GRACE_S + 30)  # every client ends: on UNAVAILABLE, once refused
            exit_code = server.proc.wait(GRACE_S + 10)
            t_exit = time.monotonic()
            log = server.log()

    assert exit_code == 0, log[-2000:]
    assert t_exit - t_signal < GRACE_S + 2.0
    assert not lost_at_sigterm(calls, t_signal)
    completed_in_drain = [c for c in calls if c.code == OK and c.end > t_signal]
    assert completed_in_drain, "the admitted calls at SIGTERM must complete during the drain"
    assert all(c.latency < DEADLINE_S for c in calls)
    print(f"\nSIGTERM under load: {len(calls)} calls, {len(completed_in_drain)} completed during the drain, "
          f"{sum(c.code == UNAVAILABLE for c in calls)} refused with UNAVAILABLE, exit after "
          f"{t_exit - t_signal:.2f} s")
