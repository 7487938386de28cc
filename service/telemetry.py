"""Prometheus metrics of one server instance (own registry, served on its own HTTP port)."""

from __future__ import annotations

from typing import Callable

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from service.pipeline import STAGES, StageTimes

LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
STAGE_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.2, 0.5, 1.0)


class _LiveGauges:
    """Collector reading live values (admission, caches, renderers) at scrape time."""

    def __init__(self, read: Callable[[], dict[str, float]]) -> None:
        self._read = read

    def collect(self):
        values = self._read()
        yield GaugeMetricFamily("gmflow_requests_in_flight", "Requests computing now", value=values.get("in_flight", 0))
        yield GaugeMetricFamily("gmflow_requests_queued", "Admitted requests waiting for a worker",
                                value=values.get("queued", 0))
        yield GaugeMetricFamily("gmflow_track_streams_open", "TrackPose streams open now (bounded by --max-streams)",
                                value=values.get("streams_open", 0))
        yield GaugeMetricFamily("gmflow_ready", "1 when the model is loaded and warmed up", value=values.get("ready", 0))
        yield GaugeMetricFamily("gmflow_mesh_cache_bytes", "Bytes held by the object mesh cache",
                                value=values.get("cache_bytes", 0))
        yield GaugeMetricFamily("gmflow_renderers",
                                "GL renderers (one per thread and pool that rendered: refine, polish, contour templates)",
                                value=values.get("renderers", 0))
        yield CounterMetricFamily("gmflow_mesh_cache_hits", "Object mesh cache hits", value=values.get("cache_hits", 0))
        yield CounterMetricFamily("gmflow_mesh_cache_misses", "Object mesh cache misses (mesh loads)",
                                  value=values.get("cache_misses", 0))
        yield CounterMetricFamily("gmflow_contour_templates_built", "Objects whose contour templates were rendered",
                                  value=values.get("templates_built", 0))
        yield CounterMetricFamily("gmflow_contour_templates_read",
                                  "Objects whose contour templates were read from --template-cache",
                                  value=values.get("templates_read", 0))


class Telemetry:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.started = Counter("grpc_server_started", "RPCs started", ["grpc_service", "grpc_method"], registry=r)
        self.handled = Counter("grpc_server_handled", "RPCs completed, by status code",
                               ["grpc_service", "grpc_method", "grpc_code"], registry=r)
        self.handling = Histogram("grpc_server_handling_seconds", "RPC latency until the response",
                                  ["grpc_service", "grpc_method"], buckets=LATENCY_BUCKETS, registry=r)
        self.stage = Histogram("gmflow_stage_seconds", "Time per pipeline stage and request", ["stage"],
                               buckets=STAGE_BUCKETS, registry=r)
        self.refined = Counter("gmflow_refined_objects", "Objects refined", registry=r)
        self.iterations = Counter("gmflow_iterations", "Refinement iterations run", registry=r)
        self.score = Histogram("gmflow_score", "Quality score of returned poses",
                               buckets=(0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0), registry=r)
        self.initial_kept = Counter("gmflow_initial_kept", "Objects whose initial pose the never-worse guard returned",
                                    registry=r)
        self.batch_objects = Histogram("gmflow_batch_objects", "Objects per network batch (dynamic batching)",
                                       buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64), registry=r)
        self.batch_calls = Histogram("gmflow_batch_calls", "Calls merged per network batch (dynamic batching)",
                                     buckets=(1, 2, 3, 4, 6, 8, 12, 16), registry=r)
        self.track_lost = Counter("gmflow_track_lost_frames", "TrackPose frames scored below --track-lost-score",
                                  registry=r)

    def attach_live(self, read: Callable[[], dict[str, float]]) -> None:
        self.registry.register(_LiveGauges(read))

    def observe_batch(self, objects: int, calls: int) -> None:
        self.batch_objects.observe(objects)
        self.batch_calls.observe(calls)

    def observe_stages(self, times: StageTimes) -> None:
        for name in STAGES:
            self.stage.labels(name).observe(times.ms[name] / 1e3)
