"""Server configuration: one dataclass, filled from defaults < environment < command line.

Every field ``foo_bar`` is settable as ``GMFLOW_FOO_BAR`` and ``--foo-bar``.  The defaults run
the shipped model on the demo objects.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field, fields
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def _default_path(relative: str) -> str:
    """The shipped model / demo objects: next to the package in a checkout, or under
    ``GMFLOW_HOME`` (the container sets it)."""
    home = Path(os.environ.get("GMFLOW_HOME", REPO_ROOT))
    return str(home / relative)


@dataclass
class ServerConfig:
    host: str = "0.0.0.0"
    port: int = 50051  # 0 = pick a free port (tests)
    model: str = field(default_factory=lambda: _default_path("models/gmflow-small"))
    objects: str = field(default_factory=lambda: _default_path("objects/demo"))
    metrics_port: int = 9090  # Prometheus /metrics; -1 = off, 0 = pick a free port
    # grpc.health.v1 alone, plaintext, on its own port, threads and RPC limit, for liveness
    # probes: on the main port health checks count against the same concurrent-RPC backstop as
    # the traffic and are refused with it under a flood.  -1 = off, 0 = pick a free port.
    health_port: int = 50052
    workers: int = 2  # requests computed concurrently (one renderer + ORT run each)
    queue_size: int = 8  # admitted requests waiting for a worker; beyond: RESOURCE_EXHAUSTED
    # TrackPose streams open at once; beyond: RESOURCE_EXHAUSTED.  Each open stream holds an RPC
    # thread, so the bound keeps threads free for unary calls and health checks.
    max_streams: int = 16
    default_iterations: int = 0  # 0 = the model manifest's default
    max_iterations: int = 16
    # TrackPose's default when TrackStart.iterations is 0.  Each frame starts from the previous
    # result, so a frame's residual error carries into the next: tracking pays for more steps.
    track_iterations: int = 8
    # Render-and-refine passes when a request leaves `passes` 0.  1 is the paper's one render
    # per request; each more pass re-renders at the refined pose (see README: accuracy vs latency).
    default_passes: int = 1
    max_passes: int = 4
    # Classical polish iterations after the last pass when a request leaves polish_iterations
    # unset (0 = off): DIS flow + PnP at 256 px, sharper depth on well-visible objects (README).
    default_polish_iterations: int = 0
    max_polish_iterations: int = 3
    # A request that leaves never_worse unset gets this: return the initial pose where it is judged
    # better than the refined one (docs/api.md, "Never worse").
    never_worse: bool = False
    # A TrackPose frame whose score falls below this is reported lost and keeps the last trusted
    # pose (docs/api.md, "Tracking a lost object"): for the p_add_0.1d score, results below 0.2 were
    # right 7 % of the time on held-out renders, and a frame without the object scores 0.01-0.12;
    # 0 = never lost.
    track_lost_score: float = 0.2
    # Which pose each step reports (service.readout.READOUTS); "" = the model manifest's.  E.g.
    # flow_pnp_visible_aligned on the default model: more accurate, slower (README "Model").
    pose_readout: str = ""
    # HTTP/2 keepalive: the server pings a connection idle this long and closes it when the
    # ping is not answered within keepalive_timeout_s.  That is how a peer that vanished
    # without closing its TCP connection (power cut, cable pulled) gives back its open
    # TrackPose stream; 0 = off.
    keepalive_s: float = 60.0
    keepalive_timeout_s: float = 20.0
    max_message_mb: int = 16  # gRPC receive limit; bigger messages are refused before decoding
    max_image_pixels: int = 4096 * 4096
    max_objects_per_request: int = 16
    ort_threads: int = 2  # onnxruntime intra-op threads
    ort_providers: str = "CPUExecutionProvider"  # comma-separated, in priority order
    mesh_cache_mb: int = 512
    grace_s: float = 10.0  # SIGTERM: in-flight calls get this long to finish
    log_level: str = "INFO"
    log_json: bool = False
    tls_cert: str = ""  # PEM; with tls_key, the server speaks TLS
    tls_key: str = ""
    tls_client_ca: str = ""  # PEM; when set, clients must present a certificate it signed (mTLS)
    warmup: bool = True

    @property
    def providers(self) -> list[str]:
        return [p.strip() for p in self.ort_providers.split(",") if p.strip()]


def parse_bool(s: str) -> bool:
    """A flag or environment value as a boolean; anything but the usual spellings is refused."""
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off", ""):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {s!r}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = ServerConfig()
    for f in fields(ServerConfig):
        default = getattr(defaults, f.name)
        kind = parse_bool if isinstance(default, bool) else type(default)
        env = "GMFLOW_" + f.name.upper()
        parser.add_argument("--" + f.name.replace("_", "-"), type=kind, default=None,
                            help=f"(env {env}, default {default!r})")


def config_from(args: argparse.Namespace | None = None, environ: dict[str, str] | None = None) -> ServerConfig:
    environ = os.environ if environ is None else environ
    cfg = ServerConfig()
    for f in fields(ServerConfig):
        default = getattr(cfg, f.name)
        kind = parse_bool if isinstance(default, bool) else type(default)
        env = environ.get("GMFLOW_" + f.name.upper())
        if env is not None:
            setattr(cfg, f.name, kind(env))
        if args is not None and getattr(args, f.name, None) is not None:
            setattr(cfg, f.name, getattr(args, f.name))
    return cfg
