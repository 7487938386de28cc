"""gRPC server assembly.  ``create_server(config)`` builds and starts everything and returns
a handle; ``main()`` adds signal handling.  The model loads in the background: health says
NOT_SERVING (and RPCs UNAVAILABLE) until it is loaded and warmed up."""

from __future__ import annotations

import logging
import signal
import threading
import time
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from gmflow.v1 import refiner_pb2, refiner_pb2_grpc
from service import logs
from service.admission import AdmissionController, StreamSlots
from service.config import ServerConfig
from service.interceptor import ErrorMappingInterceptor
from service.servicer import PoseRefinerServicer
from service.pipeline import RefinementPipeline
from service.stack import RefinementStack
from service.telemetry import Telemetry

log = logging.getLogger(__name__)

SERVICE_NAME = refiner_pb2.DESCRIPTOR.services_by_name["PoseRefiner"].full_name
EXTRA_THREADS = 8  # beyond workers + queue + streams: health checks, ListObjects, reflection stay answerable
MIN_CLIENT_PING_INTERVAL_MS = 10_000  # a client pinging more often than this gets ping strikes
# The health port's own pool and RPC limit.  Check is a dictionary lookup and the
# non-blocking Watch gives its thread back at once, so two threads answer any probe rate.
HEALTH_THREADS = 2
HEALTH_MAX_RPCS = 64


SHUTDOWN_LINGER_S = 0.5  # after the drain, keep refusing with UNAVAILABLE this long
STACK_CLOSE_WAIT_S = 2.0  # after the gRPC stop, how long work still computing may take before the stack closes


@dataclass
class ServerHandle:
    server: grpc.Server
    port: int
    config: ServerConfig
    servicer: PoseRefinerServicer
    health: health.HealthServicer
    admission: AdmissionController
    telemetry: Telemetry
    metrics_port: int | None = None
    health_port: int | None = None
    ready: threading.Event = field(default_factory=threading.Event)
    failed: list[BaseException] = field(default_factory=list)
    stack: RefinementStack | None = None  # set once the model has loaded
    _metrics_server: object | None = None
    _health_server: grpc.Server | None = None

    def wait_ready(self, timeout: float | None = None) -> bool:
        return self.ready.wait(timeout)

    def stop(self, grace_s: float | None = None) -> None:
        """Graceful: NOT_SERVING, refuse new work, let in-flight calls finish within grace."""
        grace = self.config.grace_s if grace_s is None else grace_s
        self.health.enter_graceful_shutdown()
        self.admission.close()
        # Drain through admission first: while admitted calls finish, the transport stays up
        # and new calls get UNAVAILABLE ("shutting down") from the servicer.  Stopping the
        # gRPC server at once would cancel calls that arrive meanwhile (CANCELLED, not a
        # retryable refusal).
        t0 = time.monotonic()
        self.admission.wait_idle(grace)
        # Linger briefly so that clients backing off from RESOURCE_EXHAUSTED hear UNAVAILABLE
        # before the transport goes away.
        time.sleep(min(SHUTDOWN_LINGER_S, max(grace - (time.monotonic() - t0), 0.0)))
        remaining = max(grace - (time.monotonic() - t0), 0.5)
        self.server.stop(remaining).wait(remaining + 1)
        if self._health_server is not None:  # last: probes see NOT_SERVING throughout the drain
            self._health_server.stop(0).wait(1)
        if self._metrics_server is not None:
            self._metrics_server.shutdown()
        self.admission.shutdown()
        if self.stack is None:
            return
        # A call still computing past the grace (its RPC cancelled by the stop above, its
        # compute thread not interruptible) may be rendering: closing the renderer pools under
        # it would free a GL context in use.  Wait a little longer, then leave the pools to the
        # process's exit rather than close them under running work.
        if self.admission.wait_idle(STACK_CLOSE_WAIT_S):
            self.stack.close()
        else:
            log.warning("shutdown: %d call(s) still computing %.1f s after the grace period; "
                        "renderers are left to process exit", self.admission.active, STACK_CLOSE_WAIT_S)


