"""Classical render-and-compare refiner: the PFA recipe with a classical optical flow.

Each iteration, around the current pose P_k:

1. crop the camera image around the projected object (``K_crop = A K``, as the service does);
2. render the object at P_k with ``K_crop`` (fixed lighting, black background);
3. dense DIS optical flow (OpenCV) from the render to the target crop, on the render's
   principal colour axis, seeded by a template-matching shift, kept where the forward and
   backward flows agree;
4. 2D-3D matches: each kept render pixel ``u`` carries the object point ``X(u)`` back-projected
   from the rendered depth, and its match in the target is ``u + flow(u)``;
5. ``cv2.solvePnPRansac`` from P_k as the initial guess (then Levenberg-Marquardt on the
   inliers) gives P_{k+1}, which is kept only if the render at P_{k+1} matches the image at
   least as well as the render at P_k (masked normalised cross-correlation, "alignment").

Fallbacks instead of errors: too few matches or inliers, an implausibly large step, or a worse
alignment stop the loop at the last good pose; a final alignment below ``min_alignment`` (the
render never locked on to the object) returns the initial pose.

No torch and no learning.  Two uses: the baseline the learned refiners are compared against
(``docs/results.md``, through ``model_export.classical``), and the service's optional *polish*
after GMFlow (:func:`polish_config`): from a pose already within a few pixels, full-resolution
DIS flow on a 256-pixel crop measures the object's scale, i.e. its depth, more finely than the
network's 1/8-resolution correlation.  Poses are 4x4 object-to-camera in the OpenCV camera frame, metres.
Because a crop only changes the intrinsics, PnP on crop pixels with ``K_crop`` returns the pose
in the original camera frame directly.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Hashable

import cv2
import numpy as np

from service import geometry as geo
from service.catalog import ObjectCatalog
from service.rendering import FIXED_LIGHTING, Renderer, SceneItem


@dataclass(frozen=True)
class ClassicalConfig:
    """Knobs of :class:`ClassicalRefiner` (defaults tuned on the demo objects' scenes)."""

    crop_size: int = 160  # crop side in pixels; >= 128 keeps enough texture for DIS
    crop_scale: float = 1.2  # crop side / projected bbox side (the service's default)
    dis_preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM
    sample_stride: int = 2  # use every n-th render pixel (rows and columns) as a match
    mask_erosion_px: int = 2  # drop render pixels this close to the silhouette (mixed pixels)
    fb_max_error_px: float = 2.0  # forward-backward flow disagreement above which a match is dropped
    min_matches: int = 30  # fewer consistent matches than this: keep the pose
    min_inliers: int = 20  # fewer PnP inliers than this: keep the pose
    ransac_reprojection_px: float = 2.0  # RANSAC inlier threshold, crop pixels
    ransac_iterations: int = 200
    max_step_deg: float = 30.0  # a larger rotation change in one iteration is refused as a failure
    max_step_diameters: float = 0.5  # likewise for the translation change, in object diameters
    converged_deg: float = 0.05  # stop early below this rotation change ...
    converged_m: float = 1e-4  # ... and this translation change
    alignment_tolerance: float = 0.0  # refuse an update that lowers the render/image NCC by more
    min_alignment: float = 0.5  # below this final NCC the initial pose is returned (no lock-on)
    seed_shift: bool = True  # seed DIS with a template-matching shift (off when the start is already close)


def polish_config() -> ClassicalConfig:
    """The service's polish after GMFlow (``polish_iterations``).  The start is the network's
    pose, so no template-matching seed is needed; a 256-pixel crop gives the flow twice the
    network's pixels per object diameter; every 4th pixel and 50 RANSAC rounds keep it cheap.
    On synth-v1 after three passes, against the baseline's defaults (every 2nd pixel, 200
    rounds, seeded): the same recall within noise at about 3/4 of the time (README, "Polish")."""
    return ClassicalConfig(crop_size=256, seed_shift=False, sample_stride=4, ransac_iterations=50)


@dataclass
class IterationInfo:
    """What one iteration saw and did (``accepted`` False means the pose was kept)."""

    matches: int = 0
    inliers: int = 0
    accepted: bool = False
    reason: str = ""
    rotation_change_deg: float = 0.0
    translation_change_m: float = 0.0
    alignment: float = float("nan")  # NCC of render and image at the new pose (when computed)


@dataclass
class RefineInfo:
    iterations: list[IterationInfo] = field(default_factory=list)  # the iterations actually run
    trace: list[np.ndarray] = field(default_factory=list)  # returned pose after each asked iteration
    initial_alignment: float = float("nan")  # NCC of render and image at the initial pose
    final_alignment: float = float("nan")  # ... and at the returned pose (before any fallback)
    kept_initial: bool = False  # True when the final alignment was too poor to trust
    elapsed_s: float = 0.0

    @property
    def iterations_run(self) -> int:
        return len(self.iterations)

    def as_dict(self) -> dict:
        return {"iterations": [asdict(it) for it in self.iterations], "initial_alignment": self.initial_alignment,
                "final_alignment": self.final_alignment, "kept_initial": self.kept_initial, "elapsed_s": self.elapsed_s,
                "trace": [pose.tolist() for pose in self.trace]}


@dataclass(frozen=True)
class RigidObject:
    """What the refiner needs of an object: its mesh and surface points in metres (object
    frame), its diameter, and the key the renderer caches the mesh under."""

    key: Hashable
    mesh: Any  # trimesh.Trimesh
    points: np.ndarray  # (N, 3)
    diameter: float


class ClassicalRefiner:
    """Render-and-compare with DIS optical flow and RANSAC PnP (OpenCV only).

    ``renderer`` is used from one thread only, like every :class:`Renderer`: make one refiner
    per thread.  ``catalog`` resolves object ids for :meth:`refine`; :meth:`refine_object`
    takes the object itself (e.g. a procedural benchmark shape) and needs no catalog.
    """

    def __init__(self, catalog: ObjectCatalog | None, renderer: Renderer, crop_size: int | None = None,
                 config: ClassicalConfig | None = None) -> None:
        cfg = config or ClassicalConfig()
        if crop_size is not None:
            cfg = ClassicalConfig(**{**asdict(cfg), "crop_size": crop_size})
        self.config = cfg
        self.catalog = catalog
        self.renderer = renderer
        self._dis = cv2.DISOpticalFlow_create(cfg.dis_preset)

    def refine(self, image_rgb: np.ndarray, K: np.ndarray, object_id: str, initial_pose: np.ndarray,
               iterations: int = 3) -> tuple[np.ndarray, RefineInfo]:
        """Refine ``initial_pose`` (4x4) of catalog object ``object_id`` in ``image_rgb``
        ((H, W, 3) uint8 RGB with intrinsics ``K``).  See :meth:`refine_object`."""
        if self.catalog is None:
            raise ValueError("this refiner has no catalog: use refine_object")
        model = self.catalog.get(object_id)
        obj = RigidObject(key=object_id, mesh=model.mesh, points=model.points, diameter=model.info.diameter)
        return self.refine_object(image_rgb, K, obj, initial_pose, iterations)

    def refine_object(self, image_rgb: np.ndarray, K: np.ndarray, obj: RigidObject, initial_pose: np.ndarray,
                      iterations: int = 3, check: Callable[[], None] = lambda: None) -> tuple[np.ndarray, RefineInfo]:
        """Refine ``initial_pose`` of ``obj`` in ``image_rgb``.  Returns the refined pose and
        diagnostics, whose ``trace`` holds the pose the refiner would return after each of the
        ``iterations`` (stopping early repeats the last one).  Never raises on a hard case: it
        keeps the last pose that did not make the alignment worse.  ``check`` is called before
        each iteration and may raise to stop the work (the service's deadline)."""
        start = time.perf_counter()
        cfg = self.config
        info = RefineInfo()
        initial = np.asarray(initial_pose, dtype=np.float64).copy()
        pose = initial
        view = self._look(image_rgb, K, obj, pose)
        info.initial_alignment = view.alignment
        stopped = False
        for _ in range(iterations):
            if not stopped:
                check()
                new_pose, it = self._update(view, pose, obj.diameter)
                info.iterations.append(it)
                if it.accepted:
                    new_view = self._look(image_rgb, K, obj, new_pose)
                    it.alignment = new_view.alignment
                    if new_view.alignment < view.alignment - cfg.alignment_tolerance:
                        it.accepted, it.reason = False, "the render at the new pose matches the image worse"
                    else:
                        pose, view = new_pose, new_view
                converged = it.rotation_change_deg < cfg.converged_deg and it.translation_change_m < cfg.converged_m
                # Flow and PnP are deterministic: after a refused update the same pose would be
                # refused again, and after a converged one it would barely move.
                stopped = not it.accepted or converged
            info.trace.append(self._returned(pose, view.alignment, initial))
        info.final_alignment = view.alignment
        info.kept_initial = view.alignment < cfg.min_alignment
        info.elapsed_s = time.perf_counter() - start
        return self._returned(pose, view.alignment, initial), info

    def _returned(self, pose: np.ndarray, alignment: float, initial: np.ndarray) -> np.ndarray:
        """The pose to hand back: below ``min_alignment`` the render never came to match the
        image (no texture, wrong object, flow locked on clutter), so moving the pose would be a
        guess and the initial pose is kept."""
        return (pose if alignment >= self.config.min_alignment else initial).copy()

    def _look(self, image_rgb: np.ndarray, K: np.ndarray, obj: RigidObject, pose: np.ndarray) -> _View:
        """Crop the image around ``pose`` and render the object there with the crop's intrinsics."""
        cfg = self.config
        crop = geo.compute_crop(K, pose, obj.points, cfg.crop_size, scale=cfg.crop_scale)
        target = geo.warp_to_crop(image_rgb, crop)
        rendered = self.renderer.render([SceneItem(obj.key, obj.mesh, pose)], crop.K_crop, cfg.crop_size,
                                        cfg.crop_size, lighting=FIXED_LIGHTING)
        mask = rendered.depth > 0
        if cfg.mask_erosion_px > 0:
            kernel = np.ones((2 * cfg.mask_erosion_px + 1,) * 2, dtype=np.uint8)
            mask = cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
        render_gray, target_gray = _to_texture_channel(rendered.rgb, target, mask)
        return _View(pose=pose, K_crop=crop.K_crop, depth=rendered.depth, mask=mask, render_gray=render_gray,
                     target_gray=target_gray, alignment=_masked_ncc(render_gray, target_gray, mask))

    def _update(self, view: _View, pose: np.ndarray, diameter: float) -> tuple[np.ndarray, IterationInfo]:
        """One flow + PnP update from ``view`` (rendered at ``pose``); returns ``pose`` itself when it fails."""
        cfg = self.config
        it = IterationInfo()
        object_points, image_points = self._matches(view)
        it.matches = len(object_points)
        if it.matches < cfg.min_matches:
            it.reason = "too few consistent flow matches"
            return pose, it
        new_pose, inliers = self._solve_pnp(object_points, image_points, view.K_crop, pose)
        it.inliers = inliers
        if new_pose is None or inliers < cfg.min_inliers:
            it.reason = "PnP found too few inliers"
            return pose, it
        it.rotation_change_deg = geo.rotation_angle_deg(pose[:3, :3], new_pose[:3, :3])
        it.translation_change_m = float(np.linalg.norm(new_pose[:3, 3] - pose[:3, 3]))
        if new_pose[2, 3] <= 0:
            it.reason = "PnP put the object behind the camera"
        elif it.rotation_change_deg > cfg.max_step_deg:
            it.reason = "rotation change too large to trust"
        elif it.translation_change_m > cfg.max_step_diameters * diameter:
            it.reason = "translation change too large to trust"
        else:
            it.accepted = True
            return new_pose, it
        return pose, it

    def _matches(self, view: _View) -> tuple[np.ndarray, np.ndarray]:
        """2D-3D matches: ``(N, 3)`` object points (metres) and ``(N, 2)`` target crop pixels."""
        cfg = self.config
        mask = view.mask
        if mask.sum() < cfg.min_matches:
            return np.zeros((0, 3)), np.zeros((0, 2))
        render_gray = _gain_matched(view.render_gray, view.target_gray, mask)
        target_gray = view.target_gray
        # A coarse integer shift from template matching seeds DIS (it uses a given flow as its
        # initial estimate), so displacements beyond its pyramid's reach are still found.
        shift = _template_shift(render_gray, target_gray, mask) if cfg.seed_shift else np.zeros(2, np.float32)
        init = np.empty(mask.shape + (2,), dtype=np.float32)
        init[:] = shift
        forward = self._dis.calc(render_gray, target_gray, init.copy())
        backward = self._dis.calc(target_gray, render_gray, -init)

        grid = geo.pixel_grid(*mask.shape).astype(np.float32)
        matched = grid + forward
        # Forward-backward check: following the flow there and back must return to u.
        back_at_match = cv2.remap(backward, matched[..., 0], matched[..., 1], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=(1e6, 1e6))
        fb_error = np.linalg.norm(forward + back_at_match, axis=-1)
        size = mask.shape[0]
        inside = (matched >= 0).all(axis=-1) & (matched <= size - 1).all(axis=-1)
        keep = mask & inside & (fb_error < cfg.fb_max_error_px)
        subsample = np.zeros_like(keep)
        subsample[:: cfg.sample_stride, :: cfg.sample_stride] = True
        keep &= subsample

        rows, cols = np.nonzero(keep)
        return geo.backproject_pixels(view.depth, rows, cols, view.K_crop, view.pose), matched[keep].astype(np.float64)

    def _solve_pnp(self, object_points: np.ndarray, image_points: np.ndarray, K_crop: np.ndarray,
                   pose: np.ndarray) -> tuple[np.ndarray | None, int]:
        """RANSAC PnP seeded with ``pose``, then Levenberg-Marquardt on the inliers."""
        cfg = self.config
        rvec, _ = cv2.Rodrigues(pose[:3, :3])
        tvec = pose[:3, 3].reshape(3, 1).copy()
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                object_points, image_points, K_crop, None, rvec, tvec, useExtrinsicGuess=True,
                iterationsCount=cfg.ransac_iterations, reprojectionError=cfg.ransac_reprojection_px,
                confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE,
            )
        except cv2.error:
            return None, 0
        if not ok or inliers is None:
            return None, 0
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(object_points[idx], image_points[idx], K_crop, None, rvec, tvec)
        if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            return None, 0
        return geo.make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel()), len(idx)


