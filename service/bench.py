"""``gmflow bench``: the service benchmark and the pipeline benchmark.

    gmflow bench service [--target HOST:PORT --metrics-url URL --server-pid PID] [--json out.json]
    gmflow bench ratio [--model DIR --iterations 4 --threads 2 --json out.json]
    gmflow bench pipeline [--model DIR --checkpoint FILE --threads 2 --json out.json]

``service`` starts a ``gmflow serve`` subprocess (or measures the one at ``--target``) and
drives it with the load tester (:mod:`service.loadtest`, closed loop, generated scenes of the
demo objects):

* latency at concurrency 1 for N = 4 and N = 8 iterations;
* throughput and p99 at concurrency 1, 2, 4, 8 (N = 4);
* the per-stage breakdown, from the server's Prometheus histogram ``gmflow_stage_seconds``
  (difference of two scrapes around each run: sum / count = mean per request);
* the saturation point: the first concurrency after which one more step of concurrency
  raises throughput by less than ``SATURATION_GAIN`` (latency then only queues);
* CPU (utime + stime from ``/proc/<pid>/stat`` over the run's wall time, 100 % = one core)
  and resident memory (``VmRSS`` sampled during the run, ``VmHWM``) of the server process,
  and the load tester's own CPU, since both share the machine's cores.

``ratio`` (:mod:`service.bench_ratio`) sets end to end against the model's compute floor and gRPC
against in-process, measured together in one run.

``pipeline`` (ONNX Runtime vs PyTorch eager per stage) comes with the ``train`` extra, which
registers it under the ``gmflow.bench`` entry-point group (:mod:`service.commands`); so may
other benchmarks.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from service import bench_ratio
from service.commands import BENCH_GROUP, registered
from service.loadtest import LoadSpec, RequestSet, generate_requests, open_channels, run_load

SATURATION_GAIN = 1.10  # throughput must grow >= 10 % per concurrency step to count as growing
STAGE_METRIC = "gmflow_stage_seconds"
HANDLING_METRIC = "grpc_server_handling_seconds"


# ----------------------------------------------------------------------------- server process


def read_cpu_seconds(pid: int | str) -> float:
    """User + system CPU seconds of a process so far (``/proc/<pid>/stat`` fields 14, 15)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": field 3 is index 0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def read_memory_bytes(pid: int | str) -> dict[str, int]:
    """``VmRSS`` (resident now) and ``VmHWM`` (peak resident) of a process, in bytes."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) * 1024
    return out


class ProcessSampler:
    """CPU use and resident memory of ``pid`` over a measured interval (a context manager):
    CPU from the difference of cumulative CPU seconds, RSS sampled every ``interval_s``."""

    def __init__(self, pid: int | str, interval_s: float = 0.25) -> None:
        self.pid, self.interval_s = pid, interval_s
        self._stop = threading.Event()
        self._rss: list[int] = []
        self._thread = threading.Thread(target=self._loop, name="bench-sampler", daemon=True)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._rss.append(read_memory_bytes(self.pid)["VmRSS"])

    def __enter__(self) -> "ProcessSampler":
        self._t0, self._cpu0 = time.perf_counter(), read_cpu_seconds(self.pid)
        self._rss.append(read_memory_bytes(self.pid)["VmRSS"])
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.wall_s = time.perf_counter() - self._t0
        self.cpu_s = read_cpu_seconds(self.pid) - self._cpu0
        mem = read_memory_bytes(self.pid)
        self._rss.append(mem["VmRSS"])
        self.peak_hwm = mem.get("VmHWM", 0)

    def summary(self) -> dict[str, float]:
        mib = 2.0**20
        return {"cpu_pct": round(100.0 * self.cpu_s / max(self.wall_s, 1e-9), 1),
                "rss_mib_mean": round(sum(self._rss) / len(self._rss) / mib, 1),
                "rss_mib_max": round(max(self._rss) / mib, 1), "rss_hwm_mib": round(self.peak_hwm / mib, 1)}


@dataclass
class ServerUnderTest:
    target: str
    metrics_url: str = ""
    pid: int | None = None
    proc: subprocess.Popen | None = None
    log_path: Path | None = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start_server(args: argparse.Namespace, workdir: Path) -> ServerUnderTest:
    """``gmflow serve`` on free loopback ports; returns once health reports SERVING."""
    port_file, log_path = workdir / "port", workdir / "server.log"
    cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0",
           "--health-port", "-1", "--port-file", str(port_file), "--log-level", "WARNING"]
    for flag in ("model", "objects", "workers", "ort_threads", "queue_size", "pose_readout", "max_batch",
                 "max_batch_delay_ms"):
        value = getattr(args, flag, None)
        if value not in (None, ""):
            cmd += ["--" + flag.replace("_", "-"), str(value)]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    server = ServerUnderTest("", pid=proc.pid, proc=proc, log_path=log_path)
    deadline = time.monotonic() + 180
    while not (port_file.exists() and port_file.read_text().endswith("\n")):
        if proc.poll() is not None or time.monotonic() > deadline:
            server.stop()
            raise RuntimeError(f"the server did not start:\n{log_path.read_text(errors='replace')[-3000:]}")
        time.sleep(0.1)
    port, metrics_port, _health_port = port_file.read_text().split()
    server.target, server.metrics_url = f"127.0.0.1:{port}", f"http://127.0.0.1:{metrics_port}/metrics"
    return server


def wait_serving(target: str, channel_kwargs: dict, timeout_s: float = 180.0):
    """Waits until ``target`` serves; returns its GetServerInfo (which model, which readout)."""
    from service.client import PoseRefinerClient, make_channel  # noqa: PLC0415

    with PoseRefinerClient(channel=make_channel(target, **channel_kwargs)) as client:
        client.wait_ready(timeout_s)
        return client.server_info()


# ----------------------------------------------------------------------------- metrics


def scrape(metrics_url: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Every sample of a Prometheus text endpoint, keyed by (sample name, sorted labels)."""
    from prometheus_client.parser import text_string_to_metric_families  # noqa: PLC0415

    with urllib.request.urlopen(metrics_url, timeout=10) as resp:
        text = resp.read().decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def stage_breakdown(before: dict, after: dict, iterations: int) -> dict[str, dict[str, float]]:
    """Mean milliseconds per request of each pipeline stage between two scrapes (only
    stages observed in between), plus the server's handling time of the refine RPCs."""
    def delta(name: str, labels: tuple) -> float:
        return after.get((name, labels), 0.0) - before.get((name, labels), 0.0)

    out: dict[str, dict[str, float]] = {}
    totals: dict[str, dict[str, float]] = {}
    for name, labels in after:
        if name == f"{STAGE_METRIC}_count":
            count = delta(name, labels)
            if count > 0:
                stage = dict(labels)["stage"]
                mean_ms = 1e3 * delta(f"{STAGE_METRIC}_sum", labels) / count
                out[stage] = {"mean_ms": round(mean_ms, 3), "count": int(count)}
                if stage == "step" and iterations:
                    out[stage]["per_iteration_ms"] = round(mean_ms / iterations, 3)
        elif name == f"{HANDLING_METRIC}_count" and dict(labels).get("grpc_method", "").startswith(("Refine", "Track")):
            count = delta(name, labels)
            if count > 0:
                method = dict(labels)["grpc_method"]
                totals[f"server_total[{method}]"] = {
                    "mean_ms": round(1e3 * delta(f"{HANDLING_METRIC}_sum", labels) / count, 3), "count": int(count)}
    return out | totals


