"""Pipeline benchmark: ONNX Runtime (the service's runtime) against PyTorch eager, stage by
stage, batch 1, on this machine.

    python -m model_export.bench [--model models/gmflow-small] [--checkpoint FILE] [--threads 2] [--json out.json]
    gmflow bench pipeline ...            (the same)

Rows (median and p90 over ``--repeats`` runs, milliseconds):

* ``decode``, ``crop``, ``render`` — the same numpy / OpenCV / OpenGL code feeds both runtimes,
  so it is measured once and shown in both columns;
* ``encode`` — ``encoder.onnx`` vs ``GMFlowEncoder``;
* ``step`` — one ``step.onnx`` vs one ``GMFlowStep``;
* ``projection`` — pose update + dense pose-to-flow + masked 8x8 downsample: numpy
  (``service.geometry``, what the service runs) vs torch (``model_export.torch_geometry``);
* ``end-to-end N`` — decode, crop, render, encode, N steps and the projections between them:
  ``service.pipeline.RefinementPipeline.refine`` (which also computes the score) vs the
  eager ``GMFlow`` forward with the same decode / crop / render.

The two runtimes alternate run by run, so background load hits both alike.

Compute: FLOPs of one encoder and one step are counted with
``torch.utils.flop_counter.FlopCounterMode`` on the PyTorch modules (convolutions and matrix
products, 2 FLOPs per multiply-add; element-wise ops, pooling and grid_sample are not
counted), divided by each runtime's median time, and set against a measured matmul peak:
the best of ten products of two 2048x2048 float32 matrices on the same thread count
(``torch.mm``; also numpy's OpenBLAS when the thread count is every core), the higher wins.
``--profile`` adds onnxruntime's per-operator profile of both graphs.

Threading: the service's onnxruntime sessions never spin-wait between runs, so PyTorch's
OpenMP threads get the same policy (``OMP_WAIT_POLICY=PASSIVE`` unless set by the caller,
applied before torch is imported).  With spinning threads on a machine that has other work
(here: training in the background) eager PyTorch measured 5-50x slower and erratic.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from service import geometry as geo
from service.bench_ratio import cpu_name
from service.readout import READOUTS

MAX_IMAGE_PIXELS = 4096 * 4096


# ----------------------------------------------------------------------------- timing


def summarize(seconds: list[float]) -> dict[str, float]:
    ms = 1e3 * np.asarray(seconds)
    return {"median_ms": round(float(np.median(ms)), 3), "p90_ms": round(float(np.percentile(ms, 90)), 3),
            "runs": len(seconds)}


def time_alternating(fns: dict[str, Callable[[], object]], repeats: int, warmup: int) -> dict[str, list[float]]:
    """Run every function ``warmup`` times, then ``repeats`` rounds of one call each, in
    turn, so that a burst of background load hits each runtime alike.  Seconds per call."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
    return out