@dataclass
class _View:
    """The target crop and the render at one pose, as one texture channel (crop pixels)."""

    pose: np.ndarray
    K_crop: np.ndarray
    depth: np.ndarray  # (S, S) metres, 0 = background
    mask: np.ndarray  # (S, S) bool, the render's silhouette eroded by mask_erosion_px
    render_gray: np.ndarray  # (S, S) uint8
    target_gray: np.ndarray  # (S, S) uint8
    alignment: float  # masked NCC of render and target, in [-1, 1]


def _to_texture_channel(render_rgb: np.ndarray, target_rgb: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both images projected on the principal colour axis of the rendered object, as uint8.

    A luminance conversion can flatten a texture whose colours differ in hue more than in
    brightness (yellow and green blobs); the object's own main colour axis keeps the most
    contrast for the flow.  The target is projected on the same axis."""
    if mask.sum() < 3:
        return cv2.cvtColor(render_rgb, cv2.COLOR_RGB2GRAY), cv2.cvtColor(target_rgb, cv2.COLOR_RGB2GRAY)
    colours = render_rgb[mask].astype(np.float64)
    mean = colours.mean(axis=0)
    _, _, vt = np.linalg.svd(colours - mean, full_matrices=False)
    axis = vt[0] * np.sign(vt[0].sum() or 1.0)  # keep "brighter" pointing up

    def project(image: np.ndarray) -> np.ndarray:
        values = (image.astype(np.float64) - mean) @ axis
        return np.clip(values / np.sqrt(3.0) + 128.0, 0, 255).astype(np.uint8)

    return project(render_rgb), project(target_rgb)


def _masked_ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Normalised cross-correlation of two grey images over ``mask`` (-1 when undefined).

    Lighting differs between the render (fixed) and the camera image, so a gain- and
    offset-invariant measure is what says whether the texture lines up."""
    if mask.sum() < 2:
        return -1.0
    x = a[mask].astype(np.float64)
    y = b[mask].astype(np.float64)
    x -= x.mean()
    y -= y.mean()
    denom = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / denom) if denom > 0 else -1.0


