"""Where a benchmark's meshes and symmetries come from (procedural shapes rebuilt from their seed,
or a BOP models folder), the catalog view of them that the pipeline renders from, and VSD."""

from __future__ import annotations

from functools import lru_cache
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

from model_export.evaluation.config import EvalConfig
from model_export.evaluation.shards import shard_symmetries
from model_export.shapes import ShapeCache
from model_export.synth_v2 import make_generated_object
from service import metrics
from service.catalog import ObjectCatalog
from service.rendering import Renderer, SceneItem

VSD_DELTA_M = 0.015  # BOP19's visibility tolerance


class ProceduralObjects:
    """Objects of synthetic sets: the mesh rebuilt from its seed (deterministic), no symmetries."""

    def __init__(self, max_meshes: int = 64) -> None:
        self.shapes = ShapeCache(max_meshes)

    def mesh(self, object_id: int) -> object:
        return self.shapes.get(object_id)

    def symmetries(self, object_id: int) -> list[np.ndarray]:
        return [np.eye(4)]


class GeneratedObjects:
    """Objects of generator-v2 sets: the textured mesh and its symmetries rebuilt from the
    object seed the shards store as ``shape_seed`` (``synth_v2.make_generated_object``)."""

    def __init__(self, max_objects: int = 64) -> None:
        self._object = lru_cache(maxsize=max_objects)(make_generated_object)

    def mesh(self, object_id: int) -> object:
        return self._object(int(object_id)).mesh

    def symmetries(self, object_id: int) -> list[np.ndarray]:
        return shard_symmetries(self._object(int(object_id)).symmetries)


class CatalogObjects:
    """Objects of BOP sets: the dataset's models folder, symmetries at bop_toolkit's step."""

    def __init__(self, models_dir: str) -> None:
        self.catalog = ObjectCatalog(models_dir)

    def mesh(self, object_id: int) -> object:
        return self.catalog.get(str(object_id)).mesh

    def symmetries(self, object_id: int) -> list[np.ndarray]:
        return list(self.catalog.get(str(object_id)).symmetries)


class BenchmarkObjects:
    """The pipeline's catalog interface (``get(object_id)``) over a benchmark's objects: the mesh
    from the object source, the crop points from the benchmark's samples."""

    def __init__(self, objects: "ProceduralObjects | GeneratedObjects | CatalogObjects") -> None:
        self.objects = objects
        self._models: dict[str, SimpleNamespace] = {}

    def register(self, object_id: int, points: np.ndarray, diameter: float, symmetric: bool = False) -> str:
        key = str(object_id)
        if key not in self._models:
            mesh = self.objects.mesh(object_id)
            lo, hi = mesh.bounds
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            self._models[key] = SimpleNamespace(mesh=mesh, points=points, bbox_corners=corners, derived={},
                                                info=SimpleNamespace(diameter=float(diameter), symmetric=symmetric))
        return key

    def get(self, object_id: str) -> SimpleNamespace:
        return self._models[object_id]

    def derived(self, object_id: str, name: str, build: Callable[[SimpleNamespace], Any]) -> Any:
        """``build(model)`` once per object, as ``ObjectCatalog.derived`` (unbounded: a benchmark's objects)."""
        model = self._models[object_id]
        if name not in model.derived:
            model.derived[name] = build(model)
        return model.derived[name]


class VsdScorer:
    """VSD of poses against a sample's scene depth (BOP19: delta 15 mm, tau 0.05-0.5 d), from
    depth renders of the object at the estimated and the true pose in the full image."""

    def __init__(self, objects: ProceduralObjects | GeneratedObjects | CatalogObjects, width: int, height: int) -> None:
        self.objects = objects
        self.renderer = Renderer(width, height)

    def _depth(self, object_id: int, pose: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        item = SceneItem(object_id, self.objects.mesh(object_id), pose)
        return self.renderer.render([item], K, *size, depth_only=True).depth

    def errors(self, object_id: int, poses: list[np.ndarray], pose_gt: np.ndarray, K: np.ndarray,
               scene_depth: np.ndarray, diameter: float) -> np.ndarray:
        """(len(poses), len(BOP_VSD_TAUS)) VSD errors; ``scene_depth`` in metres (0 = none)."""
        size = scene_depth.shape[::-1]  # (width, height): sets may mix image sizes (synth-v2 does)
        depth_gt = self._depth(object_id, pose_gt, K, size)
        taus = [t * diameter for t in metrics.BOP_VSD_TAUS]
        return np.array([metrics.vsd(self._depth(object_id, pose, K, size), depth_gt, scene_depth, VSD_DELTA_M, taus, K=K)
                         for pose in poses])

    def close(self) -> None:
        self.renderer.close()


def object_source(cfg: EvalConfig,
                  data: dict[str, np.ndarray]) -> ProceduralObjects | GeneratedObjects | CatalogObjects | None:
    """Where meshes and symmetries come from: ``--meshes`` if given, procedural shapes for
    synthetic sets, none for BOP sets without ``--meshes`` (no VSD then)."""
    if cfg.meshes:
        return CatalogObjects(cfg.meshes)
    if "bop_obj_id" in data:
        return None
    return synthetic_objects(data)


def synthetic_objects(data: dict[str, np.ndarray]) -> ProceduralObjects | GeneratedObjects:
    """The meshes of a synthetic set's shapes, rebuilt from the seeds its shards store: generator
    v2's objects where the shards say they are its (a ``generator`` field), v1's procedural shapes
    otherwise."""
    return GeneratedObjects() if "generator" in data else ProceduralObjects()
