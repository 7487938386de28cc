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

import cv2
import numpy as np

from service.alignment import AlignmentConfig, PhotometricAlignment, usable_pixels
from service.contour import ContourAlignment, ContourConfig, ContourPrior, ObjectColours, VisibilityEvidence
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
    # several starts for a flat-coloured object (its render's chromaticity varies by less than
    # flat_chroma_std, and fewer than flat_textured_share of its cells show grey-level texture): the
    # network leaves its rotation ~20 degrees off, so the start and the start turned by
    # +- start_turn_deg about each camera axis are aligned over the coarse scales, and the one whose
    # outline explains its lines best goes on to the finest (0: the start alone)
    start_turn_deg: float = 18.0
    flat_chroma_std: float = 0.01
    flat_textured_share: float = 0.5
    contour: ContourConfig = field(default_factory=ContourConfig)


class ContourStage:
    """One pass's contour stage on one prepared object (the module docstring)."""

    def __init__(self, config: StageConfig = StageConfig()) -> None:
        self.config = config

    def refine(self, p: PreparedObject, templates: ContourTemplates, start: np.ndarray,
               confirmed: np.ndarray | None) -> np.ndarray:
        """The pose after the contour stage from ``start`` (4x4 T_co, the photometric alignment's
        result); ``confirmed`` (C,) the cells the image confirms (None: unknown)."""
        cfg = self.config
        cells = None if confirmed is None or confirmed.sum() < cfg.contour.min_confirmed_cells else confirmed
        weight = cfg.photometric_weight if cells is not None else cfg.photometric_weight_unconfirmed
        prior = self.photometric_prior(p, start, cells, weight) if weight > 0 else None
        visibility = None
        if confirmed is not None:
            visibility = VisibilityEvidence(p.projector.coarse_mask, confirmed, p.target.initial_pose, p.K_crop,
                                            p.projector.stride, cfg.contour)
        colours = ObjectColours(p.render_rgb, p.mask, cfg.contour)
        alignment = ContourAlignment(templates, p.target_crop, p.K_crop, cfg.contour, colours)
        if (prior is None and cfg.start_turn_deg > 0 and len(cfg.contour.scales) > 1
                and looks_one_colour(p.render_rgb, p.mask, cfg.flat_chroma_std, cfg.flat_textured_share)):
            return self.best_of_starts(alignment, templates, start, visibility)
        return alignment.solve(start, visibility, prior).pose

    def best_of_starts(self, alignment: ContourAlignment, templates: ContourTemplates, start: np.ndarray,
                       visibility: VisibilityEvidence | None) -> np.ndarray:
        """:attr:`StageConfig.start_turn_deg`'s starts over the coarse scales, the best-fitting one
        (:attr:`ContourResult.fit`, the mean contour log-likelihood at its outline) on to the
        finest; ``start`` where none moved."""
        coarse, finest = self.config.contour.scales[:-1], self.config.contour.scales[-1:]
        best, best_fit = None, -np.inf
        for turned in turned_starts(start, templates.centre.astype(np.float64), self.config.start_turn_deg):
            result = alignment.solve(turned, visibility, scales=coarse)
            if result.moved and result.fit > best_fit:
                best, best_fit = (result.pose, turned), result.fit
        if best is None:
            return start
        pose, turned = best
        return alignment.solve(pose, visibility, scales=finest, start=turned).pose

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


_TEXTURE_CELL_PX = 8  # looks_one_colour's cells
_TEXTURE_CELL_STD = 4.0  # grey levels (0-255): a cell varying less is flat (shading varies less over 8 px)


def looks_one_colour(render_rgb: np.ndarray, mask: np.ndarray, max_chroma_std: float, max_textured_share: float) -> bool:
    """Whether the rendered object (``render_rgb`` (S, S, 3) uint8 where ``mask`` (S, S)) is one
    colour: its chromaticity (r, g, b over their sum) varies by less than ``max_chroma_std`` per
    channel, and fewer than ``max_textured_share`` of its whole 8 x 8 px cells vary in grey level
    (a grey print on a white box has one chromaticity, and its cells vary)."""
    colours = render_rgb[mask].astype(np.float64) + 1.0
    if len(colours) == 0:
        return False
    chroma = colours / colours.sum(axis=1, keepdims=True)
    if chroma.std(axis=0).max() >= max_chroma_std:
        return False
    c = _TEXTURE_CELL_PX
    side = mask.shape[0] // c
    cells = lambda image: image[:side * c, :side * c].reshape(side, c, side, c).swapaxes(1, 2).reshape(side, side, -1)
    whole = cells(mask).all(axis=2)  # (side, side) cells inside the object
    if not whole.any():
        return True
    grey = cells(render_rgb.astype(np.float64).mean(axis=2))[whole]  # (cells, c * c)
    return float((grey.std(axis=1) > _TEXTURE_CELL_STD).mean()) < max_textured_share


def turned_starts(pose: np.ndarray, centre: np.ndarray, degrees: float) -> list[np.ndarray]:
    """``pose`` (4x4 T_co) and the six poses turned from it by +- ``degrees`` about the camera's x,
    y and z axes through the object's ``centre`` (object frame): R becomes A R, and the centre
    stays where it was seen (t becomes t + R c - A R c)."""
    out = [pose]
    R, t = pose[:3, :3], pose[:3, 3]
    for axis in np.eye(3):
        for sign in (1.0, -1.0):
            A = cv2.Rodrigues(axis * sign * np.radians(degrees))[0]
            turned = pose.copy()
            turned[:3, :3] = A @ R
            turned[:3, 3] = t + R @ centre - A @ R @ centre
            out.append(turned)
    return out
