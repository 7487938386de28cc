"""Export a checkpoint to ONNX, one graph per stage of the serving loop.

    python -m model_export.export --checkpoint models/gmflow-small/checkpoint.pt --out models/gmflow-small

Writes ``encoder.onnx`` (once per request), ``step.onnx`` (one refinement iteration) and
``manifest.json`` (names, shapes, dtypes, dynamic axes, normalisation, opset, model config,
default iterations, source checkpoint, git revision, sha256 of every file, and the figures of
a quick onnxruntime benchmark on the exporting machine) and the GFLOP of one encoder and one
step run at batch 1, which ``gmflow bench ratio`` divides by the machine's matmul peak.  The
pose-to-flow projection between steps is *not* in the graphs: the service runs it in numpy
(``service.geometry``).

    python -m model_export.export --count-gflop models/gmflow-small

records the GFLOP in a model folder exported before they were counted (from its checkpoint.pt),
leaving the graphs as they are.

    python -m model_export.export --regraph models/gmflow-small

exports a model folder's graphs again from its own checkpoint.pt, after a change to how the
network is written rather than to its weights (a faster formulation of an op), keeping what the
folder's manifest holds beyond an export (its readout, default iterations and score calibration)
and recording the graphs it replaced under ``regraphed_from``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from model_export.network import GMFlow, GMFlowConfig
from model_export.train import model_from_checkpoint
from service.readout import READOUTS, check_readout

OPSET = 17
MANIFEST_VERSION = 1


class EncoderGraph(torch.nn.Module):
    def __init__(self, model: GMFlow) -> None:
        super().__init__()
        self.encoder = model.encoder
        self.names = encoder_output_names(model.cfg)

    def forward(self, target, render, render_geometry):
        out = self.encoder(target, render, render_geometry)
        return tuple(out[name] for name in self.names)


class StepGraph(torch.nn.Module):
    def __init__(self, model: GMFlow) -> None:
        super().__init__()
        self.step = model.step
        self.cfg = model.cfg

    def forward(self, *inputs):
        levels = self.cfg.corr_levels
        pyramid = list(inputs[:levels])
        hidden, context, geometry, flow = inputs[levels:levels + 4]
        gmc = inputs[levels + 4:] if self.cfg.use_gmc else (None, None)
        return self.step(pyramid, hidden, context, geometry, flow, *gmc)


def encoder_output_names(cfg: GMFlowConfig) -> list[str]:
    names = [f"corr{level}" for level in range(cfg.corr_levels)] + ["hidden", "context", "geometry"]
    return names + (["gmc_c", "gmc_g"] if cfg.use_gmc else [])


def step_input_names(cfg: GMFlowConfig) -> list[str]:
    names = [f"corr{level}" for level in range(cfg.corr_levels)] + ["hidden", "context", "geometry", "flow"]
    return names + (["gmc_c", "gmc_g"] if cfg.use_gmc else [])


STEP_OUTPUTS = ["hidden_out", "flow_inter", "rot6d", "trans_update"]


def example_inputs(cfg: GMFlowConfig, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    s = cfg.input_size
    target = torch.rand(batch, 3, s, s, generator=g) * 255
    render = torch.rand(batch, 3, s, s, generator=g) * 255
    geometry = torch.zeros(batch, 2, s, s)
    geometry[:, 0, s // 4: 3 * s // 4, s // 4: 3 * s // 4] = 1.0
    return target, render, geometry


GFLOP_METHOD = ("torch.utils.flop_counter.FlopCounterMode on the exported modules at batch 1: convolutions and "
                "matrix products (the correlation lookup's interpolation products among them), 2 FLOPs per "
                "multiply-add; element-wise ops and pooling not counted")


def count_gflop(model: GMFlow) -> dict:
    """GFLOP of one encoder run and one step at batch 1 (what the compute floor is made of)."""
    from torch.utils.flop_counter import FlopCounterMode  # noqa: PLC0415

    cfg = model.cfg
    enc_graph, step_graph = EncoderGraph(model).eval(), StepGraph(model).eval()
    enc_in = example_inputs(cfg, batch=1)
    counts = {}
    with torch.no_grad():
        with FlopCounterMode(display=False) as counter:
            enc_out = enc_graph(*enc_in)
        counts["encoder"] = counter.get_total_flops()
        by_name = dict(zip(encoder_output_names(cfg), enc_out))
        h = cfg.input_size // 8
        step_in = tuple(torch.zeros(1, 2, h, h) if n == "flow" else by_name[n] for n in step_input_names(cfg))
        with FlopCounterMode(display=False) as counter:
            step_graph(*step_in)
        counts["step"] = counter.get_total_flops()
    return {**{k: round(v / 1e9, 4) for k, v in counts.items()}, "batch": 1, "method": GFLOP_METHOD}


def record_gflop(model_dir: Path) -> dict:
    """Count a model folder's GFLOP from its checkpoint and write them into its manifest."""
    manifest_path = model_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    model, _ = model_from_checkpoint(model_dir / "checkpoint.pt")
    manifest["gflop"] = count_gflop(model)
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return manifest["gflop"]