def _credentials(cfg: ServerConfig) -> grpc.ServerCredentials | None:
    if not cfg.tls_cert and not cfg.tls_key:
        return None
    key, cert = Path(cfg.tls_key).read_bytes(), Path(cfg.tls_cert).read_bytes()
    ca = Path(cfg.tls_client_ca).read_bytes() if cfg.tls_client_ca else None
    return grpc.ssl_server_credentials([(key, cert)], root_certificates=ca, require_client_auth=ca is not None)


def _keepalive_options(cfg: ServerConfig) -> list[tuple[str, int]]:
    # Clients' and Envoy's own pings (deploy/envoy.yaml: every 30 s) must be accepted on idle
    # connections too: gRPC's default answers a ping more often than every 5 min without
    # calls with GOAWAY (too_many_pings).
    accept_pings = [("grpc.keepalive_permit_without_calls", 1),
                    ("grpc.http2.min_recv_ping_interval_without_data_ms", MIN_CLIENT_PING_INTERVAL_MS)]
    if cfg.keepalive_s <= 0:
        return accept_pings
    return accept_pings + [("grpc.keepalive_time_ms", int(cfg.keepalive_s * 1e3)),
                           ("grpc.keepalive_timeout_ms", int(cfg.keepalive_timeout_s * 1e3)),
                           # what gRPC core (1.6x-1.8x) really times an unanswered ping with;
                           # its keepalive timeout alone is not enforced (grpc/grpc#39239)
                           ("grpc.http2.ping_timeout_ms", int(cfg.keepalive_timeout_s * 1e3)),
                           # keep pinging an open stream that is idle between frames
                           ("grpc.http2.max_pings_without_data", 0)]


def _bind(server: grpc.Server, address: str, flag: str, creds: grpc.ServerCredentials | None = None) -> int:
    """Add a listening port; a port in use (or a bad host) is an OSError naming the flag."""
    try:
        return server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
    except RuntimeError as exc:  # grpcio (>= 1.80, as pinned) raises on a failed bind
        raise OSError(f"could not bind {flag} {address}: is the port in use?") from exc


def _start_health_server(cfg: ServerConfig, health_servicer: health.HealthServicer) -> tuple[grpc.Server, int]:
    """grpc.health.v1 alone, on ``cfg.health_port``, sharing the main server's statuses.

    The main port's ``maximum_concurrent_rpcs`` counts health checks together with the traffic,
    so a flood past it refuses them too, and a liveness probe there would restart a pod that is
    busy, not broken.  Plaintext: Kubernetes' gRPC probes speak no TLS, and a status is all
    this port tells."""
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=HEALTH_THREADS, thread_name_prefix="health"),
                         maximum_concurrent_rpcs=HEALTH_MAX_RPCS)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    port = _bind(server, f"{cfg.host}:{cfg.health_port}", "--health-port")
    server.start()
    return server, port


def _build_templates(pipeline: RefinementPipeline, object_ids: list[str], threads: int) -> None:
    """The objects' contour templates, built (or read from the template cache) on ``threads``
    threads at once, one GL context each: 1.5-1.7x faster than one thread on two cores."""

    def build(object_id: str) -> None:
        try:
            pipeline.contour_templates(object_id)
        except Exception:  # noqa: BLE001 - one odd mesh must not keep the others from serving
            log.warning("contour templates of object %s could not be built at warm-up; its requests will try again",
                        object_id, exc_info=True)

    with futures.ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="warmup-templates") as pool:
        list(pool.map(build, object_ids))


def _load(handle: ServerHandle) -> None:
    cfg = handle.config
    try:
        stack = RefinementStack.build(cfg, observe_batch=handle.telemetry.observe_batch)
        handle.stack = stack
        model, catalog, pipeline = stack.model, stack.catalog, stack.pipeline
        if cfg.warmup:
            model.warmup((1, 2))
            started = time.monotonic()
            warmed = catalog.ids()[:64]
            for object_id in warmed:
                catalog.get(object_id)  # fail fast on broken meshes, warm the cache
            templates = pipeline.loop.readout.needs_contour_templates
            if templates:  # else each object's first request would wait 1.5-3 s for them
                _build_templates(pipeline, warmed, threads=cfg.workers)
            log.info("warm-up: %d objects%s in %.1f s", len(warmed), " with contour templates" if templates else "",
                     time.monotonic() - started)
        handle.servicer.attach(pipeline, catalog)
        handle.health.set("", health_pb2.HealthCheckResponse.SERVING)
        handle.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
        log.info("ready: model %s, %d objects, %d workers, queue %d, score %s", model.spec.name, len(catalog.ids()),
                 cfg.workers, cfg.queue_size, pipeline.score_kind)
        handle.ready.set()
    except BaseException as exc:  # noqa: BLE001 - reported through health and the log
        handle.failed.append(exc)
        log.exception("model loading failed; health stays NOT_SERVING")


