"""The serving runtime needs no PyTorch: in a fresh interpreter where ``import torch`` fails,
every ``service`` module imports and a real refinement runs through ``RefinementPipeline``.

The child process puts an import blocker first on ``sys.meta_path`` (no sitecustomize, no
second venv needed): any attempt to import ``torch`` or a submodule raises ImportError and is
recorded together with the module that attempted it, so even a guarded ``try: import torch``
anywhere on the serving path shows up."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from tests.support import DEMO_OBJECTS, REPO_ROOT, model_dir

CHILD = r'''
import importlib, importlib.abc, json, pkgutil, sys

attempts = []


class BlockTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            frame = sys._getframe(1)
            while frame is not None and frame.f_globals.get("__name__", "").startswith(("importlib", "_frozen")):
                frame = frame.f_back
            attempts.append([name, frame.f_globals.get("__name__") if frame is not None else None])
            raise ImportError(f"{name} is blocked in this test")
        return None


sys.meta_path.insert(0, BlockTorch())
try:
    import torch  # noqa: F401
    blocked = False
except ImportError:
    blocked = True
attempts.clear()  # that one was ours

import numpy as np
import service

modules = sorted(f"service.{m.name}" for m in pkgutil.iter_modules(service.__path__))
for name in modules:
    importlib.import_module(name)

from service.catalog import ObjectCatalog
from service.model import OnnxRefinerModel
from service.pipeline import RefinementPipeline, RefineOptions, RefineTarget
from service.rendering import Renderer, RendererPool
from service.scenes import make_scene

model_dir, objects_dir = sys.argv[1], sys.argv[2]
catalog = ObjectCatalog(objects_dir)
model = OnnxRefinerModel(model_dir, intra_op_threads=1)
model.warmup()
renderers = RendererPool(model.spec.input_size, model.spec.input_size)
with Renderer(640, 480) as renderer:
    scene = make_scene(catalog, renderer, np.random.default_rng(0), object_ids=["1", "2"])
pipeline = RefinementPipeline(model, catalog, renderers)
targets = [RefineTarget(oid, pose) for oid, pose in zip(scene.object_ids, scene.poses_init)]
results, times, ran = pipeline.refine(scene.image, scene.K, targets, RefineOptions(4, return_trace=True))
renderers.close()
print(json.dumps({
    "blocked": blocked,
    "modules": modules,
    "attempts": attempts,
    "loaded": sorted(k for k, v in sys.modules.items() if v is not None and k.split(".")[0] == "torch"),
    "iterations": ran,
    "poses": [r.pose.tolist() for r in results],
    "trace_lengths": [len(r.trace) for r in results],
    "scores": [r.score for r in results],
    "times_ms": times.ms,
}))
'''


def test_runtime_imports_and_refines_with_torch_blocked():
    proc = subprocess.run([sys.executable, "-c", CHILD, str(model_dir()), str(DEMO_OBJECTS)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["blocked"], "the blocker did not stop `import torch`: the test proves nothing"
    assert report["attempts"] == [], f"the runtime tried to import torch: {report['attempts']}"
    assert report["loaded"] == []
    assert {"service.server", "service.pipeline", "service.model", "service.servicer", "service.cli"} <= \
        set(report["modules"])
    assert report["iterations"] == 4 and report["trace_lengths"] == [4, 4]
    for pose in map(np.asarray, report["poses"]):
        assert pose.shape == (4, 4) and np.isfinite(pose).all() and pose[2, 3] > 0
    assert all(0.0 <= s <= 1.0 for s in report["scores"])
    for stage in ("crop", "render", "encode", "step", "project"):
        assert report["times_ms"][stage] > 0, stage
