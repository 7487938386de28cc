"""``gmflow bench ratio``: the served pipeline against its compute floor, measured together.

    gmflow bench ratio [--model DIR --objects DIR --iterations 4 --threads 2 --json out.json]

Absolute times from different machines, or from one machine half an hour apart (its cores'
speed drifts), cannot be compared; ratios measured in one run can.  Torch-free, so that a
runtime-only install runs it.  In one run:

* the float32 **matmul peak**: the best of ten products of two 2048x2048 matrices with
  onnxruntime's own MatMul (``service/assets/matmul.onnx``, on ``--threads`` intra-op threads)
  and with numpy; the higher counts (numpy alone can read low where the machine sets OpenBLAS
  core-type variables);
* the **compute floor** at N steps: the model's graphs' GFLOP (one encoder run and N steps at
  batch 1, counted at export and recorded in the manifest) divided by that peak.  Decode,
  crop and render are not part of the floor;
* **in-process** end to end (decode, crop, render, encode, N steps and everything between them:
  ``RefinementPipeline.refine`` on the decoded request) and **gRPC at concurrency 1**
  (RefinePose on a ``gmflow serve`` subprocess with the same model, readout and threads), calls
  alternated between the two on the same generated scenes, each as a median;
* the **saturation throughput**: closed-loop RefinePose at rising concurrency until one more
  step adds less than 10 % (``service.bench.saturation_point``), with its p99.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    from service.config import ServerConfig

MATMUL_GRAPH = Path(__file__).resolve().parent / "assets" / "matmul.onnx"
MATMUL_SIZE = 2048


def best_gflops(fn: Callable[[], object], flops: float, repeats: int) -> float:
    """GFLOP/s of the fastest of ``repeats`` calls (after one warm-up call)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return flops / best / 1e9


def matmul_peak_gflops(threads: int, n: int = MATMUL_SIZE, repeats: int = 10) -> dict[str, float]:
    """GFLOP/s of an n x n float32 product (2 n^3 FLOPs) with onnxruntime and with numpy."""
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as the service's sessions
    session = ort.InferenceSession(str(MATMUL_GRAPH), opts, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal((n, n), dtype=np.float32) for _ in range(2))
    flops = 2.0 * n**3
    return {"onnxruntime": best_gflops(lambda: session.run(None, {"a": a, "b": b}), flops, repeats),
            "numpy": best_gflops(lambda: a @ b, flops, repeats)}


def median_ms(seconds: list[float]) -> float:
    return round(1e3 * float(np.median(seconds)), 2)


class InProcess:
    """The service's pipeline in this process, fed the decoded RefinePose requests."""

    def __init__(self, cfg: ServerConfig) -> None:
        from service.stack import RefinementStack  # noqa: PLC0415

        self.cfg = cfg
        self.stack = RefinementStack.build(cfg)
        self.model, self.pipeline = self.stack.model, self.stack.pipeline

    def refine(self, request, iterations: int) -> None:
        from service import convert  # noqa: PLC0415
        from service.pipeline import RefineOptions  # noqa: PLC0415

        image = convert.image_from_proto(request.image, self.cfg.max_image_pixels)
        K = convert.camera_from_proto(request.camera, image.shape)
        target = convert.target_from(request.object_id, request.initial_pose, "object_id", "initial_pose", False)
        self.pipeline.refine(image, K, [target], RefineOptions(iterations=iterations))

    def close(self) -> None:
        self.stack.close()


