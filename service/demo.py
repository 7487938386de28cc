"""``gmflow demo``: render a scene of a demo object, perturb its pose, refine it through the
server (a running one, or one started for the demo), print the errors and write an overlay."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from service import geometry as geo
from service.catalog import ObjectCatalog
from service.client import PoseRefinerClient
from service.config import ServerConfig
from service.metrics import add
from service.overlay import draw_outlines
from service.rendering import Renderer
from service.scenes import make_scene


def _errors(pose: np.ndarray, gt: np.ndarray, points: np.ndarray, diameter: float) -> dict:
    err = add(pose, gt, points)
    return {"add_mm": round(1e3 * err, 2), "add_over_diameter": round(err / diameter, 4),
            "rotation_deg": round(geo.rotation_angle_deg(pose[:3, :3], gt[:3, :3]), 2),
            "translation_mm": round(1e3 * float(np.linalg.norm(pose[:3, 3] - gt[:3, 3])), 2)}


def start_local_server(model: str = "", objects: str = "", extra: list[str] | None = None) -> tuple[subprocess.Popen, str]:
    """Start ``gmflow serve`` on a free port; returns (process, address) once it is SERVING."""
    port_file = Path(tempfile.mkdtemp()) / "port"
    cmd = [sys.executable, "-m", "service.cli", "serve", "--port", "0", "--metrics-port", "-1",
           "--health-port", "-1", "--host", "127.0.0.1", "--port-file", str(port_file)]
    if model:
        cmd += ["--model", model]
    if objects:
        cmd += ["--objects", objects]
    proc = subprocess.Popen(cmd + (extra or []))
    deadline = time.monotonic() + 120
    # The server writes "<port> <metrics port>\n"; the newline marks a complete write.
    while not port_file.exists() or not port_file.read_text().endswith("\n"):
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:  # do not leave a half-started server behind
                proc.kill()
                proc.wait()
            raise RuntimeError("the demo server did not start")
        time.sleep(0.1)
    return proc, f"127.0.0.1:{port_file.read_text().split()[0]}"


def run_demo(args: argparse.Namespace) -> int:
    objects = args.objects or ServerConfig().objects
    catalog = ObjectCatalog(objects)
    rng = np.random.default_rng(args.seed)
    with Renderer(640, 480) as renderer:
        scene = make_scene(catalog, renderer, rng, [args.object] if args.object else None, occluded=args.occluded)
    proc, target = (None, args.target)
    if args.start_server:
        proc, target = start_local_server(args.model, objects)
    try:
        with PoseRefinerClient(target, timeout_s=args.timeout, tls_ca=args.tls_ca, tls_cert=args.tls_cert,
                               tls_key=args.tls_key, server_name=args.server_name) as client:
            client.wait_ready(120)
            object_id = scene.object_ids[0]
            ok, png = cv2.imencode(".png", cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR))
            result = client.refine_pose(png.tobytes(), scene.K, object_id, scene.poses_init[0], iterations=args.iterations,
                                        passes=args.passes, polish_iterations=args.polish_iterations)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
    obj = catalog.get(object_id)
    report = {
        "object_id": object_id, "name": obj.info.name,
        "before": _errors(scene.poses_init[0], scene.poses_gt[0], obj.points, obj.info.diameter),
        "after": _errors(result.pose, scene.poses_gt[0], obj.points, obj.info.diameter),
        "score": round(result.score, 3), "iterations": result.iterations_run, "passes": result.passes_run,
        "polish_updates": result.polish_updates,
        "server_ms": round(result.timings["total_ms"], 1), "overlay": args.overlay,
    }
    canvas = draw_outlines(scene.image, scene.K, obj.mesh,
                           [(scene.poses_init[0], (255, 60, 60)), (result.pose, (60, 255, 60))])
    cv2.imwrite(args.overlay, cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    print(json.dumps(report, indent=1))
    return 0
