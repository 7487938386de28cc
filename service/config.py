"""Server configuration: one dataclass, filled from defaults < environment < command line.

Every setting is defined once, here: its default, help, bounds and the ``ServerInfo`` field that
reports it.  Every field ``foo_bar`` is settable as ``GMFLOW_FOO_BAR`` and ``--foo-bar``
(:mod:`service.settings`); :meth:`ServerConfig.validate` checks the bounds and how settings
relate; the servicer reads its limits from the effective config and ``GetServerInfo`` reports
it.  The defaults run the shipped model on the demo objects.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Mapping

from service import settings
from service.settings import parse_bool, setting

__all__ = ["ENV_PREFIX", "REPO_ROOT", "ServerConfig", "add_arguments", "config_from", "parse_bool"]

REPO_ROOT = Path(__file__).resolve().parent.parent
ENV_PREFIX = "GMFLOW_"


def _default_path(relative: str) -> str:
    """The shipped model / demo objects: next to the package in a checkout, or under
    ``GMFLOW_HOME`` (the container sets it)."""
    home = Path(os.environ.get("GMFLOW_HOME", REPO_ROOT))
    return str(home / relative)


@dataclass
class ServerConfig:
    host: str = setting("0.0.0.0", help="address to listen on")
    port: int = setting(50051, help="gRPC port; 0 = pick a free port (tests)", minimum=0, maximum=65535)
    model: str = setting(default_factory=lambda: _default_path("models/gmflow-small"), help="exported model folder")
    objects: str = setting(default_factory=lambda: _default_path("objects/demo"),
                           help="objects folder (meshes and objects.json) or a BOP models folder")
    metrics_port: int = setting(9090, help="Prometheus /metrics port; -1 = off, 0 = pick a free port",
                                minimum=-1, maximum=65535)
    # On the main port health checks count against the same concurrent-RPC backstop as the
    # traffic and are refused with it under a flood: liveness probes get their own port.
    health_port: int = setting(50052, help="grpc.health.v1 alone, plaintext, with its own threads, for liveness "
                                           "probes; -1 = off, 0 = pick a free port", minimum=-1, maximum=65535)
    workers: int = setting(2, help="requests computed concurrently (one renderer and ORT run each)", minimum=1,
                               server_info="workers")
    # On few cores the network's intra-op threads use them all, so merging concurrent calls
    # trades idle waiting for larger products; whether it pays is measured (docs/performance.md).
    max_batch: int = setting(1, help="dynamic batching: most objects of concurrent calls refined in one network "
                                     "batch; 1 = off (each call runs its own)", minimum=1, maximum=64,
                                 server_info="max_batch")
    max_batch_delay_ms: float = setting(2.0, help="dynamic batching: how long the oldest waiting call waits for "
                                                  "others to join its batch", minimum=0.0, maximum=100.0,
                                        server_info="max_batch_delay_ms")
    queue_size: int = setting(8, help="admitted requests waiting for a worker; beyond: RESOURCE_EXHAUSTED", minimum=0,
                                  server_info="queue_size")
    # Each open stream holds an RPC thread: the bound keeps threads free for unary calls and health checks.
    max_streams: int = setting(16, help="TrackPose streams open at once (0: TrackPose refused); beyond: "
                                        "RESOURCE_EXHAUSTED", minimum=0, server_info="max_streams")
    default_iterations: int = setting(0, help="iterations when a request leaves them 0; 0 = the model manifest's",
                                      minimum=0, server_info="default_iterations")
    max_iterations: int = setting(16, help="most iterations a request may ask for", minimum=1,
                                  server_info="max_iterations")
    # Each frame starts from the previous result, so a frame's residual error carries into the
    # next: tracking pays for more steps.
    track_iterations: int = setting(8, help="TrackPose's iterations per frame when TrackStart leaves them 0 "
                                            "(capped by --max-iterations)", minimum=0,
                                    server_info="default_track_iterations")
    # 1 is the paper's one render per request; each more pass re-renders at the refined pose.
    default_passes: int = setting(1, help="render-and-refine passes when a request leaves passes 0",
                                  minimum=1, server_info="default_passes")
    max_passes: int = setting(4, help="most passes a request may ask for", minimum=1, server_info="max_passes")
    # A later pass can wander off a pose an earlier one had right; the score says which to keep
    # (chosen on held-out training-split samples, docs/accuracy.md#passes).  The choices are
    # service.pipeline.PASS_ANSWERS, written out: the container's health probe imports this module.
    pass_answer: str = setting("best_score", help="which of a request's passes answers: best_score (the "
                                                  "best-scored pass) or last", choices=("best_score", "last"),
                               server_info="pass_answer")
    pass_stop_score: float = setting(0.9, help="an object whose pass scores at least this takes no further pass; "
                                               "0 = every pass asked for runs", minimum=0.0, maximum=1.0,
                                     server_info="pass_stop_score")
    default_polish_iterations: int = setting(
        0, help="classical polish iterations (DIS flow + PnP at 256 px) when a request leaves polish_iterations "
                "unset; 0 = off", minimum=0, server_info="default_polish_iterations")
    max_polish_iterations: int = setting(3, help="most polish iterations a request may ask for", minimum=0,
                                         server_info="max_polish_iterations")
    never_worse: bool = setting(False, help="a request's never_worse when it leaves it unset: return the initial "
                                            "pose where it is judged better (docs/api.md, Never worse)",
                                server_info="never_worse")
    # For the p_add_0.1d score, results below 0.2 were right 7 % of the time on held-out renders,
    # and a frame without the object scores 0.01-0.12 (docs/api.md, "Tracking a lost object").
    track_lost_score: float = setting(0.2, help="a TrackPose frame scoring below this is lost and keeps the last "
                                                "trusted pose; 0 = never lost", minimum=0.0, maximum=1.0,
                                      server_info="track_lost_score")
    pose_readout: str = setting("", help="which pose each step reports (service.readout.READOUTS); "
                                         "empty = the model manifest's", server_info="pose_readout")
    # How a peer that vanished without closing its TCP connection (power cut, cable pulled) gives
    # back its open TrackPose stream: pinged when idle, closed when the ping goes unanswered.
    keepalive_s: float = setting(60.0, help="HTTP/2 keepalive: ping a connection idle this long; 0 = off",
                                 minimum=0.0)
    keepalive_timeout_s: float = setting(20.0, help="close a connection whose keepalive ping is not answered "
                                                    "within this", minimum=0.0)
    max_message_mb: int = setting(16, help="gRPC message limit; bigger messages are refused before decoding",
                                  minimum=1)
    max_image_pixels: int = setting(4096 * 4096, help="largest image accepted (width x height)", minimum=1,
                                    server_info="max_image_pixels")
    max_objects_per_request: int = setting(16, help="most objects in one RefinePoses call", minimum=1,
                                           server_info="max_objects_per_request")
    ort_threads: int = setting(2, help="onnxruntime intra-op threads", minimum=0)
    ort_providers: str = setting("CPUExecutionProvider", help="onnxruntime providers, comma-separated, in "
                                                              "priority order")
    mesh_cache_mb: int = setting(512, help="bytes of meshes (and their contour templates) kept loaded", minimum=1)
    template_cache: str = setting("", help="folder keeping the objects' contour templates between starts (built "
                                           "once per mesh, 1.5-3 s each); empty = built again after each start")
    grace_s: float = setting(10.0, help="SIGTERM: in-flight calls get this long to finish", minimum=0.0)
    log_level: str = setting("INFO", help="log level", choices=("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"))
    log_json: bool = setting(False, help="log one JSON object per line")
    tls_cert: str = setting("", help="PEM certificate; with --tls-key, the server speaks TLS")
    tls_key: str = setting("", help="PEM private key of --tls-cert")
    tls_client_ca: str = setting("", help="PEM; when set, clients must present a certificate it signed (mTLS)")
    warmup: bool = setting(True, help="run the model once and load the first 64 meshes (and their contour "
                                      "templates, where the readout uses them) before reporting SERVING")

    @property
    def providers(self) -> list[str]:
        return [p.strip() for p in self.ort_providers.split(",") if p.strip()]

    def validate(self) -> None:
        """Raise ValueError naming the flag of the first setting out of its bounds or at odds
        with another one."""
        settings.check_bounds(self)
        if self.default_passes > self.max_passes:
            raise ValueError(f"--default-passes {self.default_passes} must be in 1..--max-passes ({self.max_passes})")
        if self.default_polish_iterations > self.max_polish_iterations:
            raise ValueError(f"--default-polish-iterations {self.default_polish_iterations} must be in "
                             f"0..--max-polish-iterations ({self.max_polish_iterations})")
        if self.default_iterations > self.max_iterations:
            raise ValueError(f"--default-iterations {self.default_iterations} must be in "
                             f"0..--max-iterations ({self.max_iterations})")
        if self.keepalive_s > 0 and self.keepalive_timeout_s <= 0:
            raise ValueError(f"--keepalive-timeout-s {self.keepalive_timeout_s} must be > 0 while --keepalive-s is on")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("TLS needs both --tls-cert and --tls-key")
        if self.tls_client_ca and not self.tls_cert:
            raise ValueError("--tls-client-ca needs --tls-cert and --tls-key (mTLS is TLS first)")
        if self.pose_readout:
            # imported here: the container's health probe imports this module and stays light
            from service.readout import check_readout  # noqa: PLC0415

            try:
                check_readout(self.pose_readout)
            except ValueError as exc:
                raise ValueError(f"--pose-readout: {exc}") from None

    def effective(self, model_default_iterations: int, model_pose_readout: str) -> ServerConfig:
        """The settings as served: the model's defaults where a setting defers to them, TrackPose's
        default capped by the maximum."""
        default_iterations = min(self.default_iterations or model_default_iterations, self.max_iterations)
        return replace(self, default_iterations=default_iterations,
                       track_iterations=min(self.track_iterations or default_iterations, self.max_iterations),
                       pose_readout=self.pose_readout or model_pose_readout)

    def server_info(self) -> dict[str, Any]:
        """``ServerInfo`` field -> value, for every setting it reports."""
        return {f.metadata["server_info"]: getattr(self, f.name) for f in fields(self) if f.metadata["server_info"]}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    settings.add_arguments(parser, ServerConfig, env_prefix=ENV_PREFIX)


def config_from(args: argparse.Namespace | None = None, environ: Mapping[str, str] | None = None) -> ServerConfig:
    return settings.from_arguments(ServerConfig, args, environ, env_prefix=ENV_PREFIX)
