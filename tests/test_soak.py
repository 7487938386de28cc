"""Soak: over a thousand mixed requests through one server process.

Bounds (stated here, reported in the README): resident memory grows by less than
``RSS_GROWTH_BOUND_MB`` between the end of warm-up and the end of the run; GL renderers never
exceed three per worker (the work runs on the workers' compute threads; a renderer each for the
refinement, the polish and the contour templates); the mesh cache loads each
mesh once and stays within its budget; the server-side latency of one fixed request, probed
alone before and after the mixed load, grows by less than ``DRIFT_FACTOR`` once the machine's own
speed change is divided out.

Why probes and not the latencies inside the run: with two clients on two cores, each call's
latency depends on which other call it shares the cores with, and that pairing drifts with the
cycle's phase. The early and late fifths of the run differed by 0.3x-2.4x on unchanged code, which
says nothing about the server. A probe runs alone, so a per-request cost that grows with the
number of requests served (a leak scanned on every call, a cache reloaded) shows in it, and a
slower VM hour is measured by the client-side CPU reference and divided out."""

from __future__ import annotations

import itertools
import statistics
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.client import camera_message, image_message, pose_message
from tests.support import ServerProcess, make_scenes, refine_request, scrape_metrics

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]  # ~2 min on an idle 2-core machine

TOTAL_REQUESTS = 1000
WARMUP_REQUESTS = 150
CLIENTS = 2
WORKERS, QUEUE = 2, 8
RSS_GROWTH_BOUND_MB = 50.0
DRIFT_FACTOR = 2.0
TIMEOUT_S = 30.0
PROBE_WARMUP, PROBE_CALLS = 5, 30


def cpu_reference_ms() -> float:
    """Best of twelve runs of a fixed single-thread numpy workload (elementwise, so no BLAS thread
    pool) in this client process: how fast the machine is right now, whatever the server's state."""
    x = np.random.default_rng(0).standard_normal(1 << 18).astype(np.float32)
    best = float("inf")
    for _ in range(12):
        t0 = time.perf_counter()
        y = x
        for _ in range(10):
            y = np.tanh(y * 1.01 + 0.1)
        best = min(best, (time.perf_counter() - t0) * 1e3)
    return best


def probe_latency_ms(stub, request) -> float:
    """Median server-side total of one request sent alone, ``PROBE_CALLS`` times in a row."""
    for _ in range(PROBE_WARMUP):
        stub.RefinePose(request, timeout=TIMEOUT_S)
    return statistics.median(stub.RefinePose(request, timeout=TIMEOUT_S).timings.total_ms for _ in range(PROBE_CALLS))


@pytest.fixture(scope="module")
def workload(demo_catalog) -> list[tuple[str, object]]:
    """One request per kind and object, cycled: single refinements of every object, a batched
    pair, a short track, a two-pass refinement with the polish (its own 256² renderers), and a
    refused request (errors must not leak either)."""
    singles = make_scenes(demo_catalog, 6, seed=61)
    pair = make_scenes(demo_catalog, 1, seed=67, object_ids=["2", "6"])[0]
    kinds: list[tuple[str, object]] = [("RefinePose", refine_request(s)) for s in singles]
    kinds.append(("RefinePoses", pb.RefinePosesRequest(
        image=image_message(pair.image), camera=camera_message(pair.K),
        objects=[pb.ObjectPose(object_id=o, initial_pose=pose_message(p))
                 for o, p in zip(pair.object_ids, pair.poses_init)])))
    start = pb.TrackPoseRequest(start=pb.TrackStart(object_id=singles[0].object_ids[0], camera=camera_message(singles[0].K),
                                                    initial_pose=pose_message(singles[0].poses_init[0])))
    frames = [pb.TrackPoseRequest(frame=pb.TrackFrame(image=image_message(singles[0].image), frame_id=i)) for i in range(2)]
    kinds.append(("TrackPose", [start, *frames]))
    kinds.append(("Polished", refine_request(singles[2], passes=2, polish_iterations=1)))
    bad = refine_request(singles[1])
    bad.initial_pose.rotation[0] = 3.0
    kinds.append(("Refused", bad))
    return kinds


