"""Export of an (untrained) tiny checkpoint: valid ONNX graphs, a complete manifest whose
sha256 values match, a folder the runtime opens, and a tampered graph that it refuses."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from model_export.export import STEP_OUTPUTS, encoder_output_names, export, step_input_names
from model_export.network import GMFlowConfig
from model_export.train import model_from_checkpoint, save_untrained_checkpoint
from service.errors import ModelError
from service.model import OnnxRefinerModel

ITERATIONS = 6


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path, dict]:
    tmp = tmp_path_factory.mktemp("export")
    checkpoint = save_untrained_checkpoint(tmp / "checkpoint.pt", "gmflow-tiny")
    out = tmp / "gmflow-tiny"
    manifest = export(checkpoint, out, ITERATIONS, benchmark=False)
    return checkpoint, out, manifest


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_graphs_pass_the_onnx_checker_at_the_recorded_opset(exported):
    _, out, manifest = exported
    assert manifest["opset"] >= 16  # grid_sample
    for name in ("encoder.onnx", "step.onnx"):
        onnx.checker.check_model(str(out / name), full_check=True)
        model = onnx.load(str(out / name))
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) == manifest["opset"]


def test_manifest_has_the_fields_the_runtime_and_users_need(exported):
    checkpoint, out, manifest = exported
    ckpt = torch.load(checkpoint, weights_only=True)
    cfg = GMFlowConfig.from_dict(manifest["model_config"])
    assert cfg == GMFlowConfig.from_dict(ckpt["model_config"]) and cfg.name == "gmflow-tiny"
    assert manifest["input_size"] == cfg.input_size
    assert manifest["flow_stride"] == 8
    assert manifest["default_iterations"] == ITERATIONS
    assert "[0, 255]" in manifest["normalisation"]
    assert manifest["git_revision"]
    assert manifest["source_checkpoint"] == {"file": "checkpoint.pt", "step": 0, "sha256": _sha256(checkpoint)}
    assert manifest["encoder"]["file"] == "encoder.onnx" and manifest["step"]["file"] == "step.onnx"
    assert [i["name"] for i in manifest["encoder"]["inputs"]] == ["target", "render", "render_geometry"]
    assert [o["name"] for o in manifest["encoder"]["outputs"]] == encoder_output_names(cfg)
    assert [i["name"] for i in manifest["step"]["inputs"]] == step_input_names(cfg)
    assert [o["name"] for o in manifest["step"]["outputs"]] == STEP_OUTPUTS
    s, h = cfg.input_size, cfg.input_size // 8
    shapes = {t["name"]: t["shape"] for part in ("encoder", "step") for kind in ("inputs", "outputs")
              for t in manifest[part][kind]}
    assert shapes["target"] == ["batch", 3, s, s]
    assert shapes["corr0"] == ["batch_cells", 1, h, h] and shapes["corr1"] == ["batch_cells", 1, h // 2, h // 2]
    assert shapes["flow"] == ["batch", 2, h, h] and shapes["rot6d"] == ["batch", 6]
    assert shapes["gmc_g"] == ["batch", cfg.gmc_dim] and shapes["trans_update"] == ["batch", 3]
    assert all(t["dtype"] == "float32" for part in ("encoder", "step") for kind in ("inputs", "outputs")
               for t in manifest[part][kind])
    assert manifest["pose_readout"] == "head"  # the paper's; flow_pnp only where it was measured better


def test_manifest_sha256_values_match_the_files(exported):
    _, out, manifest = exported
    assert set(manifest["sha256"]) == {"encoder.onnx", "step.onnx"}
    for name, digest in manifest["sha256"].items():
        assert digest == _sha256(out / name)


def test_graph_signatures_match_the_manifest_and_batch_is_dynamic(exported):
    _, out, manifest = exported
    for part in ("encoder", "step"):
        graph = onnx.load(str(out / manifest[part]["file"])).graph
        for kind, values in (("inputs", graph.input), ("outputs", graph.output)):
            specs = manifest[part][kind]
            assert [v.name for v in values] == [t["name"] for t in specs]
            for value, spec in zip(values, specs):
                dims = value.type.tensor_type.shape.dim
                assert len(dims) == len(spec["shape"]), value.name
                assert dims[0].dim_param and not dims[0].HasField("dim_value"), value.name  # symbolic batch axis
                if kind == "inputs":  # outputs may leave inner sizes to shape inference
                    assert [d.dim_value for d in dims[1:]] == spec["shape"][1:], value.name


def _concrete(shape: list, batch: int, cells: int) -> tuple[int, ...]:
    return tuple({"batch": batch, "batch_cells": batch * cells}.get(d, d) for d in shape)


def test_runtime_loads_the_folder_and_matches_torch(exported):
    checkpoint, out, manifest = exported
    model = OnnxRefinerModel(out, intra_op_threads=1)
    assert model.spec.input_size == manifest["input_size"] and model.spec.default_iterations == ITERATIONS
    model.warmup(batch_sizes=(1, 3))
    torch_model, _ = model_from_checkpoint(checkpoint)
    rng = np.random.default_rng(0)
    s = manifest["input_size"]
    target, render = (rng.uniform(0, 255, size=(3, 3, s, s)).astype(np.float32) for _ in range(2))
    geometry = np.zeros((3, 2, s, s), dtype=np.float32)
    geometry[:, 0, 16:48, 12:40] = 1.0
    geometry[:, 1, 16:48, 12:40] = rng.normal(scale=0.1, size=(3, 32, 28))
    state = model.encode(target, render, geometry)
    with torch.no_grad():
        expected = torch_model.encoder(torch.from_numpy(target), torch.from_numpy(render), torch.from_numpy(geometry))
    assert set(state) == set(expected)
    cells = (s // 8) ** 2
    for spec in manifest["encoder"]["outputs"]:
        assert state[spec["name"]].shape == _concrete(spec["shape"], 3, cells), spec["name"]
    for name, value in state.items():
        np.testing.assert_allclose(value, expected[name].numpy(), atol=1e-4, err_msg=name)
    flow = rng.normal(scale=0.5, size=(3, 2, s // 8, s // 8)).astype(np.float32)
    step = model.run_step(state, flow)
    for spec in manifest["step"]["outputs"]:
        assert step[spec["name"]].shape == _concrete(spec["shape"], 3, cells), spec["name"]
    with torch.no_grad():
        pyramid = [expected[f"corr{level}"] for level in range(torch_model.cfg.corr_levels)]
        hidden, flow_inter, rot6d, trans = torch_model.step(pyramid, expected["hidden"], expected["context"],
                                                            expected["geometry"], torch.from_numpy(flow),
                                                            expected["gmc_c"], expected["gmc_g"])
    for name, value in (("hidden_out", hidden), ("flow_inter", flow_inter), ("rot6d", rot6d), ("trans_update", trans)):
        np.testing.assert_allclose(step[name], value.numpy(), atol=1e-4, err_msg=name)


def test_tampered_graph_is_refused(exported, tmp_path):
    _, out, _ = exported
    copy = shutil.copytree(out, tmp_path / "tampered")
    data = bytearray((copy / "step.onnx").read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit in the weights
    (copy / "step.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelError, match="step.onnx fails its sha256 check"):
        OnnxRefinerModel(copy, intra_op_threads=1)


def test_missing_graph_is_refused(exported, tmp_path):
    _, out, _ = exported
    copy = shutil.copytree(out, tmp_path / "incomplete")
    (copy / "encoder.onnx").unlink()
    with pytest.raises(ModelError, match="encoder.onnx is missing"):
        OnnxRefinerModel(copy, intra_op_threads=1)


def test_export_with_benchmark_records_its_figures(exported, tmp_path):
    checkpoint, _, _ = exported
    manifest = export(checkpoint, tmp_path / "benchmarked", ITERATIONS, benchmark=True)
    figures = manifest["benchmark"]
    assert figures["batch"] == 1
    assert figures["encode_ms_median"] > 0 and figures["step_ms_median"] > 0


def test_regraph_replaces_the_graphs_and_keeps_what_the_folder_added(exported, tmp_path):
    import json  # noqa: PLC0415

    from model_export.export import regraph  # noqa: PLC0415

    checkpoint, out, _ = exported
    folder = shutil.copytree(out, tmp_path / "shipped")
    shutil.copy(checkpoint, folder / "checkpoint.pt")
    (folder / "notes.json").write_text("{}")
    manifest = json.loads((folder / "manifest.json").read_text())
    old_digests = dict(manifest["sha256"])
    manifest |= {"name": "kept-name", "pose_readout": "flow_pnp_visible", "default_iterations": 3}
    manifest["sha256"]["notes.json"] = _sha256(folder / "notes.json")
    (folder / "manifest.json").write_text(json.dumps(manifest))
    (folder / "step.onnx").write_bytes(b"stale")  # what regraph must replace

    new = regraph(folder)
    assert (new["name"], new["pose_readout"], new["default_iterations"]) == ("kept-name", "flow_pnp_visible", 3)
    assert new["sha256"]["notes.json"] == manifest["sha256"]["notes.json"]
    assert new["regraphed_from"]["sha256"] == old_digests  # the graphs it replaced, as the manifest named them
    assert (folder / "step.onnx").read_bytes() != b"stale"
    assert not list(folder.glob(".regraph-*"))  # the scratch export is gone
    model = OnnxRefinerModel(folder, intra_op_threads=1)  # every sha256 in the manifest checks
    reference = OnnxRefinerModel(out, intra_op_threads=1)
    s = model.spec.input_size
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 255, (1, 3, s, s)).astype(np.float32)
    geometry = np.zeros((1, 2, s, s), np.float32)
    geometry[:, 0, s // 4: 3 * s // 4, s // 4: 3 * s // 4] = 1.0
    state = reference.encode(image, np.roll(image, 2, axis=3), geometry)
    flow = rng.normal(0, 1, (1, 2, s // 8, s // 8)).astype(np.float32)
    got, want = model.run_step(state, flow), reference.run_step(state, flow)
    for name in want:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-4, atol=1e-5)