def _gain_matched(render_gray: np.ndarray, target_gray: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``render_gray`` with gain and offset matched to the target over ``mask``.

    The render uses fixed lighting, the camera image whatever light the scene had; DIS's
    patch mean normalisation absorbs an offset but not a gain, so both are matched here."""
    render = render_gray.astype(np.float32)
    target = target_gray.astype(np.float32)
    r_mean, r_std = render[mask].mean(), render[mask].std()
    t_mean, t_std = target[mask].mean(), target[mask].std()
    gain = t_std / max(r_std, 1.0)
    return np.clip((render - r_mean) * gain + t_mean, 0, 255).astype(np.uint8)


def _template_shift(render_gray: np.ndarray, target_gray: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Integer 2D shift (dx, dy) of the rendered object in the target, by masked normalised
    cross-correlation of the render's bounding box over the target crop: a coarse start for
    DIS when the initial pose is off by more than its pyramid handles."""
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    size = mask.shape[0]
    pad = size // 4
    target = cv2.copyMakeBorder(target_gray, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    templ = render_gray[y0:y1, x0:x1]
    templ_mask = mask[y0:y1, x0:x1].astype(np.uint8) * 255
    scores = cv2.matchTemplate(target, templ, cv2.TM_CCORR_NORMED, mask=templ_mask)
    _, _, _, best = cv2.minMaxLoc(np.nan_to_num(scores, nan=-1.0))
    return np.array([best[0] - pad - x0, best[1] - pad - y0], dtype=np.float32)