def measure(args: argparse.Namespace) -> dict:
    from service.bench import Bench, saturation_point, start_server, wait_serving  # noqa: PLC0415
    from service.client import PoseRefinerClient, make_channel  # noqa: PLC0415
    from service.config import ServerConfig  # noqa: PLC0415
    from service.loadtest import generate_requests  # noqa: PLC0415

    defaults = ServerConfig()
    model_dir, objects = args.model or defaults.model, args.objects or defaults.objects
    print("matmul peak ...", file=sys.stderr)
    peak = matmul_peak_gflops(args.threads)
    requests = generate_requests(objects, "RefinePose", args.scenes, iterations=args.iterations, encoding=args.encoding)
    # the server's own defaults for everything these flags leave alone
    local = InProcess(replace(defaults, model=model_dir, objects=objects, ort_threads=args.threads,
                              pose_readout=args.pose_readout or ""))
    spec = local.model.spec
    if not spec.encoder_gflop:
        raise SystemExit(f"{model_dir}/manifest.json records no GFLOP: python -m model_export.export --count-gflop "
                         f"{model_dir}")
    server_args = argparse.Namespace(model=model_dir, objects=objects, workers=args.workers, ort_threads=args.threads,
                                     queue_size=None, pose_readout=args.pose_readout)
    with tempfile.TemporaryDirectory(prefix="gmflow-ratio-") as tmp:
        print("starting the server ...", file=sys.stderr)
        server = start_server(server_args, Path(tmp))
        try:
            info = wait_serving(server.target, {})
            with PoseRefinerClient(channel=make_channel(server.target)) as client:
                stub = client.stub
                calls = {"in_process": lambda r: local.refine(r, args.iterations),
                         "grpc": lambda r: stub.RefinePose(r, timeout=args.timeout)}
                seconds: dict[str, list[float]] = {name: [] for name in calls}
                print(f"in-process and gRPC, alternated, {args.repeats} calls each ...", file=sys.stderr)
                for i in range(args.warmup + args.repeats):
                    request = requests.items[i % len(requests)]
                    for name, call in calls.items():
                        t0 = time.perf_counter()
                        call(request)
                        if i >= args.warmup:
                            seconds[name].append(time.perf_counter() - t0)
            local.close()
            print("throughput vs concurrency ...", file=sys.stderr)
            bench = Bench(server, requests, {}, args.timeout)
            sweep = [bench.measure(args.iterations, c, duration_s=args.sweep_duration)
                     for c in sorted(args.concurrency_levels)]
        finally:
            server.stop()
    peak_gflops = max(peak.values())
    gflop = spec.gflop(args.iterations)
    floor = 1e3 * gflop / peak_gflops
    in_process, grpc_ms = median_ms(seconds["in_process"]), median_ms(seconds["grpc"])
    saturation = saturation_point(sweep)
    return {
        "model": spec.name, "pose_readout": info.pose_readout, "iterations": args.iterations, "threads": args.threads,
        "workers": args.workers or defaults.workers, "encoding": args.encoding, "scenes": args.scenes,
        "repeats": args.repeats, "cpu": cpu_name(), "cpu_count": os.cpu_count(),
        "matmul_gflops": {k: round(v, 1) for k, v in peak.items()}, "peak_gflops": round(peak_gflops, 1),
        "gflop": round(gflop, 3), "floor_ms": round(floor, 2),
        "in_process_ms": in_process, "in_process_over_floor": round(in_process / floor, 2),
        "grpc_c1_ms": grpc_ms, "grpc_over_in_process": round(grpc_ms / in_process, 3),
        "saturation": {k: saturation[k] for k in ("concurrency", "rps", "p99_ms", "rule")},
        "sweep": [{"concurrency": r["concurrency"], "rps": r["rps"], "p50_ms": r["latency_ms"]["p50"],
                   "p99_ms": r["latency_ms"]["p99"], "errors": r["errors"]} for r in sweep],
    }


def cpu_name() -> str:
    """The CPU's model name (Linux), else what the platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def format_report(r: dict) -> str:
    lines = [f"gmflow bench ratio: {r['model']} ({r['pose_readout']}), N = {r['iterations']}, batch 1, "
             f"{r['threads']} ORT threads, {r['cpu_count']} cores ({r['cpu'] or 'unknown CPU'})",
             f"  matmul peak          {r['peak_gflops']:8.1f} GFLOP/s  (onnxruntime {r['matmul_gflops']['onnxruntime']}, "
             f"numpy {r['matmul_gflops']['numpy']}; 2048x2048 float32, best of 10)",
             f"  compute floor        {r['floor_ms']:8.2f} ms       ({r['gflop']} GFLOP: encoder + {r['iterations']} steps)",
             f"  in-process           {r['in_process_ms']:8.2f} ms       {r['in_process_over_floor']:.2f} x the floor "
             f"(median of {r['repeats']}, {r['encoding']} images)",
             f"  gRPC, concurrency 1  {r['grpc_c1_ms']:8.2f} ms       {r['grpc_over_in_process']:.3f} x in-process "
             "(calls alternated)",
             f"  saturation           {r['saturation']['rps']:8.2f} req/s    "
             f"at concurrency {r['saturation']['concurrency']}, p99 {r['saturation']['p99_ms']} ms ({r['workers']} workers)"]
    for row in r["sweep"]:
        lines.append(f"    concurrency {row['concurrency']:2d}: {row['rps']:7.2f} req/s, p50 {row['p50_ms']} ms, "
                     f"p99 {row['p99_ms']} ms, {row['errors']} errors")
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("ratio", help="end to end against the compute floor, gRPC against in-process, saturation "
                                     "throughput: measured together, torch-free")
    p.add_argument("--model", default="", help="exported model folder (default: gmflow serve's)")
    p.add_argument("--objects", default="", help="objects folder, also the source of the scenes (default: gmflow serve's)")
    p.add_argument("--pose-readout", default="", help="readout of both paths (default: the model manifest's)")
    p.add_argument("--iterations", type=int, default=4, help="N of every row")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (matmul peak, both paths)")
    p.add_argument("--workers", type=int, default=None, help="the server's workers (default: gmflow serve's)")
    p.add_argument("--encoding", choices=("png", "jpeg", "raw"), default="png")
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--repeats", type=int, default=30, help="calls of each path")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--concurrency-levels", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--sweep-duration", type=float, default=8.0, help="seconds per concurrency level")
    p.add_argument("--timeout", type=float, default=30.0, help="per-call deadline, seconds")
    p.add_argument("--json", default="", help="write the results as JSON here")
    p.set_defaults(run_benchmark=run)
    return p


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    result = measure(args)
    print(format_report(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0
