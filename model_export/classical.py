"""The classical render-and-compare baseline on benchmark shards (``gmflow eval --method classical``).

The refiner itself (DIS optical flow + RANSAC PnP, OpenCV only) is :mod:`service.classical`,
which the service also runs as its optional polish after GMFlow; this module adapts it to the
shards that ``model_export.evaluation`` reads.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from model_export.evaluation.shards import ShardArrays
from model_export.shapes import ShapeCache
from service.classical import ClassicalConfig, ClassicalRefiner, RigidObject
from service.rendering import Renderer
from service.scenes import HEIGHT, WIDTH


class ShardClassicalRefiner:
    """The classical baseline on benchmark shards (a ``model_export.evaluation.refiners.BatchRefiner``).

    Shards hold each sample's full camera ``image`` (written for ``synth-v1``), ``K``,
    ``pose_init``, ``points``, ``diameter`` and ``shape_seed``; the mesh is rebuilt from its seed
    (:func:`model_export.shapes.make_shape`, deterministic).  :meth:`attach` gets the loaded
    benchmark (with ``_shards``, the shard paths in order) so that the images, too large to
    keep all in memory, are read one shard at a time.  The renderer is made on first use, in
    the calling thread.
    """

    def __init__(self, config: ClassicalConfig | None = None, max_meshes: int = 64, objects: Any = None) -> None:
        self.config = config or ClassicalConfig()
        self.max_meshes = max_meshes
        # the benchmark's object source (``mesh(id)``: generator-v2 objects, a BOP models folder);
        # None = v1 shapes rebuilt from their seed
        self.objects = objects
        self._refiner: ClassicalRefiner | None = None
        self._shapes: ShapeCache | None = None
        self._images = ShardArrays("the classical baseline")

    def attach(self, data: dict[str, np.ndarray]) -> None:
        self._images.attach(data)

    def refine(self, batch: dict[str, np.ndarray], iterations: int) -> tuple[list[np.ndarray], np.ndarray]:
        """Poses after each of ``iterations`` steps, each (B, 4, 4), and scores (B,): the final
        render/image alignment (masked NCC, higher is better)."""
        refiner = self._get_refiner()
        traces, scores = [], []
        for j, index in enumerate(batch["index"]):
            obj = RigidObject(key=int(batch["shape_seed"][j]), mesh=self._mesh(int(batch["shape_seed"][j])),
                              points=batch["points"][j].astype(np.float64), diameter=float(batch["diameter"][j]))
            _, info = refiner.refine_object(self._images[int(index)], batch["K"][j].astype(np.float64), obj,
                                            batch["pose_init"][j].astype(np.float64), iterations)
            traces.append(info.trace)
            scores.append(info.final_alignment)
        poses = [np.stack([trace[k] for trace in traces]) for k in range(iterations)]
        return poses, np.array(scores)

    def _get_refiner(self) -> ClassicalRefiner:
        if self._refiner is None:
            self._refiner = ClassicalRefiner(None, Renderer(WIDTH, HEIGHT, max_meshes=self.max_meshes),
                                             config=self.config)
        return self._refiner

    def _mesh(self, shape_seed: int) -> Any:
        if self.objects is not None:
            return self.objects.mesh(shape_seed)
        if self._shapes is None:
            self._shapes = ShapeCache(self.max_meshes)
        return self._shapes.get(shape_seed)

    def close(self) -> None:
        if self._refiner is not None:
            self._refiner.renderer.close()
            self._refiner = None