def test_soak(shipped_model_dir, workload):
    # every pass asked for runs: the two-pass request renders twice even where its first pass scores high
    with ServerProcess("--pass-stop-score", "0", model=shipped_model_dir, workers=WORKERS, queue_size=QUEUE) as server:
        with server.channel() as channel:
            stub = pb_grpc.PoseRefinerStub(channel)
            probe = workload[0][1]
            reference_before, probe_before = cpu_reference_ms(), probe_latency_ms(stub, probe)
            order = itertools.cycle(range(len(workload)))
            lock = threading.Lock()
            latencies_ms: list[float] = []  # server-side total of RefinePose calls under load
            failures: list[str] = []
            samples: dict[int, tuple[int, float, float]] = {}  # done -> (rss, renderers, cache bytes)
            done = [0]

            def one(kind: str, request) -> None:
                if kind == "RefinePose":
                    resp = stub.RefinePose(request, timeout=TIMEOUT_S)
                    with lock:
                        latencies_ms.append(resp.timings.total_ms)
                elif kind == "RefinePoses":
                    assert len(stub.RefinePoses(request, timeout=TIMEOUT_S).results) == 2
                elif kind == "TrackPose":
                    assert len(list(stub.TrackPose(iter(request), timeout=TIMEOUT_S))) == 2
                elif kind == "Polished":
                    resp = stub.RefinePose(request, timeout=TIMEOUT_S)
                    assert resp.passes_run == 2 and resp.timings.polish_ms > 0
                else:
                    try:
                        stub.RefinePose(request, timeout=TIMEOUT_S)
                        raise AssertionError("the refused request was served")
                    except grpc.RpcError as err:
                        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT

            def sample(at: int) -> None:
                m = scrape_metrics(server.metrics_url)
                samples[at] = (server.rss_bytes(), m.value("gmflow_renderers"), m.value("gmflow_mesh_cache_bytes"))

            def client() -> None:
                while True:
                    with lock:
                        if done[0] >= TOTAL_REQUESTS or failures:
                            return
                        index = next(order)
                        done[0] += 1
                        at = done[0]
                    try:
                        one(*workload[index])
                    except (AssertionError, grpc.RpcError) as exc:
                        with lock:
                            failures.append(f"request {at} ({workload[index][0]}): {exc!r}")
                    if at % 100 == 0 or at == WARMUP_REQUESTS:
                        sample(at)

            threads = [threading.Thread(target=client) for _ in range(CLIENTS)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            sample(TOTAL_REQUESTS + 1)  # after the last call
            probe_after, reference_after = probe_latency_ms(stub, probe), cpu_reference_ms()
            metrics = scrape_metrics(server.metrics_url)
            health = server.health()

    assert not failures, failures[:5]
    assert health == health_pb2.HealthCheckResponse.SERVING

    rss_warm, renderers_warm, cache_warm = samples[WARMUP_REQUESTS]
    rss_end, renderers_end, cache_end = samples[TOTAL_REQUESTS + 1]
    growth_mb = (rss_end - rss_warm) / 2**20
    rss_curve = {k: round(v[0] / 2**20, 1) for k, v in sorted(samples.items())}
    print(f"\nsoak: {TOTAL_REQUESTS} requests; RSS MB by request count {rss_curve}; growth after warm-up "
          f"{growth_mb:.1f} MB; renderers {renderers_warm:.0f} -> {renderers_end:.0f}")
    assert growth_mb < RSS_GROWTH_BOUND_MB, rss_curve

    # Renderers: GL contexts are per thread and the work runs on WORKERS compute threads, so at
    # most one per worker and pool (refinement, polish, contour templates), however many RPC
    # threads carried the calls: a renderer per RPC thread, or a leak, would exceed it.
    renderer_curve = [v[1] for _, v in sorted(samples.items())]
    assert max(renderer_curve) <= 3 * WORKERS, renderer_curve
    # Mesh cache: every mesh loaded once (at warm-up), nothing reloaded or accumulated.
    assert metrics.value("gmflow_mesh_cache_misses_total") == 6
    assert cache_end == cache_warm
    assert metrics.value("gmflow_requests_in_flight") == 0 and metrics.value("gmflow_requests_queued") == 0

    assert np.isfinite(latencies_ms).all() and len(latencies_ms) > TOTAL_REQUESTS // 2

    machine = reference_after / reference_before  # > 1: the VM got slower during the run
    drift = (probe_after / probe_before) / machine
    print(f"probe latency alone: {probe_before:.1f} ms before, {probe_after:.1f} ms after; CPU reference "
          f"{reference_before:.1f} -> {reference_after:.1f} ms; drift with the machine's change divided out "
          f"{drift:.2f}x; under load median {statistics.median(latencies_ms):.1f} ms")
    assert drift < DRIFT_FACTOR, f"probe latency drifted {drift:.2f}x ({probe_before:.1f} -> {probe_after:.1f} ms)"
