"""Parity of the served ONNX pipeline with the PyTorch model it was exported from.

The service path is the real one: ``RefinementPipeline.refine`` (crop, render once, encoder,
N x (step, numpy pose update, numpy pose-to-flow)) on a rendered scene.  Two thin recorders
stand in for its model and renderer pool, keeping what flowed through them, so the PyTorch
model (``GMFlow.forward``, torch geometry between steps) runs on exactly the same crops,
renders and depth.  Both must give the same final pose (rotation within 0.01 deg, translation
within 0.01 mm) and the same flows (within 1e-3 crop pixels) after every iteration.

Models: the shipped one with the checkpoint it was exported from (``checkpoint.pt`` in the
model folder, or ``GMFLOW_TEST_CHECKPOINT`` while developing), and a tiny model exported here
whose pose head is randomised, so that the pose path is exercised even while the shipped
weights are untrained (an untrained pose head predicts the identity).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export import torch_geometry as tg
from model_export.export import export
from model_export.network import GMFlow, RefinementOutput
from model_export.train import model_from_checkpoint, save_untrained_checkpoint
from service import geometry as geo
from service.catalog import ObjectCatalog
from service.model import OnnxRefinerModel
from service.pipeline import RefinementPipeline, RefinementResult, RefineOptions, RefineTarget
from service.rendering import Renderer, RenderResult
from service.scenes import Scene, make_scene
from tests.support import model_dir

ROTATION_TOL_DEG = 0.01
TRANSLATION_TOL_M = 1e-5  # 0.01 mm
FLOW_TOL_PX = 1e-3  # crop pixels
OBJECTS = {1: ["3"], 3: ["1", "4", "6"]}  # batch size -> objects of the scene


def shipped_checkpoint(folder: Path) -> Path:
    """The checkpoint that belongs to the model folder."""
    local = folder / "checkpoint.pt"
    if local.is_file():
        return local
    env = os.environ.get("GMFLOW_TEST_CHECKPOINT", "")
    if env and Path(env).is_file():
        return Path(env)
    pytest.fail(f"{folder} has no checkpoint.pt and GMFLOW_TEST_CHECKPOINT is not set: parity needs the weights")


# ----------------------------------------------------------------------------- recorders


class RecordingModel:
    """Delegates to an :class:`OnnxRefinerModel` and keeps the pipeline's inputs and outputs."""

    def __init__(self, model: OnnxRefinerModel) -> None:
        self._model = model
        self.spec = model.spec
        self.score_calibrations = model.score_calibrations  # the pipeline's score stage reads it
        self.encoder_inputs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.steps: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []  # (query flow, outputs) per step

    def encode(self, target: np.ndarray, render: np.ndarray, render_geometry: np.ndarray) -> dict[str, np.ndarray]:
        self.encoder_inputs = (target.copy(), render.copy(), render_geometry.copy())
        return self._model.encode(target, render, render_geometry)

    def run_step(self, state: dict[str, np.ndarray], flow: np.ndarray) -> dict[str, np.ndarray]:
        out = self._model.run_step(state, flow)
        self.steps.append((flow.copy(), {k: v.copy() for k, v in out.items()}))
        return out


class RecordingRenderers:
    """Stands in for a ``RendererPool``: one renderer, and every render kept with its K."""

    def __init__(self, renderer: Renderer) -> None:
        self.renderer = renderer
        self.renders: list[tuple[np.ndarray, RenderResult]] = []

    def get(self) -> "RecordingRenderers":
        return self

    def render(self, items, K, *args, **kwargs) -> RenderResult:
        result = self.renderer.render(items, K, *args, **kwargs)
        self.renders.append((np.array(K), result))
        return result


# ----------------------------------------------------------------------------- fixtures


@dataclass
class ModelPair:
    onnx: OnnxRefinerModel
    torch: GMFlow
    renderer: Renderer


def _pair(folder: Path, checkpoint: Path) -> ModelPair:
    onnx_model = OnnxRefinerModel(folder, intra_op_threads=1)
    torch_model, _ = model_from_checkpoint(checkpoint)
    size = onnx_model.spec.input_size
    return ModelPair(onnx_model, torch_model, Renderer(size, size))


