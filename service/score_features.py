"""What the score stage measures about one refined object: a fixed, named feature vector.

Every feature comes from what the loop already holds (the render at the start pose, its
points, the target crop, the network's last intermediate flow, the head's and the readout's
poses, the confirmed cells) plus two cheap photometric checks on the same render: the
per-cell colour correlation between render and target where the returned pose and where the
start pose put the rendered pixels.  Nothing renders again.  The calibrated score
(:mod:`service.calibration`) combines them; ``model_export.calibrate`` records them to fit it.

Why these: a pose that converged on a visible object has many cells the image confirms, a
flow that agrees with the pose, rendered pixels that correlate with the target at the pose,
a head and a readout that agree and a last step that hardly moved; a refinement that lost
the object fails some of these, and a textureless or small object makes the photometric ones
uninformative, which the texture and size features let the model know.  Whether the object
has symmetries (the catalog's) is a feature too: such an object's pose counts as correct by
ADD-S, which forgives what the image cannot tell apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from service import geometry as geo
from service.contour import ContourResult
from service.readout import VISIBLE_NCC_THRESHOLD

if TYPE_CHECKING:
    from service.pipeline import PreparedObject

MAX_EVIDENCE_PIXELS = 800  # rendered pixels the photometric checks sample (evenly)
MIN_CELL_PIXELS = 4  # a cell with fewer sampled pixels takes no part in the photometric checks
MOTION_POINTS = 128  # object points that measure how far one pose is from another, in crop pixels
MAX_SILHOUETTE_POINTS = 1200  # rendered points splatted for the outline at a pose
TEXTURED_CELL_STD = 4.0  # a rendered cell whose grey values vary less than this (0-255) is flat
MAX_PIXELS_FEATURE = 200.0  # pixel distances are capped here (a pose far outside the crop)
_REMAP_COLUMNS = 128  # cv2.remap wants maps under 32767 rows

FEATURE_NAMES = (
    "confirmed_share",  # share of rendered cells the image confirms (service.readout.confirmed_cells)
    "confirmed_cells_log",  # log1p of their number
    "consistency_log",  # log1p of the mean |f_inter - flow of the returned pose| over the confirmed cells (px)
    "consistency_score",  # the former score: exp(-consistency / 2 px) x confirmed share
    "flow_agreement_log",  # log1p of the median |f_inter - flow of the returned pose| over every cell (px)
    "initial_flow_log",  # log1p of the mean |f_inter| over the confirmed cells: the flow's distance from the start pose
    "photo_share",  # share of rendered cells correlating (NCC > 0.7) with the target at the returned pose
    "photo_ncc",  # their mean NCC
    "photo_share_initial",  # the same at the start pose
    "photo_ncc_initial",
    "photo_share_gain",  # photo_share - photo_share_initial
    "cells_log",  # log of the rendered cells: the object's size in the crop
    "mask_share",  # rendered pixels / crop pixels
    "textured_share",  # share of rendered cells that are not flat
    "head_gap_log",  # log1p of the mean point distance (crop px) between the head's and the returned pose
    "last_step_log",  # log1p of how far the head's pose moved in the last step (crop px)
    "correction_log",  # log1p of the mean point distance (crop px) between the start and the returned pose
    "depth_change",  # |log(z returned / z start)|
    "rotation_change",  # angle between the start's and the returned rotation, in units of 45 deg
    "edge_support",  # SilhouetteEvidence.support at the returned pose
    "edge_shift_peak",  # edge_support minus its mean with the outline shifted 2 px (up, down, left, right)
    "symmetric",  # 1 for an object with symmetries (the catalog's): its poses count as correct by ADD-S
    # max(textured_share - photo_share, 0): texture the render shows that the image does not (a
    # textured object without photometric support is not there, however still the flow was)
    "textured_unconfirmed",
    # the contour stage's outcome at the returned pose (all 0 where the readout has no contour stage):
    # how well a contour exactly at the outline explains the lines' colours (nats per line), how much
    # better the best location along each line does (a gap: the outline is off the image's contour),
    # the share of lines whose contour lies within a segment of the outline, the share of the
    # outline's lines it could use (the rest hidden, off the crop or without a contour), how far it
    # moved the photometric alignment's pose (crop px), and whether the returned pose goes
    # unassessed by it: the stage kept its start (refused its result) or did not run
    "contour_fit",
    "contour_fit_gap",
    "contour_centred",
    "contour_line_share",
    "contour_shift_log",
    "contour_kept",
)

# The features that measure the start pose or the way from it.  The score of a returned pose
# leaves them out: training starts are 15-45 degrees off, a tracked frame's start is nearly
# right, and the returned pose's evidence should not depend on where the refinement began.
START_FEATURES = ("initial_flow_log", "photo_share_initial", "photo_ncc_initial", "photo_share_gain",
                  "correction_log", "depth_change", "rotation_change")
POSE_FEATURES = tuple(name for name in FEATURE_NAMES if name not in START_FEATURES)


@dataclass(frozen=True)
class ScoreInputs:
    """What the score stage holds for one object after the loop."""

    prepared: PreparedObject
    pose: np.ndarray  # 4x4 T_co the readout returns
    head_pose: np.ndarray  # the pose head's after the last step
    previous_head_pose: np.ndarray  # the pose head's before the last step
    flow_inter: np.ndarray  # (2, S/s, S/s) the last step's intermediate flow, coarse pixels
    confirmed: np.ndarray  # (C,) bool, cell_correspondences order
    pose_flow: np.ndarray  # (S/s, S/s, 2) coarse flow the returned pose induces
    consistency_px: float  # the former score's consistency (service.pipeline.confirmed_score)
    consistency_score: float  # the former score
    symmetric: bool = False  # the object has symmetries (RefineTarget.symmetric)
    initial_consistency_score: float = 0.0  # the former score of the start pose (its flow is zero)
    contour: ContourResult | None = None  # the contour stage's outcome, where the readout ran it


class PhotometricEvidence:
    """Per-cell zero-mean NCC between the render's pixels and the target crop sampled where a
    pose puts them (the render's points moved by that pose), on one render: for the start pose
    that is the render against the crop as they are.  Colours are centred per cell and channel
    and normalised over the cell's three channels, as the readout's confirmation does, so the
    render's fixed lighting against the scene's does not matter."""

    def __init__(self, p: PreparedObject, max_pixels: int = MAX_EVIDENCE_PIXELS) -> None:
        projector = p.projector
        idx = np.arange(len(projector.points))[:: max(1, int(np.ceil(len(projector.points) / max_pixels)))]
        idx = idx[np.argsort(projector.cell[idx], kind="stable")]  # group by cell
        cell = projector.cell[idx]
        starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]]) if len(idx) else np.zeros(0, np.intp)
        count = np.diff(np.r_[starts, len(idx)])
        keep_cell = count >= MIN_CELL_PIXELS
        keep = np.repeat(keep_cell, count)
        idx, cell = idx[keep], cell[keep]
        self.count = count[keep_cell]
        self.starts = np.r_[0, np.cumsum(self.count)[:-1]].astype(np.intp) if len(self.count) else self.count
        self.points_h = np.concatenate([projector.points[idx], np.ones((len(idx), 1))], axis=1)
        self.K = p.K_crop
        self.target = p.target_crop.astype(np.float32)
        cols, rows = projector.pixels[idx, 0].astype(np.intp), projector.pixels[idx, 1].astype(np.intp)
        render = p.render_rgb[rows, cols].astype(np.float64)
        self._at_start = p.target_crop[rows, cols].astype(np.float64)  # where the start pose puts the pixels
        self.render_hat, norm = self._unit(render)
        # each used cell's rendered colour spread (grey-level std over its pixels and channels)
        self.render_std = norm / np.sqrt(3.0 * np.maximum(self.count, 1)) if self.cells else norm
        self._map = np.zeros((len(idx) + (-len(idx)) % _REMAP_COLUMNS, 2), np.float32)

    @property
    def cells(self) -> int:
        return len(self.count)

    def textured_share(self) -> float:
        """Share of the used cells whose rendered grey levels vary by more than TEXTURED_CELL_STD."""
        return float((self.render_std > TEXTURED_CELL_STD).mean()) if self.cells else 0.0

    def _unit(self, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) centred per cell and channel, unit norm per cell; and (cells,) the norms."""
        if not self.cells:
            return colours, np.zeros(0)
        sums = np.add.reduceat(colours, self.starts, axis=0)
        centred = colours - np.repeat(sums / self.count[:, None], self.count, axis=0)
        norm = np.sqrt(np.add.reduceat((centred * centred).sum(axis=1), self.starts))
        return centred / np.repeat(norm + 1e-6, self.count)[:, None], norm

    def cell_ncc_at_start(self) -> np.ndarray:
        """:meth:`cell_ncc` at the start pose, the render's own: the crop's pixels as they are."""
        if not self.cells:
            return np.zeros(0)
        return np.add.reduceat((self._unit(self._at_start)[0] * self.render_hat).sum(axis=1), self.starts)

    def cell_ncc(self, pose: np.ndarray) -> np.ndarray:
        """(cells,) NCC per cell at ``pose`` (empty where the render has no usable cell)."""
        if not self.cells:
            return np.zeros(0)
        uvw = self.points_h @ (self.K @ pose[:3]).T
        z = np.where(np.abs(uvw[:, 2:3]) < 1e-9, 1e-9, uvw[:, 2:3])
        m = len(uvw)
        self._map[:m] = uvw[:, :2] / z
        seen = cv2.remap(self.target, self._map.reshape(-1, _REMAP_COLUMNS, 2), None, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)[:m].astype(np.float64)
        return np.add.reduceat((self._unit(seen)[0] * self.render_hat).sum(axis=1), self.starts)


class SilhouetteEvidence:
    """How well the object's outline at a pose lies on the target's edges, on one render: the
    rendered points are projected with the pose and splatted into a mask (closed, so that a
    slightly larger image of the object has no holes), whose boundary pixels and outward
    normals are the outline at that pose; the target's grey-level gradient there, along the
    normal, measured against the crop's own strong gradients (its 90th percentile), says
    whether an edge lies on the outline.  Interior texture plays no part, so it speaks for flat
    and weakly textured objects too.  Surfaces hidden at the render's pose are missing from the
    splat; at the few tens of degrees a refinement turns the object, the outline barely moves."""

    def __init__(self, p: PreparedObject) -> None:
        step = max(1, len(p.projector.points) // MAX_SILHOUETTE_POINTS)
        self.points_h = np.concatenate([p.projector.points[::step], np.ones((len(p.projector.points[::step]), 1))],
                                       axis=1)
        self.K = p.K_crop
        self.size = p.mask.shape[0]
        self.splat = max(1, int(np.ceil(np.sqrt(step))))  # each kept point stands for `step` pixels
        grey = cv2.cvtColor(p.target_crop, cv2.COLOR_RGB2GRAY)
        self.gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0)
        self.gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0)
        magnitude = cv2.magnitude(self.gx[::2, ::2], self.gy[::2, ::2]).ravel()  # every fourth pixel is enough
        k = int(0.9 * (len(magnitude) - 1))
        self.reference = float(np.partition(magnitude, k)[k]) + 1.0  # grey levels per px: the 90th percentile

    def mask_at(self, pose: np.ndarray) -> np.ndarray:
        """(S, S) uint8 the object's image at ``pose``."""
        uvw = self.points_h @ (self.K @ pose[:3]).T
        front = uvw[:, 2] > 1e-6
        uv = np.round(uvw[front, :2] / uvw[front, 2:3]).astype(np.intp)
        inside = (uv >= 0).all(axis=1) & (uv < self.size).all(axis=1)
        mask = np.zeros((self.size, self.size), np.uint8)
        mask[uv[inside, 1], uv[inside, 0]] = 1
        kernel = np.ones((2 * self.splat + 1, 2 * self.splat + 1), np.uint8)
        return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)

    def outline(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, (N, 2) unit outward normals) of the outline of ``mask`` ((S, S) uint8)."""
        boundary = mask.astype(bool) & ~cv2.erode(mask, np.ones((3, 3), np.uint8)).astype(bool)
        rows, cols = np.nonzero(boundary)
        smooth = cv2.GaussianBlur(mask.astype(np.float32), (5, 5), 1.0)
        nx = -cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3)[rows, cols]
        ny = -cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3)[rows, cols]
        norm = np.hypot(nx, ny) + 1e-6
        return rows, cols, np.stack([nx / norm, ny / norm], axis=1)

    def support(self, outline: tuple[np.ndarray, np.ndarray, np.ndarray],
                shifts: np.ndarray = np.zeros((1, 2), np.intp)) -> np.ndarray:
        """(len(shifts),) per (row, column) shift of ``outline``: the mean over it of
        min(|target gradient . normal| / reference, 1); 0 without an outline."""
        rows, cols, normals = outline
        if not len(rows):
            return np.zeros(len(shifts))
        rows = np.clip(rows[None] + shifts[:, :1], 0, self.size - 1)  # (shifts, N)
        cols = np.clip(cols[None] + shifts[:, 1:], 0, self.size - 1)
        along = np.abs(self.gx[rows, cols] * normals[:, 0] + self.gy[rows, cols] * normals[:, 1])
        return np.minimum(along / self.reference, 1.0).mean(axis=1)


def point_motion_px(points_h: np.ndarray, K: np.ndarray, poses: np.ndarray, pairs: list[tuple[int, int]]) -> list[float]:
    """Per pair (a, b) of ``poses`` ((P, 4, 4)): the mean distance (crop px, capped) between where
    poses a and b project the points ((N, 4) homogeneous, object frame), all projected at once."""
    if not len(points_h):
        return [0.0] * len(pairs)
    uvw = np.einsum("pij,nj->pni", K @ poses[:, :3], points_h)  # (P, N, 3)
    uv = uvw[..., :2] / np.maximum(uvw[..., 2:3], 1e-6)
    out = []
    for a, b in pairs:
        distance = float(np.linalg.norm(uv[a] - uv[b], axis=1).mean())
        out.append(min(distance, MAX_PIXELS_FEATURE) if np.isfinite(distance) else MAX_PIXELS_FEATURE)
    return out


def _share_and_mean(ncc: np.ndarray) -> tuple[float, float]:
    if not len(ncc):
        return 0.0, 0.0
    return float((ncc > VISIBLE_NCC_THRESHOLD).mean()), float(ncc.mean())


def _log_px(value: float) -> float:
    return float(np.log1p(min(value, MAX_PIXELS_FEATURE))) if np.isfinite(value) else float(np.log1p(MAX_PIXELS_FEATURE))


def score_features(inputs: ScoreInputs) -> np.ndarray:
    """(len(FEATURE_NAMES),) float64, in FEATURE_NAMES order."""
    p = inputs.prepared
    projector = p.projector
    start = p.target.initial_pose  # the pose the render was made at
    flow = inputs.flow_inter.transpose(1, 2, 0)[projector.coarse_mask]  # (C, 2) coarse px
    confirmed = inputs.confirmed
    diff = np.linalg.norm(flow - inputs.pose_flow[projector.coarse_mask], axis=-1) * projector.stride
    moved = np.linalg.norm(flow, axis=-1) * projector.stride  # the flow against the start pose's (zero)
    on = confirmed if confirmed.any() else np.ones(len(moved), bool)
    evidence = PhotometricEvidence(p)
    silhouette = SilhouetteEvidence(p)
    photo_share, photo_ncc = _share_and_mean(evidence.cell_ncc(inputs.pose))
    photo_share_0, photo_ncc_0 = _share_and_mean(evidence.cell_ncc_at_start())
    step = max(1, len(projector.points) // MOTION_POINTS)
    points_h = np.concatenate([projector.points[::step], np.ones((len(projector.points[::step]), 1))], axis=1)
    contour = inputs.contour
    contour_start = contour.started_at if contour is not None and contour.started_at is not None else inputs.pose
    # how far apart: the head's and the returned pose, the head before and after the last step, the
    # start and the returned, the contour stage's start and the returned
    head_gap, last_step, correction, contour_shift = point_motion_px(
        points_h, p.K_crop, np.stack([inputs.pose, inputs.head_pose, inputs.previous_head_pose, start, contour_start]),
        [(1, 0), (2, 1), (3, 0), (4, 0)])
    ratio = inputs.pose[2, 3] / start[2, 3]
    cells = int(projector.coarse_mask.sum())
    texture = evidence.textured_share()
    return np.array([
        float(confirmed.mean()) if len(confirmed) else 0.0,
        float(np.log1p(confirmed.sum())),
        _log_px(inputs.consistency_px),
        inputs.consistency_score,
        _log_px(float(np.median(diff))) if len(diff) else _log_px(np.inf),
        _log_px(float(moved[on].mean())) if len(moved) else _log_px(np.inf),
        photo_share,
        photo_ncc,
        photo_share_0,
        photo_ncc_0,
        photo_share - photo_share_0,
        float(np.log(max(cells, 1))),
        float(p.mask.mean()),
        texture,
        _log_px(head_gap),
        _log_px(last_step),
        _log_px(correction),
        float(min(abs(np.log(ratio)), 1.0)) if np.isfinite(ratio) and ratio > 0 else 1.0,
        geo.rotation_angle_deg(start[:3, :3], inputs.pose[:3, :3]) / 45.0,
        *edge_features(silhouette, inputs.pose),
        float(inputs.symmetric),
        max(texture - photo_share, 0.0),
        *contour_features(contour, contour_shift),
    ])


def contour_features(contour: ContourResult | None, shift_px: float) -> tuple[float, ...]:
    """(contour_fit, contour_fit_gap, contour_centred, contour_line_share, contour_shift_log,
    contour_kept): all but the last 0, the last 1, where the stage did not run or kept its start
    (the outline it measured is not the returned pose's)."""
    if contour is None or not contour.moved or not np.isfinite(contour.fit):
        return 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    return (contour.fit, max(contour.evidence - contour.fit, 0.0), contour.centred, contour.line_share,
            _log_px(shift_px), 0.0)


EDGE_SHIFTS = np.array([[0, 0], [2, 0], [-2, 0], [0, 2], [0, -2]], np.intp)  # the outline as is, then 2 px off


def edge_features(silhouette: SilhouetteEvidence, pose: np.ndarray) -> tuple[float, float]:
    """(edge_support, edge_shift_peak)."""
    support = silhouette.support(silhouette.outline(silhouette.mask_at(pose)), EDGE_SHIFTS)
    return float(support[0]), float(support[0] - support[1:].mean())
