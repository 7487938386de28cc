"""A model folder exported by ``model_export.export`` opened with onnxruntime (no torch)."""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.calibration import ScoreCalibration, calibration_path, other_calibration_paths
from service.errors import ModelError
from service.readout import check_readout

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelSpec:
    """What the pipeline needs to know about a model, read from ``manifest.json``."""

    name: str
    input_size: int
    flow_stride: int
    default_iterations: int
    crop_scale: float
    shape_constraint: bool
    pose_readout: str  # service.readout.READOUTS: which pose each step reports
    encoder_outputs: tuple[str, ...]
    step_inputs: tuple[str, ...]
    step_outputs: tuple[str, ...]
    sha256: str  # of step.onnx + encoder.onnx, for ServerInfo
    # GFLOP of one encoder run and one step at batch 1, counted at export (0: not recorded)
    encoder_gflop: float = 0.0
    step_gflop: float = 0.0

    def gflop(self, iterations: int) -> float:
        """What one refinement of ``iterations`` steps computes in the graphs."""
        return self.encoder_gflop + iterations * self.step_gflop


class OnnxRefinerModel:
    """Loads ``encoder.onnx`` and ``step.onnx`` after checking their sha256 against the
    manifest, and runs them.  ``Session.run`` is thread-safe, so one instance serves every
    worker thread.

    Threading: the two sessions alternate; with onnxruntime's default spinning the pool that
    ran last keeps spinning while the other waits (a step measured 14 ms instead of 4.4 ms),
    so spinning is disabled for both.
    """

    def __init__(self, model_dir: str | Path, intra_op_threads: int = 2, providers: list[str] | None = None) -> None:
        import onnxruntime as ort  # noqa: PLC0415

        self.dir = Path(model_dir)
        manifest_path = self.dir / "manifest.json"
        if not manifest_path.is_file():
            raise ModelError(f"model folder {self.dir} has no manifest.json")
        try:
            self.manifest = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise ModelError(f"{manifest_path}: invalid JSON ({exc})") from exc
        digests = self.manifest.get("sha256")
        graphs = {self.manifest.get("encoder", {}).get("file", "encoder.onnx"),
                  self.manifest.get("step", {}).get("file", "step.onnx")}
        if not isinstance(digests, dict) or not graphs <= set(digests):
            raise ModelError(f"{manifest_path}: its sha256 table must cover {sorted(graphs)}")
        for name, expected in digests.items():
            path = self.dir / name
            if not path.is_file():
                raise ModelError(f"model file {path} is missing")
            actual = hashlib.sha256(path.read_bytes()).hexdigest()
            if actual != expected:
                raise ModelError(f"model file {path.name} fails its sha256 check "
                                 f"(manifest {expected[:12]}…, file {actual[:12]}…)")
        # the score's fitted parameters (service.calibration), sha256-checked above like the graphs
        # every calibration by the readout it was fitted for: the others', then the manifest's
        # readout's (last, so that it is the one kept for its readout)
        own = calibration_path(self.dir, self.manifest)
        paths = [*other_calibration_paths(self.dir, self.manifest), *([own] if own else [])]
        self.score_calibrations = {c.pose_readout: c for c in map(ScoreCalibration.load, paths)}
        available = ort.get_available_providers()
        wanted = providers or ["CPUExecutionProvider"]
        unknown = [p for p in wanted if p not in available]
        if unknown:
            raise ModelError(f"onnxruntime providers {unknown} are not available here (available: {available})")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.encoder = ort.InferenceSession(str(self.dir / self.manifest["encoder"]["file"]), opts, providers=wanted)
        self.step = ort.InferenceSession(str(self.dir / self.manifest["step"]["file"]), opts, providers=wanted)
        m = self.manifest
        self.spec = ModelSpec(
            name=m["name"], input_size=int(m["input_size"]), flow_stride=int(m.get("flow_stride", 8)),
            default_iterations=int(m["default_iterations"]), crop_scale=float(m.get("crop_scale", 1.2)),
            shape_constraint=bool(m["model_config"].get("shape_constraint", True)),
            pose_readout=self._readout(m.get("pose_readout", "head"), manifest_path),
            encoder_outputs=tuple(o["name"] for o in m["encoder"]["outputs"]),
            step_inputs=tuple(i["name"] for i in m["step"]["inputs"]),
            step_outputs=tuple(o["name"] for o in m["step"]["outputs"]),
            sha256=hashlib.sha256("".join(sorted(m["sha256"].values())).encode()).hexdigest(),
            encoder_gflop=float(m.get("gflop", {}).get("encoder", 0.0)),
            step_gflop=float(m.get("gflop", {}).get("step", 0.0)),
        )
        log.info("loaded model %s from %s (providers %s, %d intra-op threads)", self.spec.name, self.dir, wanted,
                 intra_op_threads)

    @staticmethod
    def _readout(name: object, manifest_path: Path) -> str:
        try:
            return check_readout(str(name))
        except ValueError as exc:
            raise ModelError(f"{manifest_path}: {exc}") from exc

    def encode(self, target: np.ndarray, render: np.ndarray, render_geometry: np.ndarray) -> dict[str, np.ndarray]:
        """target/render (B, 3, S, S) float32 in [0, 255]; render_geometry (B, 2, S, S)."""
        outs = self.encoder.run(None, {"target": target, "render": render, "render_geometry": render_geometry})
        return dict(zip(self.spec.encoder_outputs, outs))

    def run_step(self, state: dict[str, np.ndarray], flow: np.ndarray) -> dict[str, np.ndarray]:
        """One iteration; ``state`` holds the encoder outputs (hidden updated by the caller)."""
        feeds = {name: (flow if name == "flow" else state[name]) for name in self.spec.step_inputs}
        return dict(zip(self.spec.step_outputs, self.step.run(None, feeds)))

    def warmup(self, batch_sizes: tuple[int, ...] = (1,)) -> None:
        s = self.spec.input_size
        for b in batch_sizes:
            img = np.full((b, 3, s, s), 128.0, dtype=np.float32)
            geom = np.zeros((b, 2, s, s), dtype=np.float32)
            geom[:, 0, s // 4: 3 * s // 4, s // 4: 3 * s // 4] = 1.0
            state = self.encode(img, img, geom)
            flow = np.zeros((b, 2, s // self.spec.flow_stride, s // self.spec.flow_stride), dtype=np.float32)
            self.run_step(state, flow)