@pytest.fixture(scope="module")
def shipped_pair():
    folder = model_dir()
    checkpoint = shipped_checkpoint(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert manifest["source_checkpoint"]["sha256"] == digest, f"{checkpoint} is not the checkpoint of {folder}"
    pair = _pair(folder, checkpoint)
    yield pair
    pair.renderer.close()


@pytest.fixture(scope="module")
def moving_pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("parity")
    checkpoint = randomise_pose_head(save_untrained_checkpoint(tmp / "checkpoint.pt", "gmflow-tiny"))
    export(checkpoint, tmp / "gmflow-tiny", benchmark=False)
    pair = _pair(tmp / "gmflow-tiny", checkpoint)
    yield pair
    pair.renderer.close()


@pytest.fixture(scope="module", params=["shipped", "moving"])
def models(request) -> ModelPair:
    return request.getfixturevalue(f"{request.param}_pair")


def randomise_pose_head(checkpoint: Path, std: float = 2e-3, seed: int = 0) -> Path:
    """Give the zero-initialised last layer of the pose head small random weights, so that it
    predicts real updates instead of the identity (about 4 deg and 3 mm over 8 steps on the
    demo scenes; the guard test below checks that they move)."""
    ckpt = torch.load(checkpoint, weights_only=True)
    g = torch.Generator().manual_seed(seed)
    weight = ckpt["model"]["step.pose_head.out.weight"]
    ckpt["model"]["step.pose_head.out.weight"] = torch.randn(weight.shape, generator=g) * std
    torch.save(ckpt, checkpoint)
    return checkpoint


@pytest.fixture(scope="module")
def scenes(demo_catalog) -> dict[int, Scene]:
    with Renderer(640, 480) as renderer:
        return {b: make_scene(demo_catalog, renderer, np.random.default_rng(10 + b), object_ids=ids)
                for b, ids in OBJECTS.items()}


# ----------------------------------------------------------------------------- the two paths


def run_pipeline(pair: ModelPair, catalog: ObjectCatalog, scene: Scene,
                 iterations: int) -> tuple[list[RefinementResult], RecordingModel, RecordingRenderers]:
    model, renderers = RecordingModel(pair.onnx), RecordingRenderers(pair.renderer)
    # the network loop's parity: the pose head's readout (the other readouts post-process it; test_readout)
    pipeline = RefinementPipeline(model, catalog, renderers, pose_readout="head")
    targets = [RefineTarget(oid, pose) for oid, pose in zip(scene.object_ids, scene.poses_init)]
    results, _, ran = pipeline.refine(scene.image, scene.K, targets, RefineOptions(iterations, return_trace=True))
    assert ran == iterations and len(model.steps) == iterations and len(renderers.renders) == len(targets)
    return results, model, renderers


def run_torch(pair: ModelPair, scene: Scene, model: RecordingModel, renderers: RecordingRenderers,
              iterations: int) -> RefinementOutput:
    target, render, _ = model.encoder_inputs
    depth = np.stack([r.depth for _, r in renderers.renders])
    K_crop = np.stack([K for K, _ in renderers.renders])
    with torch.no_grad():
        return pair.torch(torch.from_numpy(target), torch.from_numpy(render), torch.from_numpy(depth),
                          torch.tensor(K_crop, dtype=torch.float32),
                          torch.tensor(np.stack(scene.poses_init), dtype=torch.float32), iterations)


@pytest.mark.parametrize("iterations", [1, 8])
@pytest.mark.parametrize("batch", [1, 3])
def test_onnx_pipeline_matches_pytorch(models, demo_catalog, scenes, batch, iterations):
    scene = scenes[batch]
    results, model, renderers = run_pipeline(models, demo_catalog, scene, iterations)
    out = run_torch(models, scene, model, renderers, iterations)
    stride = model.spec.flow_stride
    for k, (query_flow, step_out) in enumerate(model.steps):
        np.testing.assert_allclose(step_out["flow_inter"] * stride, out.flows_inter[k].numpy() * stride,
                                   atol=FLOW_TOL_PX, rtol=0, err_msg=f"intermediate flow of step {k + 1}")
        np.testing.assert_allclose(query_flow * stride, out.query_flows[k].numpy() * stride, atol=FLOW_TOL_PX,
                                   rtol=0, err_msg=f"query flow of step {k + 1}")
    for i, result in enumerate(results):
        for k, pose in enumerate(result.trace):
            _assert_same_pose(pose, out.poses[k][i].double().numpy(), f"object {i} after step {k + 1}")
        _assert_same_pose(result.pose, out.poses[-1][i].double().numpy(), f"object {i} final")


def _assert_same_pose(onnx_pose: np.ndarray, torch_pose: np.ndarray, what: str) -> None:
    angle = geo.rotation_angle_deg(onnx_pose[:3, :3], torch_pose[:3, :3])
    shift = float(np.linalg.norm(onnx_pose[:3, 3] - torch_pose[:3, 3]))
    assert angle <= ROTATION_TOL_DEG, f"{what}: rotations differ by {angle:.2e} deg"
    assert shift <= TRANSLATION_TOL_M, f"{what}: translations differ by {shift * 1e3:.2e} mm"


def test_the_moving_pose_head_really_moves_the_pose(moving_pair, demo_catalog, scenes):
    """Guard for the parity test: with the randomised head the poses change by far more than
    the tolerances (rotation 100x, translation 20x: the pose head's log-depth output is scaled by
    0.1), so agreeing within them is not trivial."""
    scene = scenes[3]
    results, _, _ = run_pipeline(moving_pair, demo_catalog, scene, 8)
    for result, pose0 in zip(results, scene.poses_init):
        assert geo.rotation_angle_deg(result.pose[:3, :3], pose0[:3, :3]) > 100 * ROTATION_TOL_DEG
        assert np.linalg.norm(result.pose[:3, 3] - pose0[:3, 3]) > 20 * TRANSLATION_TOL_M


def test_pipeline_geometry_input_matches_the_torch_twin(models, demo_catalog, scenes):
    """The encoder's render geometry that the service computes in numpy is what training
    computes in torch from the same depth."""
    scene = scenes[3]
    _, model, renderers = run_pipeline(models, demo_catalog, scene, 1)
    depth = torch.from_numpy(np.stack([r.depth for _, r in renderers.renders]))
    K_crop = torch.tensor(np.stack([K for K, _ in renderers.renders]), dtype=torch.float32)
    t_z = torch.tensor([p[2, 3] for p in scene.poses_init], dtype=torch.float32)
    np.testing.assert_allclose(model.encoder_inputs[2], tg.source_geometry(depth, K_crop, t_z).numpy(), atol=1e-5)

