"""What one evaluation runs (refiner, benchmark, iterations, passes) and how its report's columns
are named."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from service.pipeline import PASS_ANSWERS
from service.readout import READOUTS
from service.settings import setting


@dataclass
class EvalConfig:
    data: str = setting("data/synth-v1", help="benchmark shard folder")
    model: str = setting("models/gmflow-small", help="exported model folder")
    method: str = setting("gmflow", help="the refiner", choices=("gmflow", "classical", "init"))
    backend: str = setting("onnx", help="gmflow's runtime", choices=("onnx", "torch"))
    checkpoint: str = setting("", help="torch backend (default <model>/checkpoint.pt)")
    iterations: tuple[int, ...] = setting((1, 2, 4, 8), help="comma-separated N to report")
    default_iterations: int = setting(4, help="the N that the headline, BOP metrics and AUROC use", minimum=1)
    batch_size: int = setting(8, help="samples per batch", minimum=1)
    limit: int = setting(0, help="first samples only (0 = all)", minimum=0)
    threads: int = setting(2, help="intra-op threads", minimum=0)
    out: str = setting("", help="report folder (default <model>/eval-<data name>[-<method>])")
    name: str = setting("", help="label in the report")
    meshes: str = setting("", help="BOP sets: the dataset's models folder (VSD, exact symmetries); synth sets need none")
    passes: int = setting(1, help="render-and-refine passes of --default-iterations steps (gmflow/onnx; needs full "
                                  "images)", minimum=1)
    pass_answer: str = setting("best_score", help="which pass answers after more than one (the service's "
                                                  "--pass-answer)", choices=PASS_ANSWERS)
    pass_stop_score: float = setting(0.9, help="an object whose pass scores at least this takes no further pass "
                                               "(the service's --pass-stop-score; 0 = off)", minimum=0.0, maximum=1.0)
    polish: int = setting(0, help="classical polish iterations after the last pass (gmflow/onnx; needs full images)",
                          minimum=0)
    pose_readout: str = setting("", help="which pose each step reports (gmflow/onnx); empty = the model manifest's",
                                choices=("",) + READOUTS)
    never_worse: bool = setting(False, help="the service's never-worse guard on the default N's pose (gmflow/onnx): "
                                            "the initial pose where it is judged better; the report adds the share kept")
    templates: str = setting("", help="folder that keeps the objects' contour templates between runs (one per "
                                      "benchmark), for the readouts that align to the silhouette (empty = not kept)")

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