# ----------------------------------------------------------------------------- measurement


@dataclass
class Bench:
    server: ServerUnderTest
    requests: RequestSet
    channel_kwargs: dict
    timeout_s: float

    def measure(self, iterations: int, concurrency: int, total: int = 0, duration_s: float = 0.0) -> dict:
        """One closed-loop run: the load report's figures, the stage breakdown, the server's
        CPU and memory, and the load tester's own CPU."""
        requests = self.requests.with_iterations(iterations)
        channels = open_channels(self.server.target, max(1, min(concurrency, 4)), **self.channel_kwargs)
        spec = LoadSpec(concurrency=concurrency, total=total, duration_s=duration_s)
        before = scrape(self.server.metrics_url) if self.server.metrics_url else {}
        client_cpu0 = read_cpu_seconds("self")
        sampler = ProcessSampler(self.server.pid) if self.server.pid else None
        try:
            if sampler:
                with sampler:
                    report = run_load(requests, channels, spec, self.timeout_s)
            else:
                report = run_load(requests, channels, spec, self.timeout_s)
        finally:
            for channel in channels:
                channel.close()
        d = report.to_dict()
        row = {"iterations": iterations, "concurrency": concurrency, "count": d["count"], "ok": d["ok"],
               "errors": d["count"] - d["ok"], "duration_s": d["duration_s"], "rps": d["rps"],
               "latency_ms": d["latency_ok_ms"], "status_codes": d["status_codes"],
               "client_cpu_pct": round(100.0 * (read_cpu_seconds("self") - client_cpu0) / d["duration_s"], 1)}
        if sampler:
            row["server"] = sampler.summary()
        if self.server.metrics_url:
            row["stages"] = stage_breakdown(before, scrape(self.server.metrics_url), iterations)
        print(f"  N={iterations} c={concurrency}: {d['count']} calls, {d['rps']:.2f}/s, "
              f"p50 {d['latency_ok_ms']['p50']} ms, p99 {d['latency_ok_ms']['p99']} ms, "
              f"{row['errors']} errors", file=sys.stderr)
        return row