GRAPHS = ("encoder.onnx", "step.onnx")


def regraph(model_dir: Path) -> dict:
    """Export ``model_dir``'s graphs again from its checkpoint.pt (same weights, the network's
    current code), keeping the manifest's readout, default iterations, name and score
    calibration; the replaced graphs' digests and export go to ``regraphed_from``."""
    manifest_path = model_dir / "manifest.json"
    old = json.loads(manifest_path.read_text())
    with tempfile.TemporaryDirectory(dir=model_dir, prefix=".regraph-") as tmp:
        new = export(model_dir / "checkpoint.pt", Path(tmp), int(old["default_iterations"]),
                     pose_readout=old.get("pose_readout", "head"))
        for name in GRAPHS:
            os.replace(Path(tmp) / name, model_dir / name)
    new["name"] = old["name"]
    for key in ("score_calibration", "score_calibrations"):
        if key in old:
            new[key] = old[key]
    new["sha256"] = {**old["sha256"], **new["sha256"]}  # files other than the graphs keep theirs
    new["regraphed_from"] = {"git_revision": old.get("git_revision"), "exported_at": old.get("exported_at"),
                             "sha256": {name: old["sha256"][name] for name in GRAPHS}}
    manifest_path.write_text(json.dumps(new, indent=1))
    return new


def write_matmul_probe(path: Path) -> None:
    """The one-node graph (float32 MatMul of two n x n inputs) with which the torch-free ``gmflow
    bench ratio`` measures onnxruntime's matmul peak; committed as ``service/assets/matmul.onnx``."""
    import onnx  # noqa: PLC0415
    from onnx import TensorProto, helper  # noqa: PLC0415

    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, ["n", "n"])
    b = helper.make_tensor_value_info("b", TensorProto.FLOAT, ["n", "n"])
    c = helper.make_tensor_value_info("c", TensorProto.FLOAT, ["n", "n"])
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "matmul_peak", [a, b], [c])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="gmflow")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _tensor_spec(name: str, t: torch.Tensor, dynamic: dict[int, str]) -> dict:
    shape = [dynamic.get(i, d) for i, d in enumerate(t.shape)]
    return {"name": name, "shape": shape, "dtype": "float32"}