def import_torch():
    """torch, imported after choosing the OpenMP wait policy (see the module docstring)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch  # noqa: PLC0415

    return torch


def matmul_peak_gflops(threads: int, n: int = 2048, repeats: int = 10) -> dict[str, float]:
    """Best GFLOP/s of an n x n float32 matrix product (2 n^3 FLOPs) with torch (MKL, on
    ``threads`` threads) and, when ``threads`` is every core, numpy (OpenBLAS, whose thread
    count cannot be set after import without threadpoolctl and defaults to every core)."""
    torch = import_torch()
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    out = {"torch": _best_gflops(lambda: torch.mm(a, b), 2.0 * n**3, repeats)}
    if threads >= (os.cpu_count() or 1):
        x, y = a.numpy(), b.numpy()
        out["numpy"] = _best_gflops(lambda: x @ y, 2.0 * n**3, repeats)
    return out


def _best_gflops(fn: Callable[[], object], flops: float, repeats: int) -> float:
    fn()
    return flops / min(_timed(fn) for _ in range(repeats)) / 1e9


def _timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def count_flops(fn: Callable[[], object]) -> int:
    from torch.utils.flop_counter import FlopCounterMode  # noqa: PLC0415

    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


# ----------------------------------------------------------------------------- the two runtimes


@dataclass
class Case:
    """One generated scene, PNG-encoded (and as a JPEG, for its decode row), and the prepared
    crop of its object (batch 1)."""

    png: bytes
    jpeg: bytes
    K: np.ndarray
    target: object  # service.pipeline.RefineTarget
    prepared: object  # service.pipeline.PreparedObject


def make_case(pipeline, catalog, seed: int) -> Case:
    import cv2  # noqa: PLC0415

    from service.pipeline import RefineTarget, StageTimes  # noqa: PLC0415
    from service.rendering import Renderer  # noqa: PLC0415
    from service.scenes import HEIGHT, WIDTH, make_scene  # noqa: PLC0415

    with Renderer(WIDTH, HEIGHT) as renderer:
        scene = make_scene(catalog, renderer, np.random.default_rng(seed))
    ok, buf = cv2.imencode(".png", cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    ok_jpeg, jpeg = cv2.imencode(".jpg", cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not (ok and ok_jpeg):
        raise RuntimeError("OpenCV could not encode the benchmark scene")
    target = RefineTarget(scene.object_ids[0], scene.poses_init[0])
    prepared = pipeline.prepare(scene.image, scene.K, target, StageTimes())
    return Case(buf.tobytes(), jpeg.tobytes(), scene.K, target, prepared)


class TorchRefiner:
    """The eager PyTorch path: the same decode / crop / render as the service, then the
    ``GMFlow`` forward (encoder, steps, torch pose-to-flow between them)."""

    def __init__(self, checkpoint: Path, pipeline) -> None:
        import_torch()
        from model_export.train import model_from_checkpoint  # noqa: PLC0415

        self.model, self.checkpoint = model_from_checkpoint(checkpoint)
        self.pipeline = pipeline

    @staticmethod
    def nchw(image: np.ndarray):
        """(S, S, 3) uint8 -> (1, 3, S, S) float32 tensor."""
        torch = import_torch()
        return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()

    def refine(self, png: bytes, K: np.ndarray, target, iterations: int) -> np.ndarray:
        """Refined 4x4 pose of ``target`` in the PNG ``png`` with intrinsics ``K``."""
        torch = import_torch()
        with torch.inference_mode():
            return self._refine(torch, png, K, target, iterations)

    def _refine(self, torch, png: bytes, K: np.ndarray, target, iterations: int) -> np.ndarray:
        from service.images import decode_encoded  # noqa: PLC0415
        from service.rendering import FIXED_LIGHTING, SceneItem  # noqa: PLC0415

        p = self.pipeline
        image = decode_encoded(png, MAX_IMAGE_PIXELS)
        obj = p.catalog.get(target.object_id)
        crop = geo.compute_crop(K, target.initial_pose, obj.points, p.size, scale=p.model.spec.crop_scale)
        target_crop = geo.warp_to_crop(image, crop)
        rendered = p.renderers.get().render([SceneItem(target.object_id, obj.mesh, target.initial_pose)], crop.K_crop,
                                            p.size, p.size, lighting=FIXED_LIGHTING)
        out = self.model(self.nchw(target_crop), self.nchw(rendered.rgb), torch.from_numpy(rendered.depth)[None],
                         torch.from_numpy(crop.K_crop).float()[None], torch.from_numpy(target.initial_pose).float()[None],
                         iterations)
        return out.poses[-1][0].double().numpy()


def stage_functions(pipeline, torch_side: TorchRefiner, case: Case) -> dict[str, dict[str, Callable[[], object]]]:
    """Per stage, the callables to time: {"shared"} or {"onnxruntime", "pytorch"}."""
    from service.images import decode_encoded  # noqa: PLC0415
    from service.rendering import FIXED_LIGHTING, SceneItem  # noqa: PLC0415
    from model_export import torch_geometry as tg  # noqa: PLC0415

    torch = import_torch()
    p, prep, model = pipeline, case.prepared, pipeline.model
    obj = p.catalog.get(case.target.object_id)
    pose0 = case.target.initial_pose
    image = decode_encoded(case.png, MAX_IMAGE_PIXELS)

    def crop():
        c = geo.compute_crop(case.K, pose0, obj.points, p.size, scale=model.spec.crop_scale)
        return geo.warp_to_crop(image, c)

    def render():
        return p.renderers.get().render([SceneItem(case.target.object_id, obj.mesh, pose0)], prep.K_crop, p.size, p.size,
                                        lighting=FIXED_LIGHTING)

    nchw = lambda a: np.ascontiguousarray(a.transpose(2, 0, 1)[None], dtype=np.float32)
    enc_in = (nchw(prep.target_crop), nchw(prep.render_rgb), prep.render_geometry[None].astype(np.float32))
    state = model.encode(*enc_in)
    h = p.size // model.spec.flow_stride
    flow0 = np.zeros((1, 2, h, h), dtype=np.float32)
    step_out = model.run_step(state, flow0)

    net = torch_side.model
    t_in = tuple(torch.from_numpy(a) for a in enc_in)
    with torch.inference_mode():
        t_state = net.encoder(*t_in)
    t_pyramid = [t_state[f"corr{level}"] for level in range(net.cfg.corr_levels)]
    t_flow0 = torch.from_numpy(flow0)
    t_gmc = (t_state.get("gmc_c"), t_state.get("gmc_g"))

    def torch_encode():
        with torch.inference_mode():
            return net.encoder(*t_in)

    def torch_step():
        with torch.inference_mode():
            return net.step(t_pyramid, t_state["hidden"], t_state["context"], t_state["geometry"], t_flow0, *t_gmc)

    def numpy_projection():
        pose = geo.apply_pose_update(pose0, step_out["rot6d"][0], step_out["trans_update"][0], prep.K_crop)
        return prep.projector.coarse_flow(pose)

    t_K = torch.from_numpy(prep.K_crop).float()[None]
    t_pose0 = torch.from_numpy(pose0).float()[None]
    t_mask = torch.from_numpy(prep.mask)[None]
    t_points = torch.from_numpy(prep.points_obj).float()[None]
    t_rot6d, t_trans = torch.from_numpy(step_out["rot6d"]), torch.from_numpy(step_out["trans_update"])

    def torch_projection():
        with torch.inference_mode():
            pose = tg.apply_pose_update(t_pose0, t_rot6d, t_trans, t_K)
            return tg.downsample_flow(tg.pose_to_flow(t_points, t_mask, t_K, pose), t_mask)

    return {
        "decode": {"shared": lambda: decode_encoded(case.png, MAX_IMAGE_PIXELS)},
        "decode_jpeg": {"shared": lambda: decode_encoded(case.jpeg, MAX_IMAGE_PIXELS)},
        "crop": {"shared": crop},
        "render": {"shared": render},
        "encode": {"onnxruntime": lambda: model.encode(*enc_in), "pytorch": torch_encode},
        "step": {"onnxruntime": lambda: model.run_step(state, flow0), "pytorch": torch_step},
        "projection": {"onnxruntime": numpy_projection, "pytorch": torch_projection},
    }


def end_to_end_functions(pipeline, torch_side: TorchRefiner | None, case: Case, iterations: int,
                         passes: int = 1, polish_iterations: int = 0) -> dict[str, Callable[[], object]]:
    """The service path (decode -> pipeline.refine) and, given ``torch_side``, its eager twin."""
    from service.images import decode_encoded  # noqa: PLC0415
    from service.pipeline import RefineOptions  # noqa: PLC0415

    options = RefineOptions(iterations, passes=passes, polish_iterations=polish_iterations)

    def onnx():
        image = decode_encoded(case.png, MAX_IMAGE_PIXELS)
        return pipeline.refine(image, case.K, [case.target], options)

    fns = {"onnxruntime": onnx}
    if torch_side is not None:
        fns["pytorch"] = lambda: torch_side.refine(case.png, case.K, case.target, iterations)
    return fns


# ----------------------------------------------------------------------------- ORT profile


def ort_profile(model_dir: Path, threads: int, feeds: dict[str, dict[str, np.ndarray]], runs: int = 20,
                top: int = 8) -> dict[str, list[dict]]:
    """onnxruntime's own per-node profile of each graph: the op types that take the most
    kernel time, with their share."""
    import onnxruntime as ort  # noqa: PLC0415

    manifest = json.loads((model_dir / "manifest.json").read_text())
    out = {}
    with tempfile.TemporaryDirectory(prefix="ort-profile-") as tmp:
        for graph in ("encoder", "step"):
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            opts.enable_profiling = True
            opts.profile_file_prefix = str(Path(tmp) / graph)
            session = ort.InferenceSession(str(model_dir / manifest[graph]["file"]), opts,
                                           providers=["CPUExecutionProvider"])
            for _ in range(runs):
                session.run(None, feeds[graph])
            events = json.loads(Path(session.end_profiling()).read_text())
            by_op: dict[str, float] = {}
            for e in events:
                if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
                    op = e.get("args", {}).get("op_name", "?")
                    by_op[op] = by_op.get(op, 0.0) + e["dur"]
            total = sum(by_op.values()) or 1.0
            out[graph] = [{"op": op, "ms_per_run": round(us / runs / 1e3, 3), "share_pct": round(100 * us / total, 1)}
                          for op, us in sorted(by_op.items(), key=lambda kv: -kv[1])[:top]]
    return out


# ----------------------------------------------------------------------------- report


ROW_LABELS = {"decode": "decode PNG (shared)", "decode_jpeg": "decode JPEG q95 (shared)", "crop": "crop (shared)",
              "render": "render (shared)", "encode": "encode", "step": "step (one)", "projection": "projection"}


def format_report(result: dict) -> str:
    lines = [f"Pipeline benchmark: {result['model']} ({result['input_size']}x{result['input_size']} crop), batch 1, "
             f"{result['threads']} threads, {result['cpu']} ({result['cpu_count']} CPUs), {result['repeats']} runs per row, "
             f"pose readout {result.get('pose_readout', 'head')}",
             "",
             f"  {'stage':36s} {'onnxruntime ms':>20s} {'pytorch eager ms':>20s} {'eager / ORT':>12s}",
             f"  {'':36s} {'median':>10s}{'p90':>10s} {'median':>10s}{'p90':>10s}"]
    for key, row in result["stages"].items():
        ort_row, pt_row = row.get("onnxruntime", row.get("shared")), row.get("pytorch", row.get("shared"))
        ratio = f"{pt_row['median_ms'] / ort_row['median_ms']:11.2f}x" if pt_row and "shared" not in row else f"{'-':>12s}"
        label = ROW_LABELS.get(key, key.replace("end_to_end_N", "end-to-end N=").replace("_passes", ", passes ")
                                           .replace("_polish", ", polish "))
        eager = f"{pt_row['median_ms']:10.2f}{pt_row['p90_ms']:10.2f}" if pt_row else f"{'-':>10s}{'-':>10s}"
        lines.append(f"  {label:36s} {ort_row['median_ms']:10.2f}{ort_row['p90_ms']:10.2f} {eager} {ratio}")
    if result.get("readouts"):
        first = next(iter(result["readouts"].values()))["median_ms"]
        lines += ["", f"End-to-end N={result['readout_iterations']} by pose readout (onnxruntime, calls alternated):",
                  f"  {'readout':36s} {'median':>10s}{'p90':>10s} {'/ first':>9s}"]
        for name, row in result["readouts"].items():
            lines.append(f"  {name:36s} {row['median_ms']:10.2f}{row['p90_ms']:10.2f} {row['median_ms'] / first:8.2f}x")
    peak = result["matmul_peak_gflops"]
    lines += ["", f"Compute ({result['flops_method']}):",
              f"  {'graph':10s} {'GFLOP':>8s} {'ORT GFLOP/s':>12s} {'% peak':>7s} {'eager GFLOP/s':>14s} {'% peak':>7s}"]
    for graph, c in result["compute"].items():
        lines.append(f"  {graph:10s} {c['gflop']:8.3f} {c['onnxruntime_gflops']:12.2f} "
                     f"{100 * c['onnxruntime_gflops'] / peak:6.1f}% "
                     f"{c['pytorch_gflops']:14.2f} {100 * c['pytorch_gflops'] / peak:6.1f}%")
    lines.append(f"  matmul peak: {peak:.2f} GFLOP/s ({result['matmul_method']})")
    for graph, ops in result.get("ort_profile", {}).items():
        lines += ["", f"onnxruntime profile of {graph}.onnx (kernel time by op type):"]
        lines += [f"  {o['op']:24s} {o['ms_per_run']:8.3f} ms  {o['share_pct']:5.1f} %" for o in ops]
    for warning in result.get("warnings", []):
        lines += ["", f"warning: {warning}"]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- main


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The benchmark's flags (also ``gmflow bench pipeline``'s: this module imports torch
    only when it runs)."""
    from service.config import ServerConfig  # noqa: PLC0415

    defaults = ServerConfig()
    p.add_argument("--model", type=Path, default=Path(defaults.model), help="exported model folder")
    p.add_argument("--checkpoint", type=Path, default=None, help="PyTorch checkpoint (default: <model>/checkpoint.pt)")
    p.add_argument("--objects", type=Path, default=Path(defaults.objects), help="objects folder for the scene")
    p.add_argument("--threads", type=int, default=2, help="intra-op threads of both runtimes and of the matmul peak")
    p.add_argument("--iterations", type=int, nargs="+", default=[4, 8], help="N of the end-to-end rows")
    p.add_argument("--passes", type=int, nargs="*", default=[2, 3],
                   help="render-and-refine passes of the extra end-to-end rows (service path only, "
                        "N = the first --iterations)")
    p.add_argument("--polish", type=int, nargs="*", default=[2],
                   help="classical polish iterations of the extra end-to-end rows: after one pass and after the "
                        "most --passes (service path only)")
    p.add_argument("--pose-readout", default="", choices=("",) + READOUTS, metavar="READOUT",
                   help="readout of the service path's rows (default: the model manifest's; the eager twin always "
                        "reports the pose head's pose)")
    p.add_argument("--readouts", nargs="*", default=[], choices=READOUTS, metavar="READOUT",
                   help="also time the service path end to end at the first --iterations with each of these "
                        "readouts, calls alternated between them")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--profile", action="store_true", help="add onnxruntime's per-operator profile")
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON here")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m model_export.bench",
                                description="ONNX Runtime vs PyTorch eager, per pipeline stage, batch 1")
    add_arguments(p)
    return run(p.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    from service.catalog import ObjectCatalog  # noqa: PLC0415
    from service.model import OnnxRefinerModel  # noqa: PLC0415
    from service.pipeline import RefinementPipeline  # noqa: PLC0415
    from service.rendering import RendererPool  # noqa: PLC0415

    checkpoint = args.checkpoint or args.model / "checkpoint.pt"
    if not checkpoint.is_file():
        print(f"no PyTorch checkpoint at {checkpoint} (pass --checkpoint)")
        return 2
    torch = import_torch()
    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already fixed by earlier torch work in this process

    model = OnnxRefinerModel(args.model, intra_op_threads=args.threads)
    catalog = ObjectCatalog(args.objects)
    renderers = RendererPool(model.spec.input_size, model.spec.input_size)
    pipeline = RefinementPipeline(model, catalog, renderers, pose_readout=args.pose_readout or None)
    torch_side = TorchRefiner(checkpoint, pipeline)
    warnings = []
    from model_export.network import GMFlowConfig  # noqa: PLC0415

    checkpoint_config = GMFlowConfig.from_dict(torch_side.checkpoint["model_config"])
    if checkpoint_config != GMFlowConfig.from_dict(model.manifest["model_config"]):
        print(f"the checkpoint's model config differs from {args.model}/manifest.json: not the same network")
        return 2
    if hashlib.sha256(checkpoint.read_bytes()).hexdigest() != model.manifest.get("source_checkpoint", {}).get("sha256"):
        warnings.append(f"{checkpoint} is not the checkpoint {args.model} was exported from (same architecture, "
                        "other weights: timings compare, outputs would not)")

    case = make_case(pipeline, catalog, args.seed)
    stages = {}
    for name, fns in stage_functions(pipeline, torch_side, case).items():
        samples = time_alternating(fns, args.repeats, args.warmup)
        stages[name] = {runtime: summarize(s) for runtime, s in samples.items()}
    for n in args.iterations:
        samples = time_alternating(end_to_end_functions(pipeline, torch_side, case, n), args.repeats, args.warmup)
        stages[f"end_to_end_N{n}"] = {runtime: summarize(s) for runtime, s in samples.items()}
    for p in (p for p in args.passes if p > 1):  # the service's multi-pass mode; PyTorch has no renderer loop
        samples = time_alternating(end_to_end_functions(pipeline, None, case, args.iterations[0], p),
                                   args.repeats, args.warmup)
        stages[f"end_to_end_N{args.iterations[0]}_passes{p}"] = {runtime: summarize(s) for runtime, s in samples.items()}
    for k in (k for k in args.polish if k > 0):
        for p in sorted({1, max(args.passes, default=1)}):
            samples = time_alternating(end_to_end_functions(pipeline, None, case, args.iterations[0], p, k),
                                       args.repeats, args.warmup)
            key = f"end_to_end_N{args.iterations[0]}" + (f"_passes{p}" if p > 1 else "") + f"_polish{k}"
            stages[key] = {runtime: summarize(s) for runtime, s in samples.items()}

    readouts = {}
    if args.readouts:
        by_readout = {name: end_to_end_functions(RefinementPipeline(model, catalog, renderers, pose_readout=name), None,
                                                 case, args.iterations[0])["onnxruntime"] for name in args.readouts}
        readouts = {name: summarize(s) for name, s in time_alternating(by_readout, args.repeats, args.warmup).items()}
    if pipeline.pose_readout != "head":
        warnings.append(f"the service path reads out {pipeline.pose_readout}; the eager twin reports the pose head's "
                        "pose (no fit, no alignment), so eager / ORT understates what ORT gains on the same work")

    fns = stage_functions(pipeline, torch_side, case)
    compute = {}
    for graph in ("encode", "step"):
        flops = count_flops(fns[graph]["pytorch"])
        compute["encoder" if graph == "encode" else "step"] = {
            "gflop": round(flops / 1e9, 4),
            "onnxruntime_gflops": round(flops / 1e6 / stages[graph]["onnxruntime"]["median_ms"], 2),
            "pytorch_gflops": round(flops / 1e6 / stages[graph]["pytorch"]["median_ms"], 2),
        }
    matmul = matmul_peak_gflops(args.threads)
    peak = max(matmul.values())
    result = {
        "model": model.spec.name, "model_dir": str(args.model), "checkpoint": str(checkpoint),
        "input_size": model.spec.input_size, "batch": 1, "threads": args.threads, "repeats": args.repeats,
        "cpu": cpu_name(), "cpu_count": os.cpu_count(), "object_id": case.target.object_id,
        "pose_readout": pipeline.pose_readout, "stages": stages, "readouts": readouts,
        "readout_iterations": args.iterations[0], "compute": compute, "matmul_peak_gflops": round(peak, 2),
        "flops_method": "torch.utils.flop_counter.FlopCounterMode on the PyTorch modules: convolutions and matrix "
                        "products, 2 FLOPs per multiply-add; element-wise, pooling and grid_sample not counted",
        "matmul_gflops": {k: round(v, 2) for k, v in matmul.items()},
        "matmul_method": f"best of 10 products of 2048x2048 float32 matrices on {args.threads} threads "
                         f"({', '.join(f'{k} {v:.1f}' for k, v in matmul.items())} GFLOP/s; the peak is the higher)",
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "warnings": warnings,
    }
    if args.profile:
        nchw = lambda a: np.ascontiguousarray(a.transpose(2, 0, 1)[None], dtype=np.float32)
        prep = case.prepared
        enc_feeds = {"target": nchw(prep.target_crop), "render": nchw(prep.render_rgb),
                     "render_geometry": prep.render_geometry[None].astype(np.float32)}
        state = model.encode(*enc_feeds.values())
        h = model.spec.input_size // model.spec.flow_stride
        flow = np.zeros((1, 2, h, h), dtype=np.float32)
        step_feeds = {name: (flow if name == "flow" else state[name]) for name in model.spec.step_inputs}
        result["ort_profile"] = ort_profile(args.model, args.threads, {"encoder": enc_feeds, "step": step_feeds})
    renderers.close()
    print(format_report(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
