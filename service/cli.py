"""``gmflow`` command line: serve, refine, demo, loadtest, bench (serving side, no torch), and
the commands that installed packages register (:mod:`service.commands`: train, export, eval,
synth and bop come with the ``train`` extra).

Each command imports what it runs inside its function, so that building the parser (every
invocation) loads neither the renderer, nor ONNX Runtime, nor the gRPC server."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from service.commands import COMMANDS_GROUP, registered


def _cmd_serve(args: argparse.Namespace) -> int:
    from service.config import config_from  # noqa: PLC0415
    from service.server import serve  # noqa: PLC0415

    return serve(config_from(args), port_file=args.port_file or "")


def _load_pose(text: str) -> np.ndarray:
    """A pose as JSON: {"rotation": [9], "translation": [3]} or a 4x4 nested list; or @file."""
    if text.startswith("@"):
        text = Path(text[1:]).read_text()
    data = json.loads(text)
    if isinstance(data, dict):
        pose = np.eye(4)
        pose[:3, :3] = np.asarray(data["rotation"], dtype=np.float64).reshape(3, 3)
        pose[:3, 3] = np.asarray(data["translation"], dtype=np.float64)
        return pose
    return np.asarray(data, dtype=np.float64).reshape(4, 4)


def _pose_json(pose: np.ndarray) -> dict:
    return {"rotation": pose[:3, :3].reshape(-1).tolist(), "translation": pose[:3, 3].tolist()}


def _client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--target", default="localhost:50051", help="server address host:port")
    p.add_argument("--tls-ca", default="", help="CA certificate (PEM) to verify the server: enables TLS")
    p.add_argument("--tls-cert", default="", help="client certificate (PEM) for mTLS")
    p.add_argument("--tls-key", default="", help="client key (PEM) for mTLS")
    p.add_argument("--server-name", default="", help="override the TLS server name")
    p.add_argument("--timeout", type=float, default=10.0, help="per-call deadline, seconds")


def _client(args: argparse.Namespace):
    from service.client import PoseRefinerClient  # noqa: PLC0415

    return PoseRefinerClient(args.target, timeout_s=args.timeout, tls_ca=args.tls_ca, tls_cert=args.tls_cert,
                             tls_key=args.tls_key, server_name=args.server_name)


def _cmd_refine(args: argparse.Namespace) -> int:
    import cv2  # noqa: PLC0415

    from service.overlay import draw_outlines  # noqa: PLC0415

    data = Path(args.image).read_bytes()
    K = np.array([[args.fx, 0, args.cx], [0, args.fy, args.cy], [0, 0, 1.0]])
    pose0 = _load_pose(args.pose)
    import grpc  # noqa: PLC0415

    with _client(args) as client:
        try:
            result = client.refine_pose(data, K, args.object, pose0, iterations=args.iterations, return_trace=args.trace,
                                        passes=args.passes, polish_iterations=args.polish_iterations)
        except grpc.RpcError as err:
            print(f"{err.code().name}: {err.details()}", file=sys.stderr)
            return 1
        out = {"object_id": args.object, "pose": _pose_json(result.pose), "score": result.score,
               "iterations": result.iterations_run, "passes": result.passes_run,
               "polish_updates": result.polish_updates, "timings_ms": result.timings,
               "request_id": result.request_id}
        if args.trace:
            out["trace"] = [_pose_json(p) for p in result.trace]
        if args.overlay:
            if not args.objects:
                print("--overlay needs --objects (the objects folder, to draw the outline)", file=sys.stderr)
                return 2
            from service.catalog import ObjectCatalog  # noqa: PLC0415

            image = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            obj = ObjectCatalog(args.objects).get(args.object)
            canvas = draw_outlines(image, K, obj.mesh, [(pose0, (255, 60, 60)), (result.pose, (60, 255, 60))])
            cv2.imwrite(args.overlay, cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
            out["overlay"] = args.overlay
    print(json.dumps(out, indent=1))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from service.demo import run_demo  # noqa: PLC0415

    return run_demo(args)


def _cmd_loadtest(args: argparse.Namespace) -> int:
    from service.loadtest import run_loadtest  # noqa: PLC0415

    return run_loadtest(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from service.bench import run_bench  # noqa: PLC0415

    return run_bench(args)


def build_parser() -> argparse.ArgumentParser:
    from service.config import add_arguments  # noqa: PLC0415

    parser = argparse.ArgumentParser(prog="gmflow", description="GMFlow 6D pose refinement service")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="run the gRPC server (flags override GMFLOW_* environment variables)")
    add_arguments(p)
    p.add_argument("--port-file", default="",
                   help="write '<grpc port> <metrics port> <health port>' here once bound (0: off)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("refine", help="refine one pose in an image file via a running server")
    _client_args(p)
    p.add_argument("--image", required=True, help="PNG or JPEG file")
    p.add_argument("--object", required=True, help="object id")
    p.add_argument("--pose", required=True, help='initial pose JSON {"rotation":[9],"translation":[3]} or @file')
    for k in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{k}", type=float, required=True)
    p.add_argument("--iterations", type=int, default=0)
    p.add_argument("--passes", type=int, default=0, help="render-and-refine passes (0 = server default)")
    p.add_argument("--polish-iterations", type=int, default=None,
                   help="classical polish iterations after the last pass (0 = off; default: server default)")
    p.add_argument("--trace", action="store_true")
    p.add_argument("--overlay", default="",
                   help="write a PNG with the outline at the initial (red) and refined (green) pose")
    p.add_argument("--objects", default="", help="objects folder (for --overlay)")
    p.set_defaults(func=_cmd_refine)

    p = sub.add_parser("demo", help="render a scene, perturb the pose, refine it, print the errors, write an overlay")
    _client_args(p)
    p.add_argument("--start-server", action="store_true", help="start a local server for the demo")
    p.add_argument("--objects", default="", help="objects folder (default: the demo objects)")
    p.add_argument("--model", default="", help="model folder (with --start-server)")
    p.add_argument("--object", default="", help="object id (default: random)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--occluded", action="store_true")
    p.add_argument("--iterations", type=int, default=0)
    p.add_argument("--passes", type=int, default=0, help="render-and-refine passes (0 = server default)")
    p.add_argument("--polish-iterations", type=int, default=None,
                   help="classical polish iterations after the last pass (0 = off; default: server default)")
    p.add_argument("--overlay", default="demo_overlay.png")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("loadtest", help="ghz-style load test of a running server")
    _client_args(p)
    from service.loadtest import add_arguments as add_lt  # noqa: PLC0415

    add_lt(p)
    p.set_defaults(func=_cmd_loadtest)

    p = sub.add_parser("bench", help="benchmarks: service (gRPC latency, throughput, stages, CPU/RSS) and "
                                      "pipeline (ONNX Runtime vs PyTorch eager per stage, GFLOP/s)")
    from service.bench import add_arguments as add_bench  # noqa: PLC0415

    add_bench(p)
    p.set_defaults(func=_cmd_bench)

    for name, command in registered(COMMANDS_GROUP).items():
        command.add_parser(sub, name).set_defaults(func=command.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    # argparse's REMAINDER does not take leading flags (`gmflow export --checkpoint x`): hand
    # unknown arguments to the commands that parse their own (a `rest` argument), refuse them elsewhere.
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        if not hasattr(args, "rest"):
            parser.error(f"unrecognized arguments: {' '.join(unknown)}")
        args.rest = unknown + list(args.rest)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