def export(checkpoint: Path, out: Path, default_iterations: int = 4, benchmark: bool = True,
           pose_readout: str = "head") -> dict:
    import onnx  # noqa: PLC0415

    model, ckpt = model_from_checkpoint(checkpoint)
    cfg = model.cfg
    out.mkdir(parents=True, exist_ok=True)
    enc_graph, step_graph = EncoderGraph(model).eval(), StepGraph(model).eval()
    enc_in = example_inputs(cfg)
    with torch.no_grad():
        enc_out = enc_graph(*enc_in)
    enc_names = encoder_output_names(cfg)
    enc_dyn = {n: {0: "batch"} for n in ["target", "render", "render_geometry"]}
    for n in enc_names:
        enc_dyn[n] = {0: "batch_cells" if n.startswith("corr") else "batch"}
    torch.onnx.export(enc_graph, enc_in, str(out / "encoder.onnx"), input_names=["target", "render", "render_geometry"],
                      output_names=enc_names, dynamic_axes=enc_dyn, opset_version=OPSET, dynamo=False)
    by_name = dict(zip(enc_names, enc_out))
    h = cfg.input_size // 8
    flow = torch.randn(enc_in[0].shape[0], 2, h, h) * 0.5
    step_names = step_input_names(cfg)
    step_in = tuple(flow if n == "flow" else by_name[n] for n in step_names)
    step_dyn = {n: {0: "batch_cells" if n.startswith("corr") else "batch"} for n in step_names + STEP_OUTPUTS}
    torch.onnx.export(step_graph, step_in, str(out / "step.onnx"), input_names=step_names, output_names=STEP_OUTPUTS,
                      dynamic_axes=step_dyn, opset_version=OPSET, dynamo=False)
    for name in ("encoder.onnx", "step.onnx"):
        onnx.checker.check_model(str(out / name), full_check=True)
    with torch.no_grad():
        step_out = step_graph(*step_in)
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "name": out.name,
        "model_config": cfg.to_dict(),
        "input_size": cfg.input_size,
        "flow_stride": 8,
        "normalisation": "RGB float32 in [0, 255], NCHW; scaled to [-1, 1] inside the graph",
        "render_geometry": "(mask, relative depth in crop widths) = service.geometry.source_geometry",
        "pose_update": "service.geometry.apply_pose_update (CosyPose: 6D rotation, v_x, v_y in crop px, log v_z)",
        "pose_readout": check_readout(pose_readout),  # service.readout: which pose each step reports
        "default_iterations": default_iterations,
        "crop_scale": 1.2,
        "opset": OPSET,
        "encoder": {
            "file": "encoder.onnx",
            "inputs": [_tensor_spec(n, t, {0: "batch"}) for n, t in zip(["target", "render", "render_geometry"], enc_in)],
            "outputs": [_tensor_spec(n, t, {0: enc_dyn[n][0]}) for n, t in zip(enc_names, enc_out)],
        },
        "step": {
            "file": "step.onnx",
            "inputs": [_tensor_spec(n, t, {0: step_dyn[n][0]}) for n, t in zip(step_names, step_in)],
            "outputs": [_tensor_spec(n, t, {0: "batch"}) for n, t in zip(STEP_OUTPUTS, step_out)],
        },
        "source_checkpoint": {"file": checkpoint.name, "step": int(ckpt.get("step", 0)), "sha256": _sha256(checkpoint)},
        "git_revision": _git_revision(),
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "sha256": {name: _sha256(out / name) for name in ("encoder.onnx", "step.onnx")},
        "gflop": count_gflop(model),
    }
    if benchmark:
        manifest["benchmark"] = quick_benchmark(out, cfg, step_names, enc_in, step_in)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def quick_benchmark(out: Path, cfg: GMFlowConfig, step_names, enc_in, step_in, repeats: int = 30) -> dict:
    """Median onnxruntime times at batch 1 on the exporting machine (full figures: gmflow bench)."""
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    enc = ort.InferenceSession(str(out / "encoder.onnx"), opts, providers=["CPUExecutionProvider"])
    step = ort.InferenceSession(str(out / "step.onnx"), opts, providers=["CPUExecutionProvider"])
    feeds_e = {n: t[:1].numpy() for n, t in zip(["target", "render", "render_geometry"], enc_in)}
    n_cells = (cfg.input_size // 8) ** 2
    feeds_s = {n: (t[:n_cells] if n.startswith("corr") else t[:1]).numpy() for n, t in zip(step_names, step_in)}
    times = {"encode": [], "step": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        enc.run(None, feeds_e)
        t1 = time.perf_counter()
        step.run(None, feeds_s)
        t2 = time.perf_counter()
        times["encode"].append(t1 - t0)
        times["step"].append(t2 - t1)
    return {"batch": 1, "threads": 2, **{f"{k}_ms_median": round(1e3 * float(np.median(v)), 2) for k, v in times.items()},
            "machine": "exporting machine (see README for the full benchmark)"}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Export a GMFlow checkpoint to encoder.onnx + step.onnx + manifest.json")
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--count-gflop", type=Path, default=None, metavar="MODEL_DIR",
                        help="only count MODEL_DIR's GFLOP (from its checkpoint.pt) and record them in its manifest")
    parser.add_argument("--regraph", type=Path, default=None, metavar="MODEL_DIR",
                        help="export MODEL_DIR's graphs again from its checkpoint.pt, keeping its manifest's "
                             "readout, iterations and score calibration")
    parser.add_argument("--iterations", type=int, default=4, help="default iterations recorded in the manifest")
    parser.add_argument("--pose-readout", choices=READOUTS, default="head",
                        help="which pose each step reports (service.readout); measure with gmflow eval --pose-readout")
    parser.add_argument("--no-benchmark", action="store_true")
    args = parser.parse_args(argv)
    if args.count_gflop:
        print(json.dumps(record_gflop(args.count_gflop), indent=1))
        return
    if args.regraph:
        manifest = regraph(args.regraph)
        print(json.dumps({k: manifest[k] for k in ("name", "sha256", "regraphed_from")}, indent=1))
        return
    if args.checkpoint is None or args.out is None:
        parser.error("--checkpoint and --out are required (or --count-gflop MODEL_DIR)")
    manifest = export(args.checkpoint, args.out, args.iterations, benchmark=not args.no_benchmark,
                      pose_readout=args.pose_readout)
    print(json.dumps({k: manifest[k] for k in ("name", "sha256")} | {"benchmark": manifest.get("benchmark")}, indent=1))


if __name__ == "__main__":
    main()