def saturation_point(rows: list[dict]) -> dict:
    """The first concurrency after which throughput grows by less than SATURATION_GAIN per
    step (the highest measured one when it never stops growing)."""
    rows = sorted(rows, key=lambda r: r["concurrency"])
    for here, nxt in zip(rows, rows[1:]):
        if nxt["rps"] < SATURATION_GAIN * here["rps"]:
            return {"concurrency": here["concurrency"], "rps": here["rps"], "p99_ms": here["latency_ms"]["p99"],
                    "next_concurrency": nxt["concurrency"], "next_rps": nxt["rps"], "next_p99_ms": nxt["latency_ms"]["p99"],
                    "rule": f"next concurrency step raises throughput by < {100 * (SATURATION_GAIN - 1):.0f} %"}
    last = rows[-1]
    return {"concurrency": last["concurrency"], "rps": last["rps"], "p99_ms": last["latency_ms"]["p99"],
            "rule": "throughput still growing at the highest concurrency measured"}


# ----------------------------------------------------------------------------- report


def _fmt(v, width: int = 8, digits: int = 1) -> str:
    return f"{v:{width}.{digits}f}" if isinstance(v, (int, float)) else f"{'-':>{width}}"


def format_report(result: dict) -> str:
    lines = [f"Service benchmark: {result['rpc']}, {result['scenes']} scenes of {result['objects']}, "
             f"image {result['encoding']}; server {result['server_config']}", ""]
    lines.append("Latency at concurrency 1 (ms, OK calls):")
    lines.append("     N   calls     mean      p50      p90      p99    server CPU %   server RSS MiB")
    for row in result["latency"]:
        lat, srv = row["latency_ms"], row.get("server", {})
        lines.append(f"  {row['iterations']:4d} {row['count']:7d} {_fmt(lat['mean'])} {_fmt(lat['p50'])} {_fmt(lat['p90'])} "
                     f"{_fmt(lat['p99'])} {_fmt(srv.get('cpu_pct'), 15)} {_fmt(srv.get('rss_mib_max'), 16)}")
    for row in result["latency"]:
        stages = row.get("stages")
        if not stages:
            continue
        lines += ["", f"Per-stage breakdown at N={row['iterations']}, concurrency 1 (server metrics, mean ms per request):"]
        for name, s in stages.items():
            extra = f"  ({s['per_iteration_ms']:.2f} per iteration)" if "per_iteration_ms" in s else ""
            lines.append(f"  {name:28s} {s['mean_ms']:8.2f}{extra}")
        lines.append(f"  {'client-observed mean':28s} {row['latency_ms']['mean']:8.2f}")
    lines += ["", f"Throughput vs concurrency (N={result['sweep_iterations']}, closed loop, "
                  f"{result['sweep_duration_s']:g} s each):",
              "  conc    calls      rps      p50      p99   errors   server CPU %  server RSS MiB  client CPU %"]
    for row in result["sweep"]:
        lat, srv = row["latency_ms"], row.get("server", {})
        lines.append(f"  {row['concurrency']:4d} {row['count']:8d} {_fmt(row['rps'], 8, 2)} {_fmt(lat['p50'])} "
                     f"{_fmt(lat['p99'])} {row['errors']:8d} {_fmt(srv.get('cpu_pct'), 14)} "
                     f"{_fmt(srv.get('rss_mib_max'), 15)} {_fmt(row['client_cpu_pct'], 13)}")
    sat = result["saturation"]
    lines += ["", f"Saturation: concurrency {sat['concurrency']} at {sat['rps']:.2f} req/s (p99 {sat['p99_ms']:.1f} ms); "
                  f"{sat['rule']}" + (f": c={sat['next_concurrency']} gives {sat['next_rps']:.2f} req/s, "
                                      f"p99 {sat['next_p99_ms']:.1f} ms" if "next_rps" in sat else "")]
    if result.get("server_memory"):
        mem = result["server_memory"]
        lines.append(f"Server memory: RSS {mem['rss_mib_start']:.1f} MiB after warm-up, "
                     f"{mem['rss_mib_end']:.1f} MiB at the end, peak {mem['hwm_mib']:.1f} MiB")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", required=True)
    s = sub.add_parser("service", help="gRPC service: latency, throughput vs concurrency, stages, CPU and memory")
    s.add_argument("--target", default="", help="measure this running server instead of starting one")
    s.add_argument("--metrics-url", default="", help="its Prometheus endpoint (with --target), for the stage breakdown")
    s.add_argument("--server-pid", type=int, default=0, help="its process id (with --target, on this machine), for CPU/RSS")
    s.add_argument("--tls-ca", default="")
    s.add_argument("--tls-cert", default="")
    s.add_argument("--tls-key", default="")
    s.add_argument("--server-name", default="")
    s.add_argument("--timeout", type=float, default=30.0, help="per-call deadline, seconds")
    g = s.add_argument_group("server started by the benchmark (defaults: gmflow serve's)")
    g.add_argument("--model", default="")
    g.add_argument("--objects", default="", help="objects folder (also the source of the scenes)")
    g.add_argument("--workers", type=int, default=None)
    g.add_argument("--ort-threads", type=int, default=None)
    g.add_argument("--queue-size", type=int, default=None)
    g.add_argument("--pose-readout", default="", help="which pose the server reports (default: the model manifest's)")
    g.add_argument("--max-batch", type=int, default=None, help="dynamic batching's object bound (1 = off)")
    g.add_argument("--max-batch-delay-ms", type=float, default=None, help="dynamic batching's delay")
    m = s.add_argument_group("measurement")
    m.add_argument("--rpc", choices=("RefinePose", "RefinePoses", "TrackPose"), default="RefinePose")
    m.add_argument("--scenes", type=int, default=8)
    m.add_argument("--encoding", choices=("png", "jpeg", "raw"), default="png")
    m.add_argument("--latency-iterations", type=int, nargs="+", default=[4, 8])
    m.add_argument("--latency-requests", type=int, default=30, help="calls per latency measurement")
    m.add_argument("--concurrency-levels", type=int, nargs="+", default=[1, 2, 4, 8])
    m.add_argument("--sweep-iterations", type=int, default=4)
    m.add_argument("--sweep-duration", type=float, default=8.0, help="seconds per concurrency level")
    m.add_argument("--warmup", type=int, default=6, help="calls before measuring (renderers, caches, ORT arenas)")
    m.add_argument("--json", default="", help="write the results as JSON here")
    s.set_defaults(run_benchmark=run_service_bench)
    bench_ratio.add_parser(sub)
    for name, benchmark in registered(BENCH_GROUP).items():
        benchmark.add_parser(sub, name).set_defaults(run_benchmark=benchmark.run)


