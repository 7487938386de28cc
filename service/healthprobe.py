"""A tiny ``grpc.health.v1`` probe: exit 0 iff the target reports SERVING.

It is the container's HEALTHCHECK and the compose healthcheck, so it imports only grpc and the
health stubs (no torch, no numpy, no model) and finishes in well under a second.  By default
it asks the health port (``--health-port``, 50052), which answers even while a flood fills the
main port's concurrent-RPC limit::

    python -m service.healthprobe --target 127.0.0.1:50052 --service gmflow.v1.PoseRefiner

Exit codes follow Docker's HEALTHCHECK contract: 0 healthy, 1 unhealthy (NOT_SERVING, unknown
service, unreachable, timed out).  Docker reserves 2, so it is never used.  The reason for a
failure goes to stderr, which Docker keeps in ``docker inspect``'s health log.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.config import ServerConfig

HEALTHY, UNHEALTHY = 0, 1


def default_target() -> str:
    """The local server's health port as the container configures it (``GMFLOW_HEALTH_PORT``),
    or its main port (``GMFLOW_PORT``) when the health port is off (-1)."""
    health_port = int(os.environ.get("GMFLOW_HEALTH_PORT", ServerConfig.health_port))
    if health_port > 0:
        return f"127.0.0.1:{health_port}"
    return f"127.0.0.1:{os.environ.get('GMFLOW_PORT', ServerConfig.port)}"


def _channel(target: str, tls_ca: str, tls_cert: str, tls_key: str, authority: str) -> grpc.Channel:
    options = [("grpc.enable_retries", 0)]  # one attempt: a probe must report what it saw
    if authority:
        options.append(("grpc.ssl_target_name_override", authority))
    if not (tls_ca or tls_cert):
        return grpc.insecure_channel(target, options=options)
    creds = grpc.ssl_channel_credentials(
        root_certificates=Path(tls_ca).read_bytes() if tls_ca else None,
        private_key=Path(tls_key).read_bytes() if tls_key else None,
        certificate_chain=Path(tls_cert).read_bytes() if tls_cert else None)
    return grpc.secure_channel(target, creds, options=options)


def check(target: str, service: str = "", timeout_s: float = 3.0, tls_ca: str = "", tls_cert: str = "",
          tls_key: str = "", authority: str = "") -> tuple[bool, str]:
    """One ``Health.Check`` call.  Returns (serving, what was seen)."""
    try:
        with _channel(target, tls_ca, tls_cert, tls_key, authority) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            # Fail fast (no wait_for_ready): a refused connection is an answer, not a reason to wait.
            reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
    except grpc.RpcError as exc:
        return False, f"{exc.code().name}: {exc.details()}"
    except OSError as exc:  # unreadable TLS files
        return False, str(exc)
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    return reply.status == health_pb2.HealthCheckResponse.SERVING, status


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m service.healthprobe", description=__doc__.split("\n\n")[0])
    p.add_argument("--target", default=default_target(),
                   help="host:port (default 127.0.0.1:$GMFLOW_HEALTH_PORT, or :50052; "
                        "with the health port off (-1), :$GMFLOW_PORT or :50051)")
    p.add_argument("--service", default="", help="health service name; '' = the whole server")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds for the whole check")
    p.add_argument("--tls-ca", default="", help="PEM roots: the target speaks TLS")
    p.add_argument("--tls-cert", default="", help="client certificate PEM (mTLS)")
    p.add_argument("--tls-key", default="", help="client key PEM (mTLS)")
    p.add_argument("--authority", default="", help="TLS server name to verify, when it differs from the host")
    p.add_argument("--quiet", action="store_true", help="print nothing when healthy")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    serving, seen = check(args.target, args.service, args.timeout, args.tls_ca, args.tls_cert, args.tls_key,
                          args.authority)
    name = args.service or "<server>"
    if serving:
        if not args.quiet:
            print(f"{args.target} {name}: {seen}")
        return HEALTHY
    print(f"{args.target} {name}: {seen}", file=sys.stderr)
    return UNHEALTHY


if __name__ == "__main__":
    sys.exit(main())
