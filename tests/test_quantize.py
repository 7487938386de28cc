"""Int8 model folders (model_export.quantize): the real shipped graphs quantised on a few
training-split samples load in the service as a model folder, hold int8 weights, and refine
close to the float32 model."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from model_export.evaluation.shards import load_benchmark
from model_export.quantize import main, quantize_folder
from model_export.synth import SynthConfig, write_shard
from service.model import OnnxRefinerModel
from service.pipeline import RefinementLoop, RefineTarget, prepare_rendered
from tests.support import model_dir

SAMPLES = 6


@pytest.fixture(scope="module")
def train_set(tmp_path_factory):
    folder = tmp_path_factory.mktemp("train-tiny")
    size = json.loads((model_dir() / "manifest.json").read_text())["input_size"]
    write_shard((SynthConfig(num_shapes=3, crop_size=size), 61, 0, SAMPLES, str(folder), False))
    return folder


@pytest.fixture(scope="module")
def int8_folder(train_set, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "gmflow-small-int8"
    result = quantize_folder(model_dir(), [str(train_set)], SAMPLES, out)
    return out, result


def test_the_int8_folder_is_a_model_folder_with_int8_weights(int8_folder):
    out, result = int8_folder
    model = OnnxRefinerModel(out, intra_op_threads=1)  # the service's loader: sha256 checked
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["quantization"]["calibration"]["encoder_feeds"] == SAMPLES
    assert manifest["gflop"] == json.loads((model_dir() / "manifest.json").read_text())["gflop"]
    # the weights' source is named where it is, not copied
    assert not (out / "checkpoint.pt").exists()
    source = manifest["source_checkpoint"]
    assert hashlib.sha256(Path(source["file"]).read_bytes()).hexdigest() == source["sha256"]
    for graph in ("encoder", "step"):
        initializers = onnx.load(str(out / f"{graph}.onnx")).graph.initializer
        assert any(t.data_type == onnx.TensorProto.INT8 for t in initializers), graph
        assert set(result["timing_ms"][graph]) == {"gmflow-small", "gmflow-small-int8"}
    assert model.spec.step_inputs == OnnxRefinerModel(model_dir(), intra_op_threads=1).spec.step_inputs


def test_the_correlation_lookup_stays_float32(int8_folder):
    """The lookup's MatMuls interpolate the correlation: none of their inputs is dequantised."""
    out, _ = int8_folder
    graph = onnx.load(str(out / "step.onnx")).graph
    producer = {output: node for node in graph.node for output in node.output}
    lookup = [node for node in graph.node if "/lookup/" in node.name and node.op_type == "MatMul"]
    assert lookup, "the step graph has no lookup MatMuls"
    for node in lookup:
        assert all(producer.get(i) is None or producer[i].op_type != "DequantizeLinear" for i in node.input), node.name


def test_int8_refines_close_to_float32(int8_folder, train_set):
    data = load_benchmark(train_set)
    loops = [RefinementLoop(OnnxRefinerModel(folder, intra_op_threads=1)) for folder in (model_dir(), int8_folder[0])]
    moved, differ = [], []
    for i in range(SAMPLES):
        prepared = prepare_rendered(RefineTarget("x", data["pose_init"][i].astype(np.float64)),
                                    data["K_crop"][i].astype(np.float64), data["target"][i], data["source"][i],
                                    data["source_depth"][i])
        fp32, int8 = (loop.iterate([prepared], 4)[0][0].pose for loop in loops)
        moved.append(np.linalg.norm(fp32[:3, 3] - data["pose_init"][i][:3, 3]))
        differ.append(np.linalg.norm(fp32[:3, 3] - int8[:3, 3]))
    # the two agree far better than either moved from the start
    assert np.median(differ) < 0.25 * np.median(moved)


def test_the_shipped_int8_folder_serves_with_its_own_score_calibration():
    """models/gmflow-small-int8 (the opt-in int8 model): the service's loader opens it (sha256
    checked), its graphs hold int8 weights, and its score calibration is its own, not the
    float32 folder's copy."""
    folder = model_dir().parent / "gmflow-small-int8"
    model = OnnxRefinerModel(folder, intra_op_threads=1)
    assert model.spec.pose_readout in model.score_calibrations
    own = json.loads((folder / "manifest.json").read_text())["sha256"]["score_calibration.json"]
    float32 = json.loads((model_dir() / "manifest.json").read_text())["sha256"]["score_calibration.json"]
    assert own != float32
    initializers = onnx.load(str(folder / "step.onnx")).graph.initializer
    assert any(t.data_type == onnx.TensorProto.INT8 for t in initializers)


def test_time_only_times_both_folders_and_changes_neither(int8_folder, train_set, capsys):
    """``--time-only``: one JSON line per round with both folders' graph times; the int8 folder is
    left as it was (nothing quantised again)."""
    out, _ = int8_folder
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir() if p.is_file()}
    main(["--model", str(model_dir()), "--data", str(train_set), "--out", str(out), "--time-only", "--rounds", "2"])
    rounds = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert len(rounds) == 2
    for r in rounds:
        for graph in ("encoder", "step"):
            times = r["timing_ms"][graph]
            assert set(times) == {model_dir().name, out.name} and all(t > 0 for t in times.values())
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir() if p.is_file()} == before