def create_server(cfg: ServerConfig, load_in_background: bool = True) -> ServerHandle:
    cfg.validate()
    telemetry = Telemetry()
    admission = AdmissionController(cfg.workers, cfg.queue_size)
    streams = StreamSlots(cfg.max_streams)
    servicer = PoseRefinerServicer(cfg, admission, telemetry, streams)
    # Threads for the admitted unary calls, the open streams and a reserve (EXTRA_THREADS) for
    # health checks and calls being refused; gRPC refuses anything past it.
    capacity = cfg.workers + cfg.queue_size + cfg.max_streams
    max_bytes = cfg.max_message_mb * 2**20
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=capacity + EXTRA_THREADS, thread_name_prefix="rpc"),
        interceptors=[ErrorMappingInterceptor(telemetry)],
        options=[("grpc.max_receive_message_length", max_bytes), ("grpc.max_send_message_length", max_bytes),
                 ("grpc.so_reuseport", 1), *_keepalive_options(cfg)],
        maximum_concurrent_rpcs=capacity + EXTRA_THREADS,  # hard backstop behind the admission queue
    )
    refiner_pb2_grpc.add_PoseRefinerServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server)
    address = f"{cfg.host}:{cfg.port}"
    creds = _credentials(cfg)
    port = _bind(server, address, "--port", creds)
    handle = ServerHandle(server=server, port=port, config=cfg, servicer=servicer, health=health_servicer,
                          admission=admission, telemetry=telemetry)
    if cfg.health_port >= 0:
        handle._health_server, handle.health_port = _start_health_server(cfg, health_servicer)
    telemetry.attach_live(lambda: {
        "in_flight": admission.active, "queued": admission.waiting, "streams_open": streams.open,
        "ready": float(handle.ready.is_set()),
        "cache_bytes": servicer.catalog.cached_bytes if servicer.catalog else 0,
        "cache_hits": servicer.catalog.hits if servicer.catalog else 0,
        "cache_misses": servicer.catalog.misses if servicer.catalog else 0,
        "renderers": handle.stack.renderer_count if handle.stack is not None else 0,
        "templates_built": handle.stack.pipeline.template_cache.builds if handle.stack is not None else 0,
        "templates_read": handle.stack.pipeline.template_cache.hits if handle.stack is not None else 0,
    })
    if cfg.metrics_port >= 0:
        from prometheus_client import start_http_server  # noqa: PLC0415

        metrics_server, _ = start_http_server(cfg.metrics_port, addr=cfg.host, registry=telemetry.registry)
        handle._metrics_server = metrics_server
        handle.metrics_port = metrics_server.server_port
    server.start()
    log.info("listening on %s (port %d, %s), metrics on %s, health on %s", address, port,
             "TLS" if creds else "plaintext", handle.metrics_port, handle.health_port)
    if load_in_background:
        threading.Thread(target=_load, args=(handle,), name="model-loader", daemon=True).start()
    else:
        _load(handle)
    return handle


def serve(cfg: ServerConfig, port_file: str = "") -> int:
    """Run until SIGTERM/SIGINT, then drain gracefully.  Returns the exit code."""
    logs.configure(cfg.log_level, cfg.log_json)
    try:
        handle = create_server(cfg)
    except (OSError, ValueError) as exc:  # a flag's value: say which, without a traceback
        log.error("cannot start: %s", exc)
        return 2
    if port_file:
        Path(port_file).write_text(f"{handle.port} {handle.metrics_port or 0} {handle.health_port or 0}\n")
    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %s: draining (grace %.1f s)", signal.Signals(signum).name, cfg.grace_s)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not stop.wait(0.5):
        if handle.failed:
            log.error("exiting: the model could not be loaded")
            handle.stop(0)
            return 2
    handle.stop()
    log.info("stopped")
    return 0
