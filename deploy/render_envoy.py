"""Render ``deploy/envoy.yaml`` (a template with ``${NAME}`` placeholders) into an Envoy config.

Standard library only: docker compose runs it in a bare ``python:3.11-slim-bookworm`` container
before Envoy starts, and the tests run it with loopback endpoints.  The defaults are the compose
values::

    # compose: one DNS name, one host per replica address it resolves to
    python deploy/render_envoy.py --discovery STRICT_DNS --upstream refiner:50051 -o envoy.yaml
    # tests: fixed loopback servers, ports picked by the kernel
    python deploy/render_envoy.py --discovery STATIC --upstream 127.0.0.1:40001 \\
        --upstream 127.0.0.1:40002 --health-port 40003 --health-port 40004 \\
        --listen 127.0.0.1:0 --admin 127.0.0.1:0 -o envoy.yaml

A placeholder without a value, or a value without a placeholder, is an error: the template and
this script cannot drift apart silently.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import re
import sys
from pathlib import Path
from string import Template

TEMPLATE = Path(__file__).resolve().parent / "envoy.yaml"
DISCOVERY_TYPES = ("STATIC", "STRICT_DNS", "LOGICAL_DNS")
_DURATION = re.compile(r"^\d+(\.\d+)?s$")  # protobuf Duration in YAML, e.g. "2s", "0.5s"


def split_host_port(address: str) -> tuple[str, int]:
    """``host:port`` -> (host, port); IPv6 hosts in brackets (``[::1]:50051``)."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"not host:port: {address!r}")
    return host.strip("[]"), int(port)


def lb_endpoints(upstreams: list[str], health_ports: list[int]) -> str:
    """The cluster's endpoint list as a one-line YAML flow sequence (JSON is YAML).

    ``health_ports``: one for every upstream, or one for all; 0 health-checks the serving port.
    The refiner's own health port answers while a flood fills the serving port's concurrent-RPC
    limit: checked there instead, every replica of a flooded fleet would fail its checks, and
    with no panic routing Envoy would refuse all traffic instead of the overflow."""
    if len(health_ports) not in (1, len(upstreams)):
        raise ValueError(f"--health-port given {len(health_ports)} times for {len(upstreams)} upstreams "
                         "(give it once for all, or once per --upstream)")
    if len(health_ports) == 1:
        health_ports = health_ports * len(upstreams)
    entries = []
    for address, health_port in zip(upstreams, health_ports):
        host, port = split_host_port(address)
        endpoint: dict = {"address": {"socket_address": {"address": host, "port_value": port}}}
        if health_port:
            endpoint["health_check_config"] = {"port_value": health_port}
        entries.append({"endpoint": endpoint})
    return json.dumps(entries)


def _duration(text: str) -> str:
    if not _DURATION.match(text):
        raise argparse.ArgumentTypeError(f"not a duration in seconds like '2s' or '0.5s': {text!r}")
    return text


def template_values(args: argparse.Namespace) -> dict[str, str]:
    """Placeholder name -> text, from the parsed command line."""
    if args.discovery == "STATIC" and any(not _is_ip(split_host_port(u)[0]) for u in args.upstream):
        raise ValueError("STATIC endpoints must be IP addresses; use STRICT_DNS for names")
    listen_host, listen_port = split_host_port(args.listen)
    admin_host, admin_port = split_host_port(args.admin)
    return {
        "LISTEN_ADDRESS": listen_host,
        "LISTEN_PORT": str(listen_port),
        "ADMIN_ADDRESS": admin_host,
        "ADMIN_PORT": str(admin_port),
        "UPSTREAM_DISCOVERY": args.discovery,
        "UPSTREAM_LB_ENDPOINTS": lb_endpoints(args.upstream, args.health_port),
        "HEALTH_CHECK_INTERVAL": args.health_check_interval,
        "PER_TRY_TIMEOUT": args.per_try_timeout,
        "ROUTE_TIMEOUT": args.route_timeout,
        "NUM_RETRIES": str(args.num_retries),
    }


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def render(template_text: str, values: dict[str, str]) -> str:
    """Substitute every placeholder; refuse missing or unused values."""
    template = Template(template_text)
    wanted = set(template.get_identifiers())
    if missing := wanted - values.keys():
        raise KeyError(f"no value for template placeholders {sorted(missing)}")
    if unused := values.keys() - wanted:
        raise KeyError(f"values for placeholders the template lacks: {sorted(unused)}")
    return template.substitute(values)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--template", type=Path, default=TEMPLATE)
    p.add_argument("-o", "--output", type=Path, help="write here (default: stdout)")
    p.add_argument("--discovery", choices=DISCOVERY_TYPES, default="STRICT_DNS")
    p.add_argument("--upstream", action="append", metavar="HOST:PORT",
                   help="a replica (STATIC) or a DNS name resolving to all replicas (STRICT_DNS); repeatable; "
                        "default refiner:50051")
    p.add_argument("--health-port", action="append", type=int, metavar="PORT",
                   help="the replicas' --health-port, where Envoy's health checks go: once for all upstreams or "
                        "once per --upstream; 0 = the serving port; default 50052")
    p.add_argument("--listen", default="0.0.0.0:50051", metavar="HOST:PORT", help="where clients connect")
    p.add_argument("--admin", default="0.0.0.0:9901", metavar="HOST:PORT",
                   help="Envoy's admin and /stats/prometheus endpoint")
    p.add_argument("--health-check-interval", type=_duration, default="2s")
    p.add_argument("--per-try-timeout", type=_duration, default="5s",
                   help="one attempt on one replica; above the slowest admitted call (queue wait included)")
    p.add_argument("--route-timeout", type=_duration, default="30s", help="all attempts of one call together")
    p.add_argument("--num-retries", type=int, default=3)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.upstream = args.upstream or ["refiner:50051"]
    args.health_port = args.health_port or [50052]
    try:
        text = render(args.template.read_text(), template_values(args))
    except (KeyError, ValueError) as exc:
        print(f"render_envoy: {exc}", file=sys.stderr)
        return 2
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
