"""What one evaluation runs (refiner, benchmark, iterations, passes) and how its report's columns
are named."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path


@dataclass
class EvalConfig:
    data: str = "data/synth-v1"
    model: str = "models/gmflow-small"
    method: str = "gmflow"  # gmflow | classical | init
    backend: str = "onnx"  # onnx | torch (gmflow only)
    checkpoint: str = ""  # torch backend: default <model>/checkpoint.pt
    iterations: tuple[int, ...] = (1, 2, 4, 8)
    default_iterations: int = 4  # the N that the headline, BOP metrics and AUROC use
    batch_size: int = 8
    limit: int = 0  # 0 = every sample
    threads: int = 2
    out: str = ""  # default: <model>/eval-<data name>[-<method>]
    name: str = ""  # label in the report
    meshes: str = ""  # BOP sets: the dataset's models folder (VSD, exact symmetries); synth sets need none
    passes: int = 1  # gmflow/onnx: render-and-refine passes of default_iterations steps each
    polish: int = 0  # gmflow/onnx: classical polish iterations after the last pass
    pose_readout: str = ""  # gmflow/onnx: service.readout.READOUTS; empty = the model manifest's
    never_worse: bool = False  # gmflow/onnx: the service's never-worse guard on the default column's pose

    @property
    def full_image_passes(self) -> bool:
        """Whether the refiner works pass by pass on the full images (passes or polish)."""
        return self.passes > 1 or self.polish > 0

    def columns(self) -> dict[str, int]:
        """Report column -> index into each sample's trail of poses (0 = the initial pose)."""
        if self.full_image_passes:
            polish = {f"polish={self.polish}": self.passes + 1} if self.polish else {}
            return {"init": 0, **{f"pass={p}": p for p in range(1, self.passes + 1)}, **polish}
        return {"init": 0, **{f"N={k}": k for k in self.iterations}}

    @property
    def default_column(self) -> str:
        """The column that the headline, BOP metrics and AUROC use."""
        if self.polish:
            return f"polish={self.polish}"
        return f"pass={self.passes}" if self.passes > 1 else f"N={self.default_iterations}"


def pose_readout_of(cfg: EvalConfig) -> str:
    """The readout the service's loop uses in this evaluation ('' where there is no such loop)."""
    if cfg.method != "gmflow" or cfg.backend != "onnx":
        return ""
    if cfg.pose_readout:
        return cfg.pose_readout
    manifest = json.loads((Path(cfg.model) / "manifest.json").read_text())
    return str(manifest.get("pose_readout", "head"))
