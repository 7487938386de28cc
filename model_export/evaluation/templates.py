"""Contour templates of a benchmark's objects (``service.contour_templates``), for the readouts
that need them (``Readout.needs_contour_templates``) when the evaluation runs the loop on the
benchmark's stored crops and renders instead of the service's catalog."""

from __future__ import annotations

import time
from collections import OrderedDict

from service.contour_templates import TEMPLATE_RENDER_PX, VIEW_SUBDIVISIONS, ContourTemplates, mesh_templates, renderer_depth
from service.rendering import Renderer
from service.template_cache import TemplateCache


class BenchmarkTemplates:
    """Each object's templates, built on first use with a renderer of their own; the last
    ``max_objects`` are kept in memory, and with ``folder`` also on disk as the server keeps them
    (``service.template_cache``: one file per mesh geometry, so a folder shared by benchmarks, the
    probes and ``gmflow serve --template-cache`` builds each shape once, and an edited generator
    never meets stale files)."""

    def __init__(self, objects, folder: str = "", max_objects: int = 64, subdivisions: int = VIEW_SUBDIVISIONS) -> None:
        self.objects = objects  # ProceduralObjects | GeneratedObjects | CatalogObjects: .mesh(object_id)
        self.disk = TemplateCache(folder or None, subdivisions)
        self.max_objects = max_objects
        self.build_seconds: list[float] = []
        self._cache: OrderedDict[int, ContourTemplates] = OrderedDict()
        self._renderer: Renderer | None = None

    def get(self, object_id: int) -> ContourTemplates:
        if object_id in self._cache:
            self._cache.move_to_end(object_id)
            return self._cache[object_id]
        mesh = self.objects.mesh(object_id)  # the evaluation renders it anyway (its object source caches it)
        templates = self.disk.get(mesh, lambda: self._build(object_id, mesh))
        self._cache[object_id] = templates
        while len(self._cache) > self.max_objects:
            self._cache.popitem(last=False)
        return templates

    def _build(self, object_id: int, mesh: object) -> ContourTemplates:
        if self._renderer is None:
            self._renderer = Renderer(TEMPLATE_RENDER_PX, TEMPLATE_RENDER_PX)
        started = time.perf_counter()
        templates = mesh_templates(mesh, renderer_depth(self._renderer, ("templates", object_id), mesh),
                                   self.disk.subdivisions)
        self.build_seconds.append(time.perf_counter() - started)
        return templates

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
