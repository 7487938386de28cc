"""Int8 model folders: static quantisation of the encoder and step graphs with onnxruntime's own
tooling, calibrated on training-split samples.

    python -m model_export.quantize --model models/gmflow-small --data data/train-v2,data/train-v1-mix \\
        --samples 96 --out models/gmflow-small-int8

Calibration: the served loop (``service.pipeline.RefinementLoop`` at the model's default N) runs
with the float32 graphs on ``--samples`` samples taken evenly from the training-split folders;
every encoder feed and every step feed it makes is recorded, and onnxruntime's static quantiser
reads them (QDQ format, per-channel int8 weights, uint8 activations, MinMax ranges).  Only
Conv and MatMul are quantised: they are where the arithmetic is; the correlation lookups (their
MatMuls are interpolation with tent weights, not learned arithmetic), the normalisations and the
pose head's outputs stay float32.

The output is a model folder like any other: the int8 graphs, the manifest (their sha256, the
source folder's GFLOP, its checkpoint's path and sha256, and a ``quantization`` record of how
they were made) and the source's score calibration copied.  That calibration was fitted on the
float32 model's outputs: an int8 model that ships gets its own (``python -m model_export.calibrate``
with ``--model`` the int8 folder; ``models/gmflow-small-int8`` has).
Finally the float32 and int8 graphs are timed at batch 1, runs alternated, and the times printed;
``--time-only`` does only that, for an int8 folder made earlier (on another machine, say):

    python -m model_export.quantize --model models/gmflow-small --data data/train-v2 \\
        --out models/gmflow-small-int8 --time-only --rounds 3
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np

from model_export.evaluation.shards import load_benchmark
from service.model import OnnxRefinerModel
from service.pipeline import RefinementLoop, RefineTarget, prepare_rendered


class RecordingModel:
    """The float32 model, keeping a copy of every feed the loop gives its two graphs."""

    def __init__(self, model: OnnxRefinerModel) -> None:
        self.model, self.spec = model, model.spec
        self.score_calibrations = model.score_calibrations
        self.encoder_feeds: list[dict[str, np.ndarray]] = []
        self.step_feeds: list[dict[str, np.ndarray]] = []

    def encode(self, target: np.ndarray, render: np.ndarray, render_geometry: np.ndarray) -> dict[str, np.ndarray]:
        self.encoder_feeds.append({"target": target.copy(), "render": render.copy(),
                                   "render_geometry": render_geometry.copy()})
        return self.model.encode(target, render, render_geometry)

    def run_step(self, state: dict[str, np.ndarray], flow: np.ndarray) -> dict[str, np.ndarray]:
        self.step_feeds.append({name: (flow if name == "flow" else state[name]).copy() for name in self.spec.step_inputs})
        return self.model.run_step(state, flow)


def record_feeds(model_dir: Path, data_dirs: list[str], samples: int) -> RecordingModel:
    """Run the loop on ``samples`` samples spread evenly over the folders, one at a time (batch 1,
    as served)."""
    recorder = RecordingModel(OnnxRefinerModel(model_dir, intra_op_threads=2))
    loop = RefinementLoop(recorder)
    per_folder = max(1, samples // len(data_dirs))
    for folder in data_dirs:
        data = load_benchmark(folder)
        n = len(data["diameter"])
        for i in np.linspace(0, n - 1, min(per_folder, n)).astype(int):
            symmetric = bool(data["symmetric"][i]) if "symmetric" in data else False
            prepared = prepare_rendered(RefineTarget(str(int(data["shape_seed"][i])),
                                                     data["pose_init"][i].astype(np.float64), symmetric=symmetric),
                                        data["K_crop"][i].astype(np.float64), data["target"][i], data["source"][i],
                                        data["source_depth"][i])
            loop.iterate([prepared], recorder.spec.default_iterations)
    return recorder


class FeedReader:
    """onnxruntime's CalibrationDataReader over recorded feeds."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self._feeds = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._feeds, None)

    def rewind(self) -> None:  # the quantiser reads the feeds once
        pass


def lookup_nodes(graph: Path) -> list[str]:
    """Names of the correlation lookup's nodes (model_export.network.CorrelationLookup, exported
    under ``/lookup/``): its products sample the correlation and must stay float32."""
    import onnx  # noqa: PLC0415

    return [node.name for node in onnx.load(str(graph)).graph.node if "/lookup/" in node.name]


