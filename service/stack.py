"""The refinement stack a :class:`~service.config.ServerConfig` describes: the ONNX model, the
object catalog and the pipeline with its renderer pools.

``gmflow serve`` and ``gmflow bench ratio``'s in-process side build it here, so that the
in-process figure measures the very pipeline the server runs (same readout, polish, cache
bound and batching), not a look-alike."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from service.batching import BatchingConfig
from service.catalog import ObjectCatalog
from service.config import ServerConfig
from service.model import OnnxRefinerModel
from service.pipeline import PassPolicy, RefinementPipeline
from service.rendering import RendererPool
from service.template_cache import TemplateCache


@dataclass
class RefinementStack:
    model: OnnxRefinerModel
    catalog: ObjectCatalog
    pipeline: RefinementPipeline

    @classmethod
    def build(cls, cfg: ServerConfig,
              observe_batch: Callable[[int, int], None] = lambda objects, calls: None) -> RefinementStack:
        """Load the model and the catalog (meshes load on first use); GL contexts are made on
        a pool's first use, so building costs no render."""
        model = OnnxRefinerModel(cfg.model, cfg.ort_threads, cfg.providers)
        catalog = ObjectCatalog(cfg.objects, max_cache_bytes=cfg.mesh_cache_mb * 2**20)
        size = model.spec.input_size
        try:
            template_cache = TemplateCache(cfg.template_cache or None)
        except ValueError as exc:
            raise ValueError(f"--template-cache: {exc}") from None
        # the pipeline makes its polish and contour-template pools itself (their own sizes)
        pipeline = RefinementPipeline(model, catalog, RendererPool(size, size),
                                      pose_readout=cfg.pose_readout or None,
                                      batching=BatchingConfig(cfg.max_batch, cfg.max_batch_delay_ms / 1e3),
                                      observe_batch=observe_batch,
                                      template_cache=template_cache,
                                      passes=PassPolicy(cfg.pass_answer, cfg.pass_stop_score))
        return cls(model, catalog, pipeline)

    @property
    def renderer_pools(self) -> tuple[RendererPool, ...]:
        return self.pipeline.renderers, self.pipeline.polish_renderers, self.pipeline.template_renderers

    @property
    def renderer_count(self) -> int:
        """GL contexts made so far, all pools together (bounded by the threads that render)."""
        return sum(pool.count for pool in self.renderer_pools)

    def close(self) -> None:
        self.pipeline.close()
        for pool in self.renderer_pools:
            pool.close()
