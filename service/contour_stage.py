"""The contour stage of a pass: the photometric and the contour alignment in one optimisation.

The stage combines the two image alignments: the photometric alignment (``service.alignment``)
first, as the shipped readout runs it, then the contour alignment (``service.contour``) from its
result.  Which energy the contour alignment minimises is picked per object by the evidence, the
cells the flow confirms: where there are at least ``min_confirmed_cells`` (a textured object the
image shows), the photometric energy's local quadratic model (its Gauss-Newton Hessian and
gradient at the start, times ``photometric_weight``) joins the contour energy in one
optimisation, so the texture holds rotation and image position and the silhouette mostly adds
depth (the object's scale); where there are fewer (a flat-coloured or hidden object), the
silhouette decides alone: on flat objects the shading gives the photometric cost a confident but
uninformative minimum, and with it the contour stage refined 23.8 % of 143 held-out flat samples
to 0.1 d, without it 29.4 % (``research/probes/contour_probe.py``, docs/accuracy.md "Contour
alignment").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from service.alignment import AlignmentConfig, PhotometricAlignment, usable_pixels
from service.contour import (ContourAlignment, ContourConfig, ContourPrior, ContourResult, ObjectColours,
                             VisibilityEvidence, align_contour)
from service.contour_templates import ContourTemplates

if TYPE_CHECKING:
    from service.pipeline import PreparedObject


@dataclass(frozen=True)
class StageConfig:
    # the photometric model's weight in the contour energy (0: contour alone), for an object with at
    # least min_confirmed_cells confirmed cells (textured, visible) and for one with fewer (a flat one:
    # its shading gives the photometric cost a confident but uninformative minimum)
    photometric_weight: float = 1.0
    photometric_weight_unconfirmed: float = 0.0
    contour: ContourConfig = field(default_factory=ContourConfig)


class ContourStage:
    """One pass's contour stage on one prepared object (the module docstring)."""

    def __init__(self, config: StageConfig = StageConfig()) -> None:
        self.config = config

    def refine(self, p: PreparedObject, templates: ContourTemplates, start: np.ndarray,
               confirmed: np.ndarray | None) -> ContourResult:
        """The contour stage from ``start`` (4x4 T_co, the photometric alignment's result): its
        pose and how well the outline there explains the image (the score's contour features);
        ``confirmed`` (C,) the cells the image confirms (None: unknown)."""
        cfg = self.config
        cells = None if confirmed is None or confirmed.sum() < cfg.contour.min_confirmed_cells else confirmed
        weight = cfg.photometric_weight if cells is not None else cfg.photometric_weight_unconfirmed
        prior = self.photometric_prior(p, start, cells, weight) if weight > 0 else None
        colours = ObjectColours(p.render_rgb, p.mask, cfg.contour)
        return align_contour(templates, p.target_crop, p.K_crop, start, self.visibility(p, confirmed), prior,
                             cfg.contour, colours)

    def assess(self, p: PreparedObject, templates: ContourTemplates, pose: np.ndarray,
               confirmed: np.ndarray | None) -> ContourResult:
        """How well the outline at ``pose`` explains the image, as :meth:`refine` reports it for its
        result, without moving the pose (``ContourAlignment.assess``)."""
        colours = ObjectColours(p.render_rgb, p.mask, self.config.contour)
        alignment = ContourAlignment(templates, p.target_crop, p.K_crop, self.config.contour, colours)
        return alignment.assess(pose, self.visibility(p, confirmed))

    def visibility(self, p: PreparedObject, confirmed: np.ndarray | None) -> VisibilityEvidence | None:
        """Which outline points the flow's confirmed cells vouch for (None without them)."""
        if confirmed is None:
            return None
        return VisibilityEvidence(p.projector.coarse_mask, confirmed, p.target.initial_pose, p.K_crop,
                                  p.projector.stride, self.config.contour)

    def photometric_prior(self, p: PreparedObject, pose: np.ndarray, cells: np.ndarray | None,
                          weight: float) -> ContourPrior | None:
        """``weight`` times the photometric cost's quadratic model about ``pose``: the cost is r^T r,
        so its gradient is 2 J^T r and its Gauss-Newton Hessian 2 J^T J."""
        pixels = usable_pixels(p.projector, p.mask, p.render_rgb, cells, AlignmentConfig.max_pixels)
        if pixels is None or len(pixels.points) < AlignmentConfig.min_pixels:
            return None
        problem = PhotometricAlignment(pixels, p.K_crop, p.target_crop)
        residual, _, cache = problem.evaluate(pose)
        H, g = problem.normal_equations(pose, cache, residual)
        return ContourPrior(2.0 * weight * H, 2.0 * weight * g)
