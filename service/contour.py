"""Region-based contour alignment: the readout's pose refined against the object's silhouette.

Why: every readout before this one leans on texture (the flow, the confirmed cells, the
photometric alignment), and on flat-coloured objects they reach 20 % ADD-0.1d where textured
ones reach 64 %.  What does not need texture is the silhouette, and it fixes the object's scale
(depth) too.  This is the region-based approach of PWP3D, RBOT, SRT3D and ICG (Stoiber et al.):

- the object's outline at the current pose comes from its sparse viewpoint templates
  (``service.contour_templates``): 3D points and normals of the outline seen from the nearest of
  a few hundred views, moved with the pose, so no render beyond the request's one;
- colour models: foreground and background colour histograms (RGB, ``histogram_bins`` per
  channel) of the target crop just inside and just outside the current outline, re-estimated
  at each scale, and from them each pixel's probability of being the object's;
- correspondence lines: one per outline point, along its image normal; ``positions`` candidate
  contour locations per line, each scored by how well a smoothed step (object inside, background
  outside) explains the pixel probabilities along the whole line, gives a distribution of where
  the contour lies (its mean and variance);
- the pose: Newton steps on the sum over lines of (distance of the projected outline point
  along its line - the distribution's mean)^2 / its variance (SRT3D's Gaussian approximation of
  each line's posterior), with Tikhonov regularisation of each step, coarse to fine in the line
  scale (pixels per line segment: 4, 2, 1).  A step is kept only where the outline it gives
  explains its lines better (the mean log-likelihood ratio of a contour exactly at the outline
  against none, :meth:`ContourAlignment._state`); else it is retried with more regularisation.
  A scale ends early once a kept step moved the outline by less than ``converged_px`` per
  segment: on 120 held-out samples that took the stage from 12.2-13.7 to 9.4-10.5 ms per
  object, the poses a median 0.005 d from those of every iteration, none changing which side
  of 0.1 d it falls on.

Occlusion: a line whose object side is hidden must not pull.  Four signals, all per line: the
cells the network's flow confirmed (``service.readout.confirmed_cells``: where a textured object
has many, an outline point in a rendered but unconfirmed cell is likely hidden,
:class:`VisibilityEvidence`), colour outliers (a line whose inner band shows too few of the
chromaticities of the object's own render is hidden by something else, :class:`ObjectColours`;
such lines are also left out of the colour models), the colour models (an inner band that looks
like background once the outline is near), and the line's own profile (no step: the contour
evidence is no better than no contour at all).  Lines flagged are dropped or down-weighted; the
rest are weighted robustly (Huber) on their normalised residual, so a minority of lines that lock
onto an occluder's edge does not move the pose.  What it changes, by visible fraction, is in
docs/accuracy.md "Contour alignment" (on held-out training samples: little).

Frames and parameters: poses are 4x4 object-to-camera, ``K_crop`` the crop's intrinsics;
the update ``x`` is ``service.alignment.perturbed``'s (rotation vector about the object's origin
in the camera frame, radians; shift of the origin's image, crop px; log depth), with
``service.alignment.projection_derivatives`` as the outline points' image Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service import geometry as geo
from service.alignment import perturbed, projection_derivatives
from service.contour_templates import ContourTemplates

_OUTSIDE_IMAGE = 0  # warp_to_crop fills crop pixels outside the camera image with exact black
_STEP_WINDOW = 3  # segments either side of a candidate contour where the smoothed step is not saturated


@dataclass(frozen=True)
class ContourConfig:
    scales: tuple[int, ...] = (4, 2, 1)  # px per line segment, coarse to fine (colour models once per scale)
    iterations_per_scale: int = 3  # accepted Newton steps per scale, each on lines through the current outline
    # a scale ends early once an accepted step moved the outline by less than this many px per
    # line segment (its scale): the remaining steps would move it less still (0: every iteration)
    converged_px: float = 0.3
    max_retries: int = 2  # a step that does not explain the lines better is retried with 4x the regularisation
    fit_floor: float = 5.0  # nats: the most one line can lower the fit (a hidden or cluttered line)
    max_lines: int = 100  # correspondence lines (template points used, evenly along the outline)
    positions: int = 13  # candidate contour locations per line (odd: the current one is a candidate)
    margin_segments: int = 4  # segments beyond the outermost candidates on each side of a line
    histogram_bins: int = 16  # per RGB channel
    colour_band_px: tuple[float, float] = (2.0, 10.0)  # colour models from this far inside/outside the outline
    step_amplitude: float = 0.43  # the smoothed step's probability of object is 0.5 +- this far from the contour
    step_slope_segments: float = 0.5  # its width, in segments
    min_std_px: float = 0.5  # floor on each line's standard deviation (sub-pixel overconfidence)
    # Tikhonov regularisation of each step, per unit outline motion (1/px^2): a rotation or log-depth
    # change of e moves the outline by ~e * radius px, a shift by its px
    tikhonov: float = 20.0
    rotation_regularisation: float = 1.0  # rotation's regularisation relative to the rest (the least observed)
    huber_sigma: float = 2.0  # robust weights beyond this many standard deviations
    # occlusion handling (see the module docstring); False: every line weighs by its variance alone
    occlusion: bool = True
    min_evidence: float = 0.5  # a line whose best contour explains its pixels by less (nats) is dropped
    unconfirmed_weight: float = 0.2  # weight of an outline point in a rendered, unconfirmed cell
    min_confirmed_cells: int = 24  # ... where the object has at least this many confirmed cells
    min_inside_object: float = 0.35  # a line whose inner band's object probability is lower is dropped
    min_object_like: float = 0.5  # ... or whose inner band has a smaller share of the render's colours
    chroma_bins: int = 32  # ObjectColours' histogram bins per chromaticity axis
    min_chroma_density: float = 0.02  # of the histogram's peak: a colour the render shows
    min_brightness: float = 60.0  # r + g + b (0-765) below which a pixel's chromaticity is noise
    min_lines: int = 24  # fewer usable lines: keep the pose
    # a result this far from the start is refused (a wrong basin, not a refinement)
    max_rotation_deg: float = 20.0
    max_shift_crop_fraction: float = 0.1
    max_log_depth: float = 0.2


@dataclass(frozen=True)
class ContourPrior:
    """A quadratic energy over ``perturbed``'s parameters about the start pose: ``g . x + x^T H x / 2``
    (the photometric alignment's local model, say, so one optimisation holds both)."""

    H: np.ndarray  # (6, 6)
    g: np.ndarray  # (6,)


@dataclass
class Outline:
    """The template outline at one pose: ``L`` points, their crop positions and image normals."""

    points: np.ndarray  # (L, 3) object frame
    uv: np.ndarray  # (L, 2) crop px
    normals: np.ndarray  # (L, 2) unit, outward
    view: int = -1  # the template view the points come from
    keep: np.ndarray | None = None  # (L_view,) which of the view's points these are (in front of the camera)

    @staticmethod
    def at(templates: ContourTemplates, pose: np.ndarray, K: np.ndarray, max_points: int) -> Outline:
        view = templates.nearest_view(pose)
        stride = -(-templates.points.shape[1] // max_points)  # every stride-th point along the outline
        points = templates.points[view, ::stride].astype(np.float64)
        cam = points @ pose[:3, :3].T + pose[:3, 3]  # (L, 3)
        normal_cam = templates.normals[view, ::stride].astype(np.float64) @ pose[:3, :3].T
        z = cam[:, 2:3]
        uv = (cam[:, :2] / z) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
        # the image direction of the 3D normal at the point: d/de of pi(cam + e n) at e = 0
        n2 = (normal_cam[:, :2] - normal_cam[:, 2:3] * cam[:, :2] / z) * np.array([K[0, 0], K[1, 1]])
        n2 /= np.linalg.norm(n2, axis=1, keepdims=True) + 1e-12
        keep = (z[:, 0] > 1e-3) & np.isfinite(uv).all(axis=1)
        if keep.all():  # (nearly always: the points are in front of the camera) no copies
            return Outline(points, uv, n2, view, keep)
        return Outline(points[keep], uv[keep], n2[keep], view, keep)


class ColourModel:
    """The target crop's colours as histogram bins, and :class:`ColourPosterior` s fitted around
    an outline."""

    def __init__(self, target_crop: np.ndarray, config: ContourConfig) -> None:
        bins = config.histogram_bins
        shift = int(np.log2(256 // bins))
        rgb = target_crop.astype(np.int32) >> shift
        self.config = config
        self.index = (rgb[..., 0] * bins + rgb[..., 1]) * bins + rgb[..., 2]  # (S, S) histogram bin
        # pixels outside the camera image carry no evidence either way
        self.valid = (target_crop != _OUTSIDE_IMAGE).any(axis=-1)
        self.size = target_crop.shape[0]

    def bins_at(self, uv: np.ndarray) -> np.ndarray:
        """(...) histogram bins at the nearest pixels of ``uv`` (..., 2); -1 off the crop or the image."""
        cols = np.rint(uv[..., 0]).astype(np.intp)
        rows = np.rint(uv[..., 1]).astype(np.intp)
        inside = (cols >= 0) & (cols < self.size) & (rows >= 0) & (rows < self.size)
        cols, rows = np.clip(cols, 0, self.size - 1), np.clip(rows, 0, self.size - 1)
        return np.where(inside & self.valid[rows, cols], self.index[rows, cols], -1)

    def fit(self, outline: Outline, line_weights: np.ndarray | None = None) -> ColourPosterior:
        """Foreground histograms of the pixels ``colour_band_px`` inside ``outline``, background
        ones of those as far outside, and from them every crop pixel's P(object | colour).  Lines
        of zero ``line_weights`` (hidden ones) are left out.  (Per-sector local histograms, as
        RBOT's, measured no better on held-out samples: docs/accuracy.md "Contour alignment".)"""
        cfg = self.config
        near, far = cfg.colour_band_px
        offsets = np.arange(near, far + 1e-9, 1.0)
        band = offsets[None, :, None] * outline.normals[:, None, :]  # (L, k, 2)
        inside, outside = self.bins_at(outline.uv[:, None, :] - band), self.bins_at(outline.uv[:, None, :] + band)
        if line_weights is not None:
            inside[line_weights <= 0], outside[line_weights <= 0] = -1, -1
        count = cfg.histogram_bins ** 3
        fg, bg = _histogram(inside, count), _histogram(outside, count)
        table = (fg / (fg + bg)).astype(np.float32)
        probability = table[self.index]  # (S, S)
        probability[~self.valid] = 0.5  # outside the camera image: no evidence either way
        return ColourPosterior(probability)


class ColourPosterior:
    """Every crop pixel's P(object | colour), and its averages over line segments."""

    def __init__(self, probability: np.ndarray) -> None:
        self.probability = probability  # (S, S) float32
        self.size = probability.shape[0]
        self._smoothed: dict[int, np.ndarray] = {1: probability}

    def segment_means(self, scale: int) -> np.ndarray:
        """(S, S) the probability box-filtered over about ``scale`` px square (a segment's mean,
        sampled at its centre)."""
        if scale not in self._smoothed:
            side = 2 * (scale // 2) + 1  # odd: an even box would shift the mean by half a pixel
            self._smoothed[scale] = cv2.blur(self.probability, (side, side))
        return self._smoothed[scale]


def _histogram(bins: np.ndarray, count: int) -> np.ndarray:
    """(count,) the normalised histogram of ``bins`` (-1 = no sample)."""
    hist = np.bincount(bins[bins >= 0], minlength=count).astype(np.float64)
    # a little of every colour: a colour one side never showed is unlikely there, not impossible
    return hist / max(hist.sum(), 1e-9) + 1.0 / (count * 16)


@dataclass
class LineDistributions:
    """Per correspondence line: where the contour lies along it (px from the line's centre,
    outward positive), how sure that is, and how much better a contour explains it than none."""

    mean: np.ndarray  # (L,)
    variance: np.ndarray  # (L,) px^2
    evidence: np.ndarray  # (L,) nats: best contour location against the better of all-object / all-background
    at_centre: np.ndarray  # (L,) nats: a contour at the line's centre (the outline) against the same
    inside_object: np.ndarray  # (L,) mean object probability over the line's inner half
    valid: np.ndarray  # (L,) bool: the line's centre lies in the crop


class CorrespondenceLines:
    """Samples the object probability along each outline point's normal and reads off the
    contour's distribution (the module docstring)."""

    def __init__(self, config: ContourConfig) -> None:
        self.config = config

    def distributions(self, posterior: ColourPosterior, outline: Outline, scale: int) -> LineDistributions:
        cfg = self.config
        half = (cfg.positions - 1) // 2
        segments = np.arange(-(half + cfg.margin_segments), half + cfg.margin_segments + 1) * float(scale)  # (J,) px
        candidates = np.arange(-half, half + 1) * float(scale)  # (P,) px
        uv = outline.uv[:, None, :] + segments[None, :, None] * outline.normals[:, None, :]  # (L, J, 2)
        # each segment's probability: the box-filtered probability at its centre; 0.5 (no
        # evidence) beyond the crop
        sampled = cv2.remap(posterior.segment_means(scale), uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.5)
        size = posterior.size
        in_crop = ((outline.uv >= 0) & (outline.uv <= size - 1)).all(axis=-1)  # (L,) the line's centre
        p_object = np.clip(sampled.astype(np.float64), 1e-3, 1.0 - 1e-3)  # (L, J)
        log_like, no_contour = self._log_likelihoods(p_object)  # (L, P), (L,)
        best = log_like.max(axis=1)
        weights = np.exp(log_like - best[:, None])  # (L, P)
        weights /= weights.sum(axis=1, keepdims=True)
        mean = weights @ candidates
        variance = np.maximum(weights @ candidates ** 2 - mean ** 2, 0.0) + cfg.min_std_px ** 2 + scale ** 2 / 12.0
        evidence = best - no_contour
        at_centre = log_like[:, half] - no_contour
        inner = int(np.count_nonzero(segments < -scale))  # the first segments: the line's inner half
        inside_object = p_object[:, :inner].mean(axis=1)
        valid = in_crop  # the line's centre in the crop (samples beyond it count as neither)
        return LineDistributions(mean, variance, evidence, at_centre, inside_object, valid)

    def _log_likelihoods(self, p_object: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((L, P), (L,)): the log-likelihood of each line's segment probabilities ``p_object``
        (L, J) if the contour lies at each candidate (sum over segments j of log(h p_j + (1 - h)
        (1 - p_j)), h the smoothed step's object probability at segment j), and if there is no
        contour (every segment the object's, or every one the background's, whichever is
        likelier).  Beyond ``_STEP_WINDOW`` segments of a candidate the step is saturated (h =
        0.5 +- amplitude to within 0.5 %), so those terms are prefix sums, and only the window is
        evaluated per candidate."""
        cfg = self.config
        a = cfg.step_amplitude * (2.0 * p_object - 1.0)
        object_log, background_log = np.log(0.5 + a), np.log(0.5 - a)  # (L, J): saturated inside / outside
        zero = np.zeros((len(p_object), 1))
        object_before = np.concatenate([zero, np.cumsum(object_log, axis=1)], axis=1)  # (L, J + 1) prefix sums
        background_before = np.concatenate([zero, np.cumsum(background_log, axis=1)], axis=1)
        positions, margin, window = cfg.positions, cfg.margin_segments, min(_STEP_WINDOW, cfg.margin_segments)
        centre = margin + np.arange(positions)  # (P,) each candidate's segment index
        # saturated parts: segments before the window as the object's, after it as the background's
        log_like = (object_before[:, centre - window]
                    + background_before[:, -1:] - background_before[:, centre + window + 1])
        width = cfg.step_slope_segments
        for offset in range(-window, window + 1):
            h = 0.5 - cfg.step_amplitude * np.tanh(offset / (2.0 * width))
            p = p_object[:, margin + offset: margin + offset + positions]  # (L, P)
            log_like += np.log(h * p + (1.0 - h) * (1.0 - p))
        return log_like, np.maximum(object_before[:, -1], background_before[:, -1])


class LineEnergy:
    """The Gaussian contour energy of fixed correspondence lines as a function of the pose:
    ``E(x) = 1/2 sum_i w_i (n_i . (uv_i(x) - c_i) - mean_i)^2 / variance_i`` with ``c_i``, ``n_i`` the
    lines' centres and normals and ``uv_i(x)`` where ``x`` puts the outline point."""

    def __init__(self, outline: Outline, lines: LineDistributions, weights: np.ndarray, K: np.ndarray) -> None:
        self.points = outline.points
        self.centres = outline.uv
        self.normals = outline.normals
        self.mean = lines.mean
        self.information = weights / lines.variance  # (L,)
        self.K = K

    def offsets(self, pose: np.ndarray) -> np.ndarray:
        """(L,) signed px along each line's normal from its centre to where ``pose`` puts its point."""
        uv = geo.project_points(self.K, geo.transform_points(pose, self.points))
        return np.einsum("lk,lk->l", uv - self.centres, self.normals)

    def value(self, pose: np.ndarray) -> float:
        r = self.offsets(pose) - self.mean
        return 0.5 * float(np.sum(self.information * r * r))

    def derivatives(self, pose: np.ndarray, offsets: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
        """(E, dE/dx (6,), Gauss-Newton Hessian (6, 6)) at ``pose`` (x = 0 there); ``offsets``:
        :meth:`offsets` at ``pose``, where the caller has them."""
        r = (self.offsets(pose) if offsets is None else offsets) - self.mean
        du, dv = projection_derivatives(self.points, pose, self.K)
        J = du * self.normals[:, :1] + dv * self.normals[:, 1:]  # (L, 6) d offset / d x
        weighted = J * self.information[:, None]
        return 0.5 * float(np.sum(self.information * r * r)), weighted.T @ r, weighted.T @ J


@dataclass(frozen=True)
class _RoundState:
    """One pose's outline, lines, line weights and how well the outline explains the lines."""

    outline: Outline
    lines: LineDistributions
    weights: np.ndarray  # (L,)
    used: int  # lines of positive weight
    fit: float  # mean log-likelihood ratio (nats per line) of a contour at the outline against none
    evidence: float  # mean log-likelihood ratio of the best contour location against none
    centred: float  # share of the lines in the crop whose contour lies within a segment of the outline
    line_share: float  # used / outline lines: how much of the outline the lines could weigh


@dataclass(frozen=True)
class ContourResult:
    pose: np.ndarray  # 4x4 T_co
    lines: int  # lines used in the last round
    evidence: float  # mean evidence (nats per line) at the finest scale, over the lines that lie in the crop
    moved: bool  # False: the start pose was kept (too few lines, or a move past the limits)
    fit: float = -np.inf  # mean log-likelihood ratio of a contour at the final outline (nats per line)
    # at the final outline (0 where the start was kept): share of the lines in the crop whose
    # contour lies within a segment of the outline, and of the outline's lines that were used
    centred: float = 0.0
    line_share: float = 0.0
    started_at: np.ndarray | None = None  # 4x4 T_co the alignment started from


class ContourAlignment:
    """One object's contour alignment: its templates, the target crop and the crop's intrinsics."""

    def __init__(self, templates: ContourTemplates, target_crop: np.ndarray, K_crop: np.ndarray,
                 config: ContourConfig = ContourConfig(), object_colours: ObjectColours | None = None) -> None:
        self.templates = templates
        self.K = K_crop
        self.config = config
        self.target_crop = target_crop
        # the render's colours: where occlusion handling is on, lines whose inside shows none are hidden
        self.object_colours = object_colours if config.occlusion else None
        self._shown: dict[int, np.ndarray] = {}  # template view -> its points' lines shown (1) or hidden (0)
        self.colours = ColourModel(target_crop, config)
        self.lines = CorrespondenceLines(config)
        self.size = target_crop.shape[0]

    def outline(self, pose: np.ndarray) -> Outline:
        return Outline.at(self.templates, pose, self.K, self.config.max_lines)

    def radius_px(self, pose: np.ndarray) -> float:
        return float(self.K[0, 0] * 0.5 * self.templates.diameter / max(pose[2, 3], 1e-6))

    def outline_motion_px(self, pose: np.ndarray, step: np.ndarray) -> float:
        """About how far (crop px) the update ``step`` (``perturbed``'s parameters) moves the
        outline at ``pose``, at most: the image shift, plus the rotation and the depth change
        times the object's radius in the image."""
        return float(np.hypot(step[3], step[4]) + self.radius_px(pose) * (np.linalg.norm(step[:3]) + abs(step[5])))

    def regulariser(self, pose: np.ndarray) -> np.ndarray:
        """(6, 6) Tikhonov term: ``tikhonov`` per px^2 of outline motion that each parameter causes."""
        r2 = self.radius_px(pose) ** 2
        rotation = self.config.rotation_regularisation * r2
        return self.config.tikhonov * np.diag([rotation, rotation, rotation, 1.0, 1.0, r2])

    def line_weights(self, outline: Outline, lines: LineDistributions,
                     visibility: VisibilityEvidence | None, scale: int) -> np.ndarray:
        """(L,) weights of the lines before the robust ones: 0 off the crop, and where occlusion
        handling is on, down-weighted where the line's object side looks hidden."""
        cfg = self.config
        w = lines.valid.astype(np.float64)
        if not cfg.occlusion:
            return w
        w[lines.evidence < cfg.min_evidence] = 0.0
        if scale <= min(cfg.scales[-2:]):  # once the outline is near: inside must look like the object
            w[lines.inside_object < cfg.min_inside_object] = 0.0
        if visibility is not None:
            w *= visibility.weights(outline.points)
        return w * self.shown(outline)

    def shown(self, outline: Outline) -> np.ndarray:
        """(L,) 0 for lines whose inner band shows too few of the render's colours (hidden by an
        occluder of another colour), else 1; all 1 without occlusion handling.  Judged where a
        template view's points are first used (the start, for most): judged again as the outline
        moves, a hidden line's band would slide onto the visible part and pull it further."""
        if self.object_colours is None or not self.object_colours.informative:
            return np.ones(len(outline.uv))
        if outline.view not in self._shown:
            near, far = self.config.colour_band_px
            offsets = np.arange(near, far + 1e-9, 1.0)
            inner = outline.uv[:, None, :] - offsets[None, :, None] * outline.normals[:, None, :]
            share = self.object_colours.object_like(self.target_crop, inner)
            flags = np.ones(len(outline.keep))
            flags[outline.keep] = share >= self.config.min_object_like
            self._shown[outline.view] = flags
        return self._shown[outline.view][outline.keep]

    def solve(self, pose: np.ndarray, visibility: VisibilityEvidence | None = None,
              prior: ContourPrior | None = None, scales: tuple[int, ...] | None = None,
              start: np.ndarray | None = None) -> ContourResult:
        """Levenberg-Marquardt-like: per scale (``scales``, default the config's), the colour
        models from around the current outline, then rounds of one regularised Newton step on the
        lines' Gaussian energy, accepted only where the outline it gives explains the lines better
        (:meth:`fit`); else the regularisation grows and the step shrinks.  ``start`` (default
        ``pose``) is the pose the result is judged plausible against and kept where it is not."""
        cfg = self.config
        start = pose if start is None else start
        initial = pose
        moved_by = np.zeros(6)  # the update so far (sum of steps: the prior's argument)
        state = None
        for scale in cfg.scales if scales is None else scales:
            outline = self.outline(pose)
            posterior = self.colours.fit(outline, self.shown(outline))
            state = self._state(pose, posterior, scale, visibility, outline)
            if state is None:
                return ContourResult(start, 0, 0.0, False, started_at=initial)
            damping = 1.0
            converged = False
            for _ in range(cfg.iterations_per_scale):
                if converged:
                    break
                step = self._step(state, pose, damping, prior, moved_by)
                if step is None:
                    break
                for _ in range(cfg.max_retries):
                    candidate = perturbed(pose, step, self.K)
                    trial = self._state(candidate, posterior, scale, visibility)
                    if trial is not None and trial.fit > state.fit:
                        converged = self.outline_motion_px(pose, step) < cfg.converged_px * scale
                        pose, state, moved_by = candidate, trial, moved_by + step
                        damping = max(damping / 2.0, 0.25)
                        break
                    damping *= 4.0
                    step = self._step(state, pose, damping, prior, moved_by)
                    if step is None:
                        break
                else:
                    break  # no step explains the lines better: converged at this scale
        if state is None or not self._plausible(start, pose):
            return ContourResult(start, 0 if state is None else state.used,
                                 0.0 if state is None else state.evidence, False, -np.inf, started_at=initial)
        return ContourResult(pose, state.used, state.evidence, True, state.fit, state.centred, state.line_share,
                             started_at=initial)

    def assess(self, pose: np.ndarray, visibility: VisibilityEvidence | None = None) -> ContourResult:
        """How well the outline at ``pose`` explains the image, at the finest scale, without moving
        it (``moved`` False where too few lines are usable): what :meth:`solve` reports about its
        result, for a pose from elsewhere."""
        scale = self.config.scales[-1]
        outline = self.outline(pose)
        state = self._state(pose, self.colours.fit(outline, self.shown(outline)), scale, visibility, outline)
        if state is None:
            return ContourResult(pose, 0, 0.0, False, started_at=pose)
        return ContourResult(pose, state.used, state.evidence, True, state.fit, state.centred, state.line_share,
                             started_at=pose)

    def _state(self, pose: np.ndarray, posterior: ColourPosterior, scale: int,
               visibility: VisibilityEvidence | None, outline: Outline | None = None) -> _RoundState | None:
        """The outline (``outline``, where the caller has it at ``pose``), its lines and their
        weights at ``pose`` (None with too few usable lines)."""
        cfg = self.config
        outline = self.outline(pose) if outline is None else outline
        if len(outline.uv) < cfg.min_lines:
            return None
        lines = self.lines.distributions(posterior, outline, scale)
        weights = self.line_weights(outline, lines, visibility, scale)
        used = int((weights > 0).sum())
        if used < cfg.min_lines:
            return None
        # how well the outline itself explains the lines: the mean log-likelihood ratio of a
        # contour exactly there against none, floored so that a hidden line costs a bounded amount
        counted = lines.valid
        fit = float(np.maximum(lines.at_centre[counted], -cfg.fit_floor).mean())
        evidence = float(lines.evidence[counted].mean())
        centred = float((np.abs(lines.mean[counted]) <= scale).mean())
        return _RoundState(outline, lines, weights, used, fit, evidence, centred, used / len(outline.uv))

    def _step(self, state: _RoundState, pose: np.ndarray, damping: float, prior: ContourPrior | None,
              moved_by: np.ndarray) -> np.ndarray | None:
        """One Newton step on the lines' Gaussian energy, robustly weighted, regularised by
        ``damping`` times the Tikhonov term (and the prior's model, if any)."""
        cfg = self.config
        energy = LineEnergy(state.outline, state.lines, state.weights, self.K)
        offsets = energy.offsets(pose)
        r = (offsets - state.lines.mean) / np.sqrt(state.lines.variance)
        robust = np.minimum(1.0, cfg.huber_sigma / np.maximum(np.abs(r), 1e-12))
        energy.information = state.weights * robust / state.lines.variance
        _, g, H = energy.derivatives(pose, offsets)
        H = H + damping * self.regulariser(pose)
        if prior is not None:
            H = H + prior.H
            g = g + prior.g + prior.H @ moved_by
        try:
            step = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            return None
        return step if np.isfinite(step).all() else None

    def _plausible(self, start: np.ndarray, pose: np.ndarray) -> bool:
        cfg = self.config
        if not np.isfinite(pose).all() or pose[2, 3] <= 1e-3:
            return False
        shift = np.linalg.norm(geo.project_points(self.K, pose[:3, 3][None])[0]
                               - geo.project_points(self.K, start[:3, 3][None])[0])
        return (geo.rotation_angle_deg(pose[:3, :3], start[:3, :3]) <= cfg.max_rotation_deg
                and shift <= cfg.max_shift_crop_fraction * self.size
                and abs(np.log(pose[2, 3] / start[2, 3])) <= cfg.max_log_depth)


class ObjectColours:
    """Which target pixels could be the object's, from the colours of its one render: a
    chromaticity histogram (r, g over r + g + b: the render's fixed lighting and the scene's
    differ in brightness and shading, much less in chromaticity) of the rendered pixels.  An
    occluder of another colour lands where the histogram is empty."""

    def __init__(self, render_rgb: np.ndarray, mask: np.ndarray, config: ContourConfig) -> None:
        self.config = config
        bins = config.chroma_bins
        rendered = render_rgb[mask].astype(np.float64)
        bright = rendered.sum(axis=1) > config.min_brightness
        hist = np.zeros((bins, bins), np.float32)
        if bright.any():
            r, g = self._chroma(rendered[bright], bins)
            hist = np.bincount(r * bins + g, minlength=bins * bins).astype(np.float32).reshape(bins, bins)
            # tolerance for the scene's light colour: a bin's neighbours count as its colour
            hist = cv2.GaussianBlur(hist, (0, 0), 1.0)
            hist /= hist.max()
        self.histogram = hist
        self.informative = bool(bright.any())

    @staticmethod
    def _chroma(rgb: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
        total = rgb.sum(axis=-1) + 1e-6
        to_bin = lambda c: np.minimum((c / total * bins).astype(np.intp), bins - 1)
        return to_bin(rgb[..., 0]), to_bin(rgb[..., 1])

    def object_like(self, target_crop: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(L,) the share of the samples ``uv`` (L, k, 2) whose colour the render shows, over the
        bright samples in the crop (1 where a line has none: no evidence either way)."""
        size = target_crop.shape[0]
        cols = np.clip(np.rint(uv[..., 0]).astype(np.intp), 0, size - 1)
        rows = np.clip(np.rint(uv[..., 1]).astype(np.intp), 0, size - 1)
        in_crop = ((uv >= 0) & (uv <= size - 1)).all(axis=-1)
        rgb = target_crop[rows, cols].astype(np.float64)  # (L, k, 3)
        counted = in_crop & (rgb.sum(axis=-1) > self.config.min_brightness)
        r, g = self._chroma(rgb, self.config.chroma_bins)
        like = self.histogram[r, g] > self.config.min_chroma_density
        n = counted.sum(axis=1)
        return np.where(n > 0, (like & counted).sum(axis=1) / np.maximum(n, 1), 1.0)


class VisibilityEvidence:
    """What the network's flow says about which parts of the object the image shows: the cells
    of the one render (at ``render_pose``) that the image confirms.  Where a textured object has
    enough of them, an outline point whose nearest rendered cell is unconfirmed is likely
    hidden; where it has too few (a flat object), the flow says nothing either way."""

    def __init__(self, coarse_mask: np.ndarray, confirmed: np.ndarray, render_pose: np.ndarray, K: np.ndarray,
                 stride: int, config: ContourConfig) -> None:
        self.render_pose = render_pose
        self.K = K
        self.stride = stride
        self.config = config
        grid = np.zeros(coarse_mask.shape, np.float64)  # 1 confirmed, 0 rendered and not, nan not rendered
        grid[:] = np.nan
        rows, cols = np.nonzero(coarse_mask)
        grid[rows, cols] = confirmed.astype(np.float64)
        self.grid = grid
        self.informative = int(confirmed.sum()) >= config.min_confirmed_cells
        self._nearest = self._nearest_rendered(coarse_mask)

    @staticmethod
    def _nearest_rendered(coarse_mask: np.ndarray) -> np.ndarray:
        """(Hc, Wc, 2) for every coarse cell the nearest rendered cell's (row, col)."""
        _, labels = cv2.distanceTransformWithLabels((~coarse_mask).astype(np.uint8), cv2.DIST_L2, 3,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        rows, cols = np.nonzero(coarse_mask)
        # labels number the zero pixels (the rendered cells) in row-major order, from 1
        order = np.argsort(rows * coarse_mask.shape[1] + cols)
        lookup = np.stack([rows[order], cols[order]], axis=1)
        return lookup[np.clip(labels - 1, 0, len(lookup) - 1)]

    def weights(self, points: np.ndarray) -> np.ndarray:
        """(L,) 1 for outline points the flow confirms or says nothing about, ``unconfirmed_weight``
        for those in rendered cells it does not confirm (only where the object is ``informative``)."""
        if not self.informative:
            return np.ones(len(points))
        uv = geo.project_points(self.K, geo.transform_points(self.render_pose, points))
        hc, wc = self.grid.shape
        cols = np.clip((uv[:, 0] // self.stride).astype(np.intp), 0, wc - 1)
        rows = np.clip((uv[:, 1] // self.stride).astype(np.intp), 0, hc - 1)
        nearest = self._nearest[rows, cols]
        confirmed = self.grid[nearest[:, 0], nearest[:, 1]]
        return np.where(confirmed > 0.5, 1.0, self.config.unconfirmed_weight)


def align_contour(templates: ContourTemplates, target_crop: np.ndarray, K_crop: np.ndarray, pose: np.ndarray,
                  visibility: VisibilityEvidence | None = None, prior: ContourPrior | None = None,
                  config: ContourConfig = ContourConfig(), object_colours: ObjectColours | None = None) -> ContourResult:
    """``pose`` (4x4 T_co) aligned to the object's silhouette in ``target_crop`` (see the module docstring)."""
    return ContourAlignment(templates, target_crop, K_crop, config, object_colours).solve(pose, visibility, prior)