def run_bench(args: argparse.Namespace) -> int:
    return int(args.run_benchmark(args) or 0)


def run_service_bench(args: argparse.Namespace) -> int:
    from service.config import ServerConfig  # noqa: PLC0415

    channel_kwargs = {k: getattr(args, k) for k in ("tls_ca", "tls_cert", "tls_key", "server_name")}
    objects = args.objects or ServerConfig().objects
    with tempfile.TemporaryDirectory(prefix="gmflow-bench-") as tmp:
        if args.target:
            server = ServerUnderTest(args.target, args.metrics_url, args.server_pid or None)
            config = f"at {args.target}"
        else:
            print("starting the server ...", file=sys.stderr)
            server = start_server(args, Path(tmp))
            defaults = ServerConfig()
            config = (f"workers {args.workers or defaults.workers}, ort-threads {args.ort_threads or defaults.ort_threads}, "
                      f"queue {args.queue_size or defaults.queue_size}, max-batch {args.max_batch or defaults.max_batch}"
                      f" (delay {args.max_batch_delay_ms or defaults.max_batch_delay_ms} ms)")
        try:
            info = wait_serving(server.target, channel_kwargs)
            config += f"; model {info.model}, pose readout {info.pose_readout}"
            print(f"generating {args.scenes} scenes ...", file=sys.stderr)
            requests = generate_requests(objects, args.rpc, args.scenes, encoding=args.encoding)
            bench = Bench(server, requests, channel_kwargs, args.timeout)
            if args.warmup:
                bench.measure(args.sweep_iterations, 2, total=args.warmup)
            rss_start = read_memory_bytes(server.pid)["VmRSS"] if server.pid else None
            print("latency at concurrency 1 ...", file=sys.stderr)
            latency = [bench.measure(n, 1, total=args.latency_requests) for n in args.latency_iterations]
            print("throughput vs concurrency ...", file=sys.stderr)
            sweep = [bench.measure(args.sweep_iterations, c, duration_s=args.sweep_duration)
                     for c in sorted(args.concurrency_levels)]
            result = {
                "rpc": args.rpc, "objects": objects, "scenes": args.scenes, "encoding": args.encoding,
                "server_config": config, "cpu_count": os.cpu_count(), "latency": latency,
                "sweep_iterations": args.sweep_iterations, "sweep_duration_s": args.sweep_duration, "sweep": sweep,
                "saturation": saturation_point(sweep),
            }
            if server.pid:
                mem = read_memory_bytes(server.pid)
                result["server_memory"] = {"rss_mib_start": round(rss_start / 2**20, 1),
                                           "rss_mib_end": round(mem["VmRSS"] / 2**20, 1),
                                           "hwm_mib": round(mem["VmHWM"] / 2**20, 1)}
        finally:
            server.stop()
    print(format_report(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0
