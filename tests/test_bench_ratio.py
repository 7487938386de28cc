"""``gmflow bench ratio``: the compute floor from the manifest's GFLOP, the torch-free matmul peak,
and one short real run (a real server on a real port)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import pytest

from model_export.export import count_gflop, write_matmul_probe
from model_export.train import model_from_checkpoint
from service.bench_ratio import MATMUL_GRAPH, matmul_peak_gflops
from service.model import OnnxRefinerModel


def test_the_committed_matmul_graph_is_what_the_export_side_builds(tmp_path):
    write_matmul_probe(tmp_path / "matmul.onnx")
    assert (tmp_path / "matmul.onnx").read_bytes() == MATMUL_GRAPH.read_bytes()


def test_the_matmul_peak_multiplies_for_real():
    session = ort.InferenceSession(str(MATMUL_GRAPH), providers=["CPUExecutionProvider"])
    a, b = np.random.default_rng(1).standard_normal((2, 64, 64), dtype=np.float32)
    np.testing.assert_allclose(session.run(None, {"a": a, "b": b})[0], a @ b, rtol=1e-4, atol=1e-4)
    peak = matmul_peak_gflops(threads=1, n=256, repeats=2)
    assert set(peak) == {"onnxruntime", "numpy"} and all(v > 0.1 for v in peak.values())


def test_the_shipped_manifest_records_the_gflop_its_checkpoint_counts(shipped_model_dir):
    spec = OnnxRefinerModel(shipped_model_dir, intra_op_threads=1).spec
    model, _ = model_from_checkpoint(shipped_model_dir / "checkpoint.pt")
    counted = count_gflop(model)
    assert (spec.encoder_gflop, spec.step_gflop) == (counted["encoder"], counted["step"])
    assert spec.gflop(4) == pytest.approx(counted["encoder"] + 4 * counted["step"])
    assert 1.0 < spec.gflop(4) < 10.0  # 1.74 + 4 x 0.40 for gmflow-small


def test_a_short_run_reports_every_ratio(tmp_path):
    out = tmp_path / "ratio.json"
    proc = subprocess.run([sys.executable, "-m", "service.cli", "bench", "ratio", "--repeats", "2", "--warmup", "1",
                           "--scenes", "2", "--concurrency-levels", "1", "--sweep-duration", "1", "--workers", "1",
                           "--threads", "1", "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["peak_gflops"] == max(r["matmul_gflops"].values())
    assert r["floor_ms"] == pytest.approx(1e3 * r["gflop"] / r["peak_gflops"], rel=0.01)
    assert r["in_process_over_floor"] == pytest.approx(r["in_process_ms"] / r["floor_ms"], rel=0.01)
    assert r["grpc_over_in_process"] == pytest.approx(r["grpc_c1_ms"] / r["in_process_ms"], rel=0.01)
    assert r["sweep"][0]["errors"] == 0 and r["saturation"]["rps"] > 0
    assert "x the floor" in proc.stdout