def quantize_graph(source: Path, out: Path, feeds: list[dict[str, np.ndarray]]) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static  # noqa: PLC0415

    quantize_static(str(source), str(out), FeedReader(feeds), quant_format=QuantFormat.QDQ,
                    op_types_to_quantize=["Conv", "MatMul"], nodes_to_exclude=lookup_nodes(source), per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax)


def time_graphs(a_dir: Path, b_dir: Path, feeds: dict[str, dict[str, np.ndarray]], repeats: int = 40) -> dict:
    """Median ms per graph at batch 1 for two model folders, runs alternated."""
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as the service's sessions
    out = {}
    for graph in ("encoder", "step"):
        sessions = {d.name: ort.InferenceSession(str(d / f"{graph}.onnx"), opts, providers=["CPUExecutionProvider"])
                    for d in (a_dir, b_dir)}
        times: dict[str, list[float]] = {name: [] for name in sessions}
        for k in range(repeats + 3):
            for name, session in sessions.items():
                t0 = time.perf_counter()
                session.run(None, feeds[graph])
                if k >= 3:
                    times[name].append(time.perf_counter() - t0)
        out[graph] = {name: round(1e3 * float(np.median(t)), 2) for name, t in times.items()}
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def quantize_folder(model_dir: Path, data_dirs: list[str], samples: int, out: Path) -> dict:
    recorder = record_feeds(model_dir, data_dirs, samples)
    out.mkdir(parents=True, exist_ok=True)
    quantize_graph(model_dir / "encoder.onnx", out / "encoder.onnx", recorder.encoder_feeds)
    quantize_graph(model_dir / "step.onnx", out / "step.onnx", recorder.step_feeds)
    manifest = json.loads((model_dir / "manifest.json").read_text())
    # the score calibrations come along (fitted on the float32 graphs: refit them on the int8 ones)
    for entry in [manifest.get("score_calibration"), *manifest.get("score_calibrations", [])]:
        if entry:
            shutil.copy2(model_dir / entry["file"], out / entry["file"])
    manifest.pop("benchmark", None)  # the float32 graphs' times
    if "source_checkpoint" in manifest:  # the weights the graphs came from, in the float32 folder
        manifest["source_checkpoint"]["file"] = str(model_dir / manifest["source_checkpoint"]["file"])
    # the copied score calibration keeps its entry; the graphs get theirs
    sha256 = {**manifest["sha256"], **{name: _sha256(out / name) for name in ("encoder.onnx", "step.onnx")}}
    manifest.update(name=out.name, sha256=sha256,
                    quantization={"source": str(model_dir), "source_sha256": dict(manifest["sha256"]),
                                  "method": "onnxruntime.quantization.quantize_static: QDQ, Conv and MatMul, per-channel "
                                            "int8 weights, uint8 activations, MinMax",
                                  "calibration": {"data": data_dirs, "samples": samples,
                                                  "encoder_feeds": len(recorder.encoder_feeds),
                                                  "step_feeds": len(recorder.step_feeds)}})
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    timing = time_graphs(model_dir, out, {"encoder": recorder.encoder_feeds[0], "step": recorder.step_feeds[0]})
    return {"out": str(out), "timing_ms": timing}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=Path("models/gmflow-small"), help="float32 model folder")
    parser.add_argument("--data", required=True, help="comma-separated training-split shard folders (never a benchmark)")
    parser.add_argument("--samples", type=int, default=96, help="calibration samples, spread over the folders")
    parser.add_argument("--out", type=Path, required=True, help="the int8 model folder")
    parser.add_argument("--time-only", action="store_true",
                        help="quantise nothing: time --model's graphs against the existing --out folder's")
    parser.add_argument("--rounds", type=int, default=1,
                        help="--time-only: timing rounds, each alternating the two folders' runs")
    args = parser.parse_args(argv)
    if args.rounds != 1 and not args.time_only:
        parser.error("--rounds: only with --time-only (a quantisation times its graphs once)")
    data_dirs = [d.strip() for d in args.data.split(",") if d.strip()]
    if args.time_only:
        recorder = record_feeds(args.model, data_dirs, samples=1)
        feeds = {"encoder": recorder.encoder_feeds[0], "step": recorder.step_feeds[0]}
        for _ in range(args.rounds):
            print(json.dumps({"timing_ms": time_graphs(args.model, args.out, feeds)}))
        return
    result = quantize_folder(args.model, data_dirs, args.samples, args.out)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
