"""Pose readouts: which pose a refinement step reports.

The network's pose head regresses the update from the flow; its depth converges slowly
(on synth-v1 at N = 4 the 256² model reaches ~60 % ADD-0.1d, and ~87 % with the true depth).
The step's intermediate flow f_inter, the network's estimate of where every rendered cell
lies in the target, gives with the render's back-projected points a set of 2D-3D
correspondences; a RANSAC PnP fit to them (the readout of flow-based refiners such as PFA) is
a second estimate of the same pose.  ``flow_pnp`` reports that fit, seeded with the head's
pose, from the second step on (after one step the flow is too coarse: 22.0 against 26.8 % at
N = 1), and falls back to the head's pose when the fit fails.  The head's pose still drives the
loop (the next step's query flow), as in training: feeding the fit back measured worse
(`research/probes/flow_pnp_probe.py`).  The model's manifest names its readout (``pose_readout``).

Where the object is partly hidden, the hidden cells' flow is the GMC's guess, consistent
enough with a rigid motion for RANSAC to keep it, but biased, so the fit inherits the head's
error there.  ``flow_pnp_visible`` fits only the cells that the image confirms: those whose
rendered pixels, moved by f_inter, land on target pixels of the same texture (zero-mean
normalised cross-correlation over the cell, all three channels, so the render's fixed
lighting against the scene's does not matter).  An occluder or a wrong flow breaks the
correlation; where too few cells pass (a textureless object, say) it fits every cell.  The
same confirmation scores every result, whatever the readout (``service.pipeline.object_score``).
``flow_pnp_visible_aligned`` then aligns that fit photometrically to the image on the same
cells (``service.alignment``): the flow reads the object's scale to about a pixel, the image
itself more finely.  ``flow_pnp_visible_aligned_contour`` adds the object's silhouette
(``service.contour_stage``): a region-based contour alignment in one optimisation with the
photometric one, which needs no texture.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import cv2
import numpy as np

from service import geometry as geo
from service.alignment import align_pose
from service.contour import ContourResult
from service.contour_stage import ContourStage

if TYPE_CHECKING:
    from service.pipeline import PreparedObject

# RANSAC inlier threshold as a share of the crop side: 4 px at 256², 2 px at 128² (one
# coarse cell is 8 px; f_inter's L1 error is ~5-6 px at 256²).
RANSAC_THRESHOLD_CROP_FRACTION = 1.0 / 64
MIN_CORRESPONDENCES = 6
FLOW_PNP_FIRST_STEP = 2  # 1-based: the first step whose pose flow_pnp reports
# a cell is confirmed (flow_pnp_visible fits it; every score counts it) above this correlation
VISIBLE_NCC_THRESHOLD = 0.7
MIN_VISIBLE_CELLS = 24  # fewer confirmed cells: fit every cell, as flow_pnp does
_REMAP_COLUMNS = 128  # cv2.remap wants maps under 32767 rows: sample M pixels as (M/128, 128)


def cell_render_target_ncc(projector: geo.CoarseFlowProjector, flow_inter: np.ndarray,
                           render_rgb: np.ndarray, target_crop: np.ndarray) -> np.ndarray:
    """(C,) for every rendered cell, in ``cell_correspondences`` order: the normalised
    cross-correlation between the cell's rendered pixels and the target crop sampled where
    ``flow_inter`` ((2, H/s, W/s), coarse pixels, bilinearly upsampled) moves them.  Each
    channel is centred on its own cell mean; the three channels share one normalisation.
    1 = the same texture, ~0 = unrelated (an occluder, the background, a wrong flow, or a
    cell without texture)."""
    size = render_rgb.shape[0]
    stride = projector.stride
    dense = cv2.resize(np.ascontiguousarray(flow_inter.transpose(1, 2, 0)) * stride, (size, size),
                       interpolation=cv2.INTER_LINEAR)  # (S, S, 2) crop pixels
    cols, rows = projector.pixels[:, 0].astype(np.intp), projector.pixels[:, 1].astype(np.intp)
    n = len(cols)
    pad = (-n) % _REMAP_COLUMNS
    as_map = lambda values: np.concatenate([values, np.zeros(pad, np.float32)]).reshape(-1, _REMAP_COLUMNS)
    map_x = as_map((cols + dense[rows, cols, 0]).astype(np.float32))
    map_y = as_map((rows + dense[rows, cols, 1]).astype(np.float32))
    seen = cv2.remap(target_crop.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)[:n].astype(np.float64)  # (M, 3)
    rendered = render_rgb[rows, cols].astype(np.float64)  # (M, 3)
    cells, cell = projector.count.size, projector.cell
    count = np.maximum(projector.count, 1)
    cell_sum = lambda values: np.bincount(cell, weights=values, minlength=cells)
    cross = render_energy = seen_energy = 0.0
    for ch in range(3):
        a = rendered[:, ch] - (cell_sum(rendered[:, ch]) / count)[cell]
        b = seen[:, ch] - (cell_sum(seen[:, ch]) / count)[cell]
        cross = cross + cell_sum(a * b)
        render_energy = render_energy + cell_sum(a * a)
        seen_energy = seen_energy + cell_sum(b * b)
    ncc = cross / (np.sqrt(render_energy * seen_energy) + 1e-6)
    return ncc[projector.count > 0]


def confirmed_cells(projector: geo.CoarseFlowProjector, flow_inter: np.ndarray, render_rgb: np.ndarray,
                    target_crop: np.ndarray) -> np.ndarray:
    """(C,) bool: the rendered cells that the image confirms (``cell_render_target_ncc`` above
    ``VISIBLE_NCC_THRESHOLD``)."""
    return cell_render_target_ncc(projector, flow_inter, render_rgb, target_crop) > VISIBLE_NCC_THRESHOLD


def cells_to_fit(confirmed: np.ndarray) -> np.ndarray | None:
    """``flow_pnp_visible``'s cells: the confirmed ones, or None (every cell) where fewer than
    ``MIN_VISIBLE_CELLS`` are."""
    return confirmed if confirmed.sum() >= MIN_VISIBLE_CELLS else None


def flow_pnp_pose(projector: geo.CoarseFlowProjector, flow_inter: np.ndarray, K_crop: np.ndarray,
                  head_pose: np.ndarray, crop_size: int, cells: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The pose whose projection best fits ``flow_inter`` ((2, H/s, W/s), coarse pixels) and the
    share of the cells fitted that it fits within the threshold; ``(head_pose, 0.0)`` when the fit
    fails.  RANSAC PnP seeded with ``head_pose`` (4x4 T_co), then Levenberg-Marquardt on the
    inliers.  ``cells`` ((C,) bool, ``cell_correspondences`` order) restricts the fit to those
    cells.  (A trimmed LM fit from the head's pose without RANSAC costs 6 instead of 22 ms per
    object here, but scored 63.2 against 64.3 % at N = 4.)"""
    points, targets = projector.cell_correspondences(flow_inter)
    if cells is not None:
        points, targets = points[cells], targets[cells]
    if len(points) < MIN_CORRESPONDENCES:
        return head_pose, 0.0
    rvec, _ = cv2.Rodrigues(head_pose[:3, :3])
    tvec = head_pose[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points, targets, K_crop, None, rvec, tvec, useExtrinsicGuess=True, iterationsCount=200,
        reprojectionError=RANSAC_THRESHOLD_CROP_FRACTION * crop_size, confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < MIN_CORRESPONDENCES:
        return head_pose, 0.0
    idx = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(points[idx], targets[idx], K_crop, None, rvec, tvec)
    if not np.isfinite(tvec).all() or tvec[2, 0] <= 1e-3:  # behind the camera: no pose
        return head_pose, 0.0
    return geo.make_pose(cv2.Rodrigues(rvec)[0], tvec[:, 0]), len(idx) / len(points)


# ----------------------------------------------------------------------------- the readouts


@dataclass(frozen=True)
class Reading:
    """What a readout reports for one object after one step."""

    pose: np.ndarray  # 4x4 T_co, before any alignment
    confirmed: np.ndarray | None = None  # (C,) bool: the cells the image confirms, where the readout needed them


class Readout:
    """Which pose a refinement step reports (the module docstring says why there are several).

    The pipeline calls :meth:`read` for every object after every step it reports (each step
    with a trace, else the last), then, where :meth:`aligns` says so, :meth:`align` on every
    object of the batch (timed as its own stage), then, where :meth:`contours` says so,
    :meth:`contour` (the "contour" stage; its objects carry their contour templates where
    ``needs_contour_templates``).  The head's pose drives the loop whatever the readout.  A new
    readout is one subclass registered with :func:`register` (here, above READOUTS, or in a
    module this one imports).
    """

    name: ClassVar[str]
    reports_head_pose: ClassVar[bool] = False  # True: the reported pose is the head's (its flow is known)
    needs_contour_templates: ClassVar[bool] = False  # True: prepare objects with their contour templates

    def read(self, p: PreparedObject, flow_inter: np.ndarray, head_pose: np.ndarray, step: int,
             last: bool) -> Reading:
        """The pose that step ``step`` (1-based; ``last``: the loop's last) reports for ``p``;
        ``flow_inter`` (2, S/s, S/s) is the step's intermediate flow, ``head_pose`` the pose head's."""
        raise NotImplementedError

    def aligns(self, step: int) -> bool:
        """Whether :meth:`align` refines step ``step``'s readings."""
        return False

    def align(self, p: PreparedObject, pose: np.ndarray, confirmed: np.ndarray | None) -> np.ndarray:
        """``pose`` refined against the image (only called where :meth:`aligns`)."""
        return pose

    def contours(self, step: int) -> bool:
        """Whether :meth:`contour` refines step ``step``'s (aligned) readings."""
        return False

    def contour(self, p: PreparedObject, pose: np.ndarray, confirmed: np.ndarray | None) -> ContourResult | None:
        """``pose`` refined against the object's silhouette, and how well the outline explains the
        image there (only called where :meth:`contours`); None: ``pose`` stays, unassessed."""
        return None


_REGISTERED: dict[str, type[Readout]] = {}


def register(readout: type[Readout]) -> type[Readout]:
    """Class decorator: makes ``readout`` available under its ``name`` (READOUTS, the manifest,
    ``--pose-readout``)."""
    _REGISTERED[readout.name] = readout
    return readout


@register
class HeadReadout(Readout):
    """The pose head's pose, as the network was trained."""

    name = "head"
    reports_head_pose = True

    def read(self, p, flow_inter, head_pose, step, last):
        return Reading(head_pose.copy())


@register
class FlowPnPReadout(Readout):
    """RANSAC PnP on every rendered cell's intermediate flow, from FLOW_PNP_FIRST_STEP on."""

    name = "flow_pnp"

    def read(self, p, flow_inter, head_pose, step, last):
        if step < FLOW_PNP_FIRST_STEP:
            return Reading(head_pose.copy())
        return Reading(self.fit(p, flow_inter, head_pose, None))

    @staticmethod
    def fit(p: PreparedObject, flow_inter: np.ndarray, head_pose: np.ndarray, cells: np.ndarray | None) -> np.ndarray:
        return flow_pnp_pose(p.projector, flow_inter, p.K_crop, head_pose, p.render_rgb.shape[0], cells)[0]


@register
class VisibleFlowPnPReadout(FlowPnPReadout):
    """:class:`FlowPnPReadout` on the cells the image confirms (every cell where too few are)."""

    name = "flow_pnp_visible"

    def read(self, p, flow_inter, head_pose, step, last):
        if step < FLOW_PNP_FIRST_STEP and not last:
            return Reading(head_pose.copy())
        # after the last step the score reuses the confirmed cells, even where the pose is the head's
        confirmed = confirmed_cells(p.projector, flow_inter, p.render_rgb, p.target_crop)
        if step < FLOW_PNP_FIRST_STEP:
            return Reading(head_pose.copy(), confirmed)
        return Reading(self.fit(p, flow_inter, head_pose, cells_to_fit(confirmed)), confirmed)


@register
class AlignedVisibleFlowPnPReadout(VisibleFlowPnPReadout):
    """:class:`VisibleFlowPnPReadout`, then aligned photometrically on the same cells (service.alignment)."""

    name = "flow_pnp_visible_aligned"

    def aligns(self, step):
        return step >= FLOW_PNP_FIRST_STEP

    def align(self, p, pose, confirmed):
        return align_pose(p.projector, p.mask, p.render_rgb, p.target_crop, p.K_crop, pose, cells_to_fit(confirmed))


@register
class ContourAlignedVisibleFlowPnPReadout(AlignedVisibleFlowPnPReadout):
    """:class:`AlignedVisibleFlowPnPReadout`, then the contour stage (service.contour_stage) on the
    object's silhouette; an object without contour templates keeps the aligned pose."""

    name = "flow_pnp_visible_aligned_contour"
    needs_contour_templates = True
    stage = ContourStage()

    def contours(self, step):
        return self.aligns(step)

    def contour(self, p, pose, confirmed):
        if p.contour_templates is None:
            return None
        return self.stage.refine(p, p.contour_templates, pose, confirmed)


READOUTS = tuple(_REGISTERED)  # every readout's name, in registration order


def check_readout(name: str) -> str:
    """``name`` if it is one of READOUTS (else ValueError)."""
    if name not in _REGISTERED:
        raise ValueError(f"pose readout {name!r}: expected one of {', '.join(_REGISTERED)}")
    return name


def make_readout(name: str) -> Readout:
    """The readout registered as ``name`` (ValueError for an unknown one)."""
    return _REGISTERED[check_readout(name)]()
