"""Contour templates of a benchmark's objects (``service.contour_templates``), for the readouts
that need them (``Readout.needs_contour_templates``) when the evaluation runs the loop on the
benchmark's stored crops and renders instead of the service's catalog."""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path

from service.contour_templates import (TEMPLATE_IMAGE_PX, TEMPLATE_RENDER_PX, VIEW_SUBDIVISIONS, ContourTemplates,
                                       mesh_templates, renderer_depth)
from service.rendering import Renderer
from service.template_cache import read_templates, write_templates


class BenchmarkTemplates:
    """Each object's templates, built on first use with a renderer of their own; the last
    ``max_objects`` are kept, and with ``folder`` also written there as .npz files and read back
    on later runs (the probes rerun the same objects)."""

    def __init__(self, objects, folder: str = "", max_objects: int = 64, subdivisions: int = VIEW_SUBDIVISIONS) -> None:
        self.objects = objects  # ProceduralObjects | GeneratedObjects | CatalogObjects: .mesh(object_id)
        self.folder = Path(folder) if folder else None
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
        self.max_objects = max_objects
        self.subdivisions = subdivisions
        self.build_seconds: list[float] = []
        self._cache: OrderedDict[int, ContourTemplates] = OrderedDict()
        self._renderer: Renderer | None = None

    def get(self, object_id: int) -> ContourTemplates:
        if object_id in self._cache:
            self._cache.move_to_end(object_id)
            return self._cache[object_id]
        path = self.folder / f"{object_id}-s{self.subdivisions}-{TEMPLATE_IMAGE_PX}px-tiled.npz" if self.folder else None
        if path is not None and path.exists():
            templates = read_templates(path)
        else:
            if self._renderer is None:
                self._renderer = Renderer(TEMPLATE_RENDER_PX, TEMPLATE_RENDER_PX)
            mesh = self.objects.mesh(object_id)
            started = time.perf_counter()
            templates = mesh_templates(mesh, renderer_depth(self._renderer, ("templates", object_id), mesh),
                                       self.subdivisions)
            self.build_seconds.append(time.perf_counter() - started)
            if path is not None:
                write_templates(path, templates)
        self._cache[object_id] = templates
        while len(self._cache) > self.max_objects:
            self._cache.popitem(last=False)
        return templates

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
