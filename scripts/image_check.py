"""The host side of ``scripts/image.sh test``: checks of the running container from outside it,
and the report of the whole test.

    python -m scripts.image_check probe --output probe.json
        against the container's published ports: grpc health SERVING (serving and health ports),
        ListObjects names the demo objects, RefinePose on generated demo scenes (as `gmflow demo`
        makes them) comes back within ADD 0.1 d of the truth and closer than it started,
        Prometheus metrics answer and count those calls.  Exit 1 if a check fails.
    python -m scripts.image_check report --work DIR --image NAME --base NAME --output REPORT.md
        REPORT.md and REPORT.json from what image.sh gathered in DIR.  Exit 1 if a check failed.
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.request
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from prometheus_client.parser import text_string_to_metric_families

from scripts import run_record
from service.catalog import ObjectCatalog
from service.client import PoseRefinerClient
from service.config import ServerConfig
from service.metrics import add_or_adds

SERVICE = "gmflow.v1.PoseRefiner"
DEMO_OBJECTS = run_record.REPO_ROOT / "objects" / "demo"
CORRECT_ADD_FRACTION = 0.1  # of the diameter: the ADD-0.1d criterion of the paper and the README
SCENE_SEEDS = (0, 1, 2)
CALL_TIMEOUT_S = 60.0
GRACE_SLACK_S = 5.0  # SIGTERM: the process may take this much past GMFLOW_GRACE_S to exit


# ----------------------------------------------------------------------------- probe


def check(passed: bool, **detail) -> dict:
    return {"passed": bool(passed), **detail}


def health_checks(serving_target: str, health_target: str) -> dict:
    out = {}
    for name, target in (("health_serving_port", serving_target), ("health_health_port", health_target)):
        with grpc.insecure_channel(target) as channel:
            status = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=SERVICE), timeout=5.0).status
        status_name = health_pb2.HealthCheckResponse.ServingStatus.Name(status)
        out[name] = check(status_name == "SERVING", target=target, status=status_name)
    return out


def list_objects_check(client, catalog) -> dict:
    served = sorted((o.object_id for o in client.list_objects()), key=int)
    return check(served == catalog.ids(), object_ids=served, expected=catalog.ids())


def demo_scene(catalog, seed: int):
    """The scene `gmflow demo --seed SEED` makes: one demo object, a perturbed initial pose."""
    from service.rendering import Renderer  # noqa: PLC0415  (GL set-up: the probe alone renders)
    from service.scenes import HEIGHT, WIDTH, make_scene  # noqa: PLC0415

    with Renderer(WIDTH, HEIGHT) as renderer:
        return make_scene(catalog, renderer, np.random.default_rng(seed))


def png_bytes(image_rgb: np.ndarray) -> bytes:
    import cv2  # noqa: PLC0415  (heavy, and the probe's alone)

    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def refine_check(client, catalog, seed: int) -> dict:
    scene = demo_scene(catalog, seed)
    object_id, gt, init = scene.object_ids[0], scene.poses_gt[0], scene.poses_init[0]
    obj = catalog.get(object_id)
    result = client.refine_pose(png_bytes(scene.image), scene.K, object_id, init, timeout_s=CALL_TIMEOUT_S)
    before = add_or_adds(init, gt, obj.points, obj.info.symmetric) / obj.info.diameter
    after = add_or_adds(result.pose, gt, obj.points, obj.info.symmetric) / obj.info.diameter
    return check(after < CORRECT_ADD_FRACTION and after < before, seed=seed, object_id=object_id,
                 add_before_d=round(float(before), 4), add_after_d=round(float(after), 4),
                 server_ms=round(result.timings["total_ms"], 1))


def metrics_check(url: str, refine_calls: int) -> dict:
    with urllib.request.urlopen(url, timeout=10) as resp:
        text = resp.read().decode()
    samples = [s for family in text_string_to_metric_families(text) for s in family.samples]
    handled = sum(s.value for s in samples if s.name == "grpc_server_handled_total"
                  and s.labels.get("grpc_method") == "RefinePose" and s.labels.get("grpc_code") == "OK")
    gmflow_names = sorted({s.name for s in samples if s.name.startswith("gmflow_")})
    return check(handled >= refine_calls and bool(gmflow_names), url=url, refine_pose_ok_counted=handled,
                 gmflow_metrics=len(gmflow_names))


def probe(args: argparse.Namespace) -> int:
    catalog = ObjectCatalog(args.objects)
    checks = health_checks(args.target, args.health_target)
    with PoseRefinerClient(args.target, timeout_s=CALL_TIMEOUT_S) as client:
        checks["list_objects"] = list_objects_check(client, catalog)
        for seed in SCENE_SEEDS:
            checks[f"refine_pose_seed_{seed}"] = refine_check(client, catalog, seed)
    checks["metrics"] = metrics_check(args.metrics_url, len(SCENE_SEEDS))
    args.output.write_text(json.dumps(checks, indent=1) + "\n")
    print(json.dumps(checks, indent=1))
    return 0 if all(c["passed"] for c in checks.values()) else 1


# ----------------------------------------------------------------------------- report


def read_facts(path: Path) -> dict[str, str]:
    """``key=value`` lines (image.sh's findings)."""
    facts = {}
    for line in path.read_text().splitlines():
        key, sep, value = line.partition("=")
        if sep:
            facts[key] = value
    return facts


def layer_sizes(layers_json: Path) -> dict[str, int]:
    """Uncompressed size of each layer by its diff digest, from containers/storage's records."""
    if not layers_json.is_file():
        return {}
    return {layer["diff-digest"]: layer.get("diff-size", 0) for layer in json.loads(layers_json.read_text())
            if "diff-digest" in layer}


def pushed_layer_sizes(manifest: Path) -> list[int]:
    """Compressed (gzip) layer sizes of the image as a registry would receive it, in order."""
    if not manifest.is_file():
        return []
    return [layer["size"] for layer in json.loads(manifest.read_text())["layers"]]


def layer_steps(dockerfile_text: str, layer_count: int) -> list[str]:
    """What made each layer: the base image's layers, then the final stage's COPY, ADD and RUN
    instructions in order (the only instructions that add a filesystem layer)."""
    lines, pending = [], ""
    for raw in dockerfile_text.splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        lines.append(" ".join((pending + line).split()))
        pending = ""
    final_stage = lines[max(i for i, line in enumerate(lines) if line.upper().startswith("FROM ")):]
    steps = [short_step(line) for line in final_stage if line.split()[0].upper() in ("COPY", "ADD", "RUN")]
    base_layers = max(layer_count - len(steps), 0)
    return [f"base image (layer {i + 1} of {base_layers})" if base_layers > 1 else "base image"
            for i in range(base_layers)] + steps[-layer_count:]


def short_step(instruction: str) -> str:
    return instruction if len(instruction) <= 100 else instruction[:97] + "..."


def image_layers(inspect: dict, steps: list[str], sizes: dict[str, int], compressed: list[int]) -> list[dict]:
    """One entry per filesystem layer: the step that made it and its sizes."""
    digests = inspect["Docker"]["rootfs"]["diff_ids"]
    return [{"step": steps[i] if i < len(steps) else "", "bytes": sizes.get(digest, 0),
             "compressed_bytes": compressed[i] if i < len(compressed) else 0} for i, digest in enumerate(digests)]


LIFECYCLE_WORDS = ("ready", "listening", "draining", "stopped")


def lifecycle_log(log_text: str) -> list[str]:
    """The server's start and shutdown messages from its (JSON) log."""
    messages = []
    for line in log_text.splitlines():
        try:
            message = str(json.loads(line).get("msg", line))
        except (ValueError, AttributeError):
            message = line
        if any(word in message for word in LIFECYCLE_WORDS):
            messages.append(message)
    return messages


def contents_checks(facts: dict[str, str], config: dict, grace_s: float) -> dict:
    uid = config.get("User", "").split(":")[0]
    exit_after = float(facts.get("sigterm_exit_after_s", "nan"))
    return {
        "healthcheck": check("healthcheck_passed_after_s" in facts, command=facts.get("healthcheck_command", ""),
                             passed_after_s=float(facts.get("healthcheck_passed_after_s", "nan"))),
        "non_root": check(uid.isdigit() and int(uid) != 0 and facts.get("serve_uid") == uid,
                          image_user=config.get("User", ""), serve_process_uid=facts.get("serve_uid", "")),
        "no_compiler": check(facts.get("compilers", "") == "", found=facts.get("compilers", "")),
        "no_torch": check(facts.get("torch_files", "") == "" and facts.get("torch_importable") == "None",
                          files=facts.get("torch_files", ""), find_spec=facts.get("torch_importable", "")),
        "sigterm_drains": check(facts.get("sigterm_exit_code") == "0" and exit_after < grace_s + GRACE_SLACK_S,
                                exit_code=facts.get("sigterm_exit_code", ""), exit_after_s=exit_after,
                                grace_s=grace_s),
        # the one folder the server writes, as the image's user: a template file per demo object
        "template_cache": check(facts.get("template_files", "0") == facts.get("demo_objects", "") != "0",
                                files=facts.get("template_files", ""), demo_objects=facts.get("demo_objects", "")),
    }


def human_bytes(n: int) -> str:
    return f"{n / 1e6:.0f} MB" if n < 1e9 else f"{n / 1e9:.2f} GB"


def gather(work: Path, image: str, base: str, storage: Path, dockerfile: Path) -> dict:
    inspect = json.loads((work / "inspect.json").read_text())
    config = inspect["Docker"]["config"]
    facts = read_facts(work / "facts.env")
    sizes = layer_sizes(storage / "vfs-layers" / "layers.json")
    steps = layer_steps(dockerfile.read_text(), len(inspect["Docker"]["rootfs"]["diff_ids"]))
    layers = image_layers(inspect, steps, sizes, pushed_layer_sizes(work / "pushed" / "manifest.json"))
    serve_log = work / "serve.log"
    grace = float(next((e.split("=", 1)[1] for e in config.get("Env", []) if e.startswith("GMFLOW_GRACE_S=")),
                       ServerConfig().grace_s))
    checks = contents_checks(facts, config, grace)
    checks.update(json.loads((work / "probe.json").read_text()) if (work / "probe.json").is_file() else
                  {"host_probe": check(False, detail="probe.json missing")})
    return {
        "image": image, "base": base, "image_id": inspect.get("FromImageID", "")[:12],
        "size_bytes": sum(layer["bytes"] for layer in layers),
        "compressed_bytes": sum(layer["compressed_bytes"] for layer in layers),
        "base_bytes": layers[0]["bytes"] if layers else 0,
        "layers": layers, "user": config.get("User", ""), "entrypoint": config.get("Entrypoint", []),
        "exposed_ports": sorted(config.get("ExposedPorts", {})), "healthcheck": config.get("Healthcheck", {}),
        "checks": checks, "server_log": lifecycle_log(serve_log.read_text()) if serve_log.is_file() else [],
    }


def markdown(run: dict, result: dict) -> str:
    lines = run_record.header_markdown("Container image: built and run", run)
    lines += [
        f"Image `{result['image']}` built by buildah from the unchanged Dockerfile on `{result['base']}` "
        "(a stand-in for `python:3.11-slim-bookworm` made from Debian's packages: no registry is reachable "
        "here), run with its own entrypoint and user, checked from inside and from the host.", "",
        f"**Size:** {human_bytes(result['size_bytes'])} uncompressed, {human_bytes(result['compressed_bytes'])} "
        f"compressed (gzip layers, as pushed); the stand-in base is {human_bytes(result['base_bytes'])} of it.", "",
        "| layer | step | size | compressed |", "| ---: | --- | ---: | ---: |",
    ]
    for i, layer in enumerate(result["layers"], 1):
        lines.append(f"| {i} | `{layer['step'].replace('|', '/')}` | {human_bytes(layer['bytes'])} | "
                     f"{human_bytes(layer['compressed_bytes'])} |")
    lines += ["", "| check | result | detail |", "| --- | --- | --- |"]
    for name, c in result["checks"].items():
        detail = ", ".join(f"{k} {v}" for k, v in c.items() if k != "passed")
        lines.append(f"| {name} | {'pass' if c['passed'] else '**FAIL**'} | {detail.replace('|', '/')} |")
    if result["server_log"]:
        lines += ["", "The server's log, start to SIGTERM:", "", "```", *result["server_log"], "```"]
    return "\n".join(lines) + "\n"


def report(args: argparse.Namespace) -> int:
    result = gather(args.work, args.image, args.base, args.storage, args.dockerfile)
    run = run_record.record(args.command)
    run_record.write_result(args.output, markdown(run, result), {"run": run, **result})
    failed = [name for name, c in result["checks"].items() if not c["passed"]]
    print(f"report: {args.output} ({len(result['checks'])} checks, {len(failed)} failed{': ' if failed else ''}"
          f"{', '.join(failed)})")
    return 1 if failed else 0


# ----------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    defaults = ServerConfig()
    parser = argparse.ArgumentParser(prog="python -m scripts.image_check", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="verb", required=True)
    p = sub.add_parser("probe", help="check the running container from the host")
    p.add_argument("--target", default=f"127.0.0.1:{defaults.port}")
    p.add_argument("--health-target", default=f"127.0.0.1:{defaults.health_port}")
    p.add_argument("--metrics-url", default=f"http://127.0.0.1:{defaults.metrics_port}/metrics")
    p.add_argument("--objects", type=Path, default=DEMO_OBJECTS, help="the objects the image serves (its demo ones)")
    p.add_argument("--output", type=Path, required=True)
    r = sub.add_parser("report", help="write the test's report")
    r.add_argument("--work", type=Path, required=True, help="what image.sh gathered")
    r.add_argument("--image", required=True)
    r.add_argument("--base", required=True)
    r.add_argument("--storage", type=Path, required=True, help="buildah's storage root (layer sizes)")
    r.add_argument("--dockerfile", type=Path, default=run_record.REPO_ROOT / "Dockerfile",
                   help="what the image was built from (names its layers)")
    r.add_argument("--command", default="make image-test", help="the command to record in the report")
    r.add_argument("--output", type=Path, required=True, help="the markdown report (JSON beside it)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return probe(args) if args.verb == "probe" else report(args)


if __name__ == "__main__":
    sys.exit(main())
