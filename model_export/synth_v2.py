"""Generator v2: realistic target images of household-like objects, for training and synth-v2.

v1 (:mod:`model_export.synth`) draws 600 fixed vertex-coloured blobs over smooth colour noise,
one camera, one light: a narrow world the network learned too well.  v2 widens every axis of
the target image while the service's side stays exactly as it is served (the render at the
initial pose: the mesh with its texture, the fixed lighting, a black background):

- **objects**: a fresh object per sample, drawn from one 40-bit seed
  (:func:`make_generated_object`): a household-like shape family (:mod:`model_export.families`:
  boxes, cans, bottles, mugs, bowls, organic shapes, tools, blobs; 4-35 cm) with a UV-mapped image
  texture (:mod:`model_export.textures`: noise, wood, marble, fabric, stripes, checks, printed
  labels, photos; about a third weakly textured, a fifth one flat colour) and a material from
  matte to metallic.  Geometrically symmetric shapes painted one flat colour carry their
  symmetries (the loss and ADD-S use them); textured ones are not symmetric in appearance.
- **scenes**: the object stands on (or floats above) a textured support plane in front of a
  textured wall or a photo; 0-3 other generated objects occlude it from the front and up to 3
  stand beside it; the object may be truncated by the image border.
- **light**: ambient plus 1-3 directional, point and spot lights of colour temperatures from
  2 700 to 7 500 K.  (pyrender's shadow maps exist for directional lights only and double the
  render time; v2 renders without shadows.)
- **camera**: per-sample intrinsics (fx in 450-750 px, fy within 3 % of it, the principal point
  up to 30 px off centre), 640x480 or 1280x720 images, the camera pitched 10-70 deg down at the
  support plane, objects 0.3-1.5 m away (closer when small, so that they span >= 40 px).
- **sensor**: auto-exposure, white balance and gamma shifts, vignetting, motion and defocus blur, shot and
  read noise, JPEG at quality 50-95.

Held out for the synth-v2 benchmark: the shape family ``tool``, the texture family ``marble``,
a disjoint set of photos, and object seeds from :data:`BENCHMARK_OBJECT_SEED_OFFSET` on, so
training never sees a benchmark object, and whether an object seed is held out is a property of
the seed alone (evaluation rebuilds every object from it).

Everything is a function of ``(split seed, shard index, sample index)``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Hashable, NamedTuple, Sequence

import cv2
import numpy as np
import trimesh
from PIL import Image

from model_export.families import SHAPE_FAMILIES, FamilyShape, make_family_shape, sample_family
from model_export.sampling import encode_scene_depth, random_rotation, sample_initial_pose
from model_export.shapes import sample_surface_points
from model_export.textures import APPEARANCE_CLASSES, Appearance, photo_background, sample_appearance
from service.geometry import Crop, compute_crop, make_pose, warp_to_crop
from service.rendering import FIXED_LIGHTING, Renderer, SceneItem, import_pyrender, make_program_cache

NUM_POINTS = 1000  # model points per sample for the point-matching loss (as v1)
MAX_SYMMETRIES = 64  # per sample (as BOP shards): identity first, padded with the identity
CONTINUOUS_SYMMETRY_STEPS = 32  # 11.25 deg: coarse enough to pick the nearest equivalent pose
BENCHMARK_OBJECT_SEED_OFFSET = 2**40  # object seeds >= this are benchmark objects (held-out families)
GENERATOR_VERSION = 2  # stored per sample as ``generator``: evaluation rebuilds objects with it
IMAGE_SIZES = ((640, 480), (1280, 720))
MAX_PLACEMENT_ATTEMPTS = 100
MAX_OBJECT_DRAWS = 5  # objects tried per sample before the sample fails
# what a v2 sample stores beyond v1's keys (model_export.synth.SHARD_KEYS)
V2_KEYS = ("symmetries", "symmetric", "appearance_class", "family", "generator")
POOL_SIZE = 24  # distractor objects and background textures per shard, reused across its samples
BACKDROP_HALF_SIZE_M = 4.0  # support planes and walls: 8 m squares, wider than any view of them

# OpenGL camera looks down -z with y up; OpenCV's looks down +z with y down.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class V2Config:
    """What generator v2 draws from (the ranges of the module docstring)."""

    crop_size: int = 128
    crop_scale: tuple[float, float] = (1.1, 1.4)  # random in training; the benchmark fixes 1.2
    held_out: bool = False  # benchmark objects, textures and photos
    distance_m: tuple[float, float] = (0.3, 1.5)
    min_projected_px: float = 40.0  # the object's diameter in the image at least this
    focal_px: tuple[float, float] = (450.0, 750.0)
    principal_offset_px: float = 30.0
    large_image_share: float = 0.3  # share of 1280x720 images (the rest 640x480)
    pitch_deg: tuple[float, float] = (10.0, 70.0)  # camera looking down at the support plane
    support_plane_prob: float = 0.85
    standing_prob: float = 0.6  # the object rests on the plane (else floats above it, any rotation)
    wall_prob: float = 0.5  # a textured wall behind (else a photo background)
    occluder_prob: float = 0.55
    occluder_count: tuple[int, int] = (1, 4)  # [low, high) in a scene that has occluders
    occluder_spread: float = 0.45  # std of an occluder's lateral offset, in object diameters
    distractor_count: tuple[int, int] = (0, 4)
    min_visible: float = 0.15
    rot_noise_deg: float = 15.0
    rot_noise_max_deg: float = 45.0
    trans_noise_m: tuple[float, float, float] = (0.01, 0.01, 0.05)


def synth_v2_config() -> V2Config:
    """The synth-v2 benchmark: held-out objects and photos, the fixed inference crop scale."""
    return V2Config(held_out=True, crop_scale=(1.2, 1.2))


def occluded_v2_config() -> V2Config:
    """Training scenes with occluders in every one, nearer the centre: the < 0.7 visible bins."""
    return V2Config(occluder_prob=1.0, occluder_spread=0.3)


# ----------------------------------------------------------------------------- objects


@dataclass(frozen=True)
class GeneratedObject:
    """One v2 object, a function of its seed: a textured mesh (metres, bounding-box centred),
    its model points, diameter, appearance class and symmetries."""

    seed: int
    shape: FamilyShape
    appearance: Appearance
    mesh: trimesh.Trimesh  # UV-textured (TextureVisuals): what a catalog would load from a GLB
    geometry: trimesh.Trimesh  # the same surface without texture, for depth-only renders
    points: np.ndarray  # (NUM_POINTS, 3) float32, object frame
    symmetries: np.ndarray  # (MAX_SYMMETRIES, 4, 4) float32, identity first then padding
    symmetric: bool

    @property
    def family(self) -> str:
        return self.shape.family

    @property
    def diameter(self) -> float:
        return self.shape.diameter


def make_generated_object(seed: int) -> GeneratedObject:
    """The object of ``seed`` (deterministic); seeds from BENCHMARK_OBJECT_SEED_OFFSET on are
    drawn from every family (held-out ones included), others from the training families."""
    held_out = seed >= BENCHMARK_OBJECT_SEED_OFFSET
    rng = np.random.default_rng([seed, 0x5EED2])
    family = sample_family(rng, held_out)
    shape = make_family_shape(int(rng.integers(0, 2**31)), family)
    appearance = sample_appearance(rng, held_out)
    mesh = shape.trimesh()
    mesh.visual = trimesh.visual.TextureVisuals(uv=shape.uv, image=Image.fromarray(appearance.image))
    points = sample_surface_points(mesh, NUM_POINTS, seed=int(seed % 2**32))
    # Symmetric in appearance only when painted one colour: a textured can is not symmetric.
    transforms = symmetry_transforms(shape) if appearance.cls == "flat" else [np.eye(4)]
    return GeneratedObject(seed=seed, shape=shape, appearance=appearance, mesh=mesh, geometry=shape.trimesh(),
                           points=points,
                           symmetries=padded_symmetries(transforms), symmetric=len(transforms) > 1)


def symmetry_transforms(shape: FamilyShape) -> list[np.ndarray]:
    """Object-frame transforms mapping the shape onto itself, identity first: the discrete ones,
    and rotations about the continuous axis in CONTINUOUS_SYMMETRY_STEPS steps, combined."""
    discrete = [np.eye(4)] + list(shape.discrete_symmetries)
    if shape.symmetric_axis is None:
        return discrete
    turns = [make_pose(axis_angle_rotation(shape.symmetric_axis, 2 * np.pi * k / CONTINUOUS_SYMMETRY_STEPS), np.zeros(3))
             for k in range(CONTINUOUS_SYMMETRY_STEPS)]
    return [d @ t for d in discrete for t in turns]


def padded_symmetries(transforms: Sequence[np.ndarray]) -> np.ndarray:
    """(MAX_SYMMETRIES, 4, 4) float32: ``transforms`` (evenly thinned beyond the maximum), then
    the identity as padding."""
    transforms = list(transforms)
    if len(transforms) > MAX_SYMMETRIES:
        transforms = [transforms[i] for i in np.linspace(0, len(transforms) - 1, MAX_SYMMETRIES).round().astype(int)]
    out = np.tile(np.eye(4, dtype=np.float32), (MAX_SYMMETRIES, 1, 1))
    out[:len(transforms)] = np.asarray(transforms, dtype=np.float32)
    return out


def axis_angle_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return cv2.Rodrigues((np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * angle).reshape(3, 1))[0]


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perpendicular = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return axis_angle_rotation(perpendicular, np.pi)
    return axis_angle_rotation(axis, float(np.arctan2(s, c)))


# ----------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Light:
    kind: str  # "directional" | "point" | "spot"
    colour: tuple[float, float, float]
    intensity: float
    position: np.ndarray  # camera frame (OpenCV), metres; unused for directional
    direction: np.ndarray  # camera frame unit vector the light shines along
    cone: tuple[float, float] = (0.3, 0.6)  # spot: inner, outer cone angles (rad)


@dataclass
class Placed:
    """A mesh at an object-to-camera pose (OpenCV frame) with its target-image material.
    ``key`` names meshes that recur (a shard's pool objects and backdrops): they stay uploaded
    to the GL context; None = a one-off mesh, uploaded for one render."""

    key: Hashable | None
    mesh: trimesh.Trimesh
    pose: np.ndarray
    texture: np.ndarray  # (S, S, 3) uint8 base colour
    metallic: float
    roughness: float


class SceneRenderer:
    """The realistic target image: textured objects, plane and wall, several lights.

    One persistent pyrender scene: recurring meshes keep their nodes (hidden when unused, as in
    :class:`service.rendering.Renderer`) so their textures are uploaded once; one-off meshes and
    the lights are added for one render and removed (pyrender frees what a scene no longer
    holds).  Bounded by the shard's pools.
    """

    def __init__(self, width: int, height: int) -> None:
        pr = import_pyrender()
        self._pr = pr
        self._renderer = pr.OffscreenRenderer(width, height)
        self._renderer._renderer._program_cache = make_program_cache(pr)
        self._scene = pr.Scene(bg_color=(0.0, 0.0, 0.0, 0.0))
        self._camera = pr.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=0.01, zfar=20.0)
        self._scene.add(self._camera, pose=np.eye(4))
        self._meshes: dict[Hashable, object] = {}  # key -> pyrender.Mesh
        self._nodes: dict[tuple[Hashable, int], object] = {}  # (key, instance) -> node

    def _mesh(self, item: Placed):
        pr = self._pr
        if item.key is not None and item.key in self._meshes:
            return self._meshes[item.key]
        material = pr.MetallicRoughnessMaterial(
            baseColorTexture=pr.Texture(source=item.texture, source_channels="RGB"),
            metallicFactor=float(item.metallic), roughnessFactor=float(item.roughness))
        mesh = pr.Mesh.from_trimesh(item.mesh, material=material, smooth=False)
        if item.key is not None:
            self._meshes[item.key] = mesh
        return mesh

    def render(self, items: Sequence[Placed], lights: Sequence[Light], ambient: np.ndarray, K: np.ndarray,
               width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres, 0 = nothing) of the scene."""
        pr, scene = self._pr, self._scene
        # Principal point +0.5 px: pyrender's pixel centres are at half-integers (service.rendering).
        cam = self._camera
        cam.fx, cam.fy, cam.cx, cam.cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
        scene.ambient_light = np.asarray(ambient, dtype=np.float64)
        for node in self._nodes.values():
            node.mesh.is_visible = False
        temporary, shown, counts = [], [], {}
        for item in items:
            mesh = self._mesh(item)
            if item.key is None:
                temporary.append(scene.add(mesh, pose=_CV_TO_GL @ item.pose))
                continue
            instance = counts.get(item.key, 0)
            counts[item.key] = instance + 1
            node = self._nodes.get((item.key, instance))
            if node is None:
                node = self._nodes[(item.key, instance)] = scene.add(mesh, pose=np.eye(4))
            scene.set_pose(node, _CV_TO_GL @ item.pose)
            shown.append(node)
        for node in shown:
            node.mesh.is_visible = True
        # nodes sharing a mesh with a shown one but not asked for: parked behind the camera
        shown_ids = {id(n) for n in shown}
        for node in self._nodes.values():
            if id(node) not in shown_ids and node.mesh.is_visible:
                scene.set_pose(node, _BEHIND_CAMERA)
        for light in lights:
            colour = np.asarray(light.colour, dtype=np.float64)
            if light.kind == "directional":
                source = pr.DirectionalLight(color=colour, intensity=light.intensity)
            elif light.kind == "point":
                source = pr.PointLight(color=colour, intensity=light.intensity)
            else:
                source = pr.SpotLight(color=colour, intensity=light.intensity, innerConeAngle=light.cone[0],
                                      outerConeAngle=light.cone[1])
            temporary.append(scene.add(source, pose=_CV_TO_GL @ _look_pose(light.position, light.direction)))
        if width > self._renderer.viewport_width or height > self._renderer.viewport_height:
            self._renderer.viewport_width = max(width, self._renderer.viewport_width)
            self._renderer.viewport_height = max(height, self._renderer.viewport_height)
        try:
            rgb, depth = self._renderer.render(scene)
        finally:
            for node in temporary:
                scene.remove_node(node)
        # a smaller request uses the viewport's top-left corner (the intrinsics are unchanged)
        return (np.ascontiguousarray(rgb[:height, :width, :3]),
                np.ascontiguousarray(depth[:height, :width], dtype=np.float32))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None


_BEHIND_CAMERA = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 1e3], [0, 0, 0, 1.0]])  # GL: +z is behind


def _look_pose(position: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """OpenCV-frame node pose P of a light at ``position`` shining along ``direction``.

    pyrender lights shine along their node's GL -z axis; a node placed at ``_CV_TO_GL @ P``
    has that axis at ``-P[:3, 2]`` in the OpenCV frame, so P's third column is -direction."""
    z = -np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = position
    return pose


def kelvin_to_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate sRGB colour of a black body (Tanner Helland's fit), normalised to max 1."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip([r, g, b], 1.0, 255.0)
    return tuple(float(c) for c in rgb / rgb.max())


def _quad(centre: np.ndarray, u_axis: np.ndarray, v_axis: np.ndarray, half_size: float, uv_scale: float,
          uv_offset: np.ndarray) -> trimesh.Trimesh:
    """A square of side 2 * half_size spanned by unit axes, facing u x v, with tiled UVs
    (``uv_scale`` texture repeats across it; pyrender samples with REPEAT wrapping)."""
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    vertices = centre + half_size * (corners[:, :1] * u_axis + corners[:, 1:] * v_axis)
    uv = (corners + 1) / 2 * uv_scale + uv_offset
    mesh = trimesh.Trimesh(vertices=vertices, faces=np.array([[0, 1, 2], [0, 2, 3]]), process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    return mesh


# ----------------------------------------------------------------------------- sensor


def apply_sensor(image: np.ndarray, rng: np.random.Generator, centre: np.ndarray | None = None,
                 radius: float | None = None) -> np.ndarray:
    """A camera between the rendered radiance and the stored image: auto-exposure (the mean
    level drawn in 0.3-0.55, the gain within 0.5-4), white balance and gamma,
    vignetting (about ``centre`` at ``radius`` px, by default the image's own centre and half
    diagonal), motion or defocus blur, shot + read noise, JPEG.  (H, W, 3) uint8 -> same."""
    h, w = image.shape[:2]
    centre = np.array([(w - 1) / 2, (h - 1) / 2]) if centre is None else centre
    radius = np.hypot(w, h) / 2 if radius is None else radius
    img = image.astype(np.float32) / 255.0
    # auto-exposure: a camera brings the mean level near mid-grey however weak the lights were
    exposure = np.clip(rng.uniform(0.3, 0.55) / max(float(img.mean()), 1e-3), 0.5, 4.0)
    img *= rng.uniform(0.85, 1.15, size=3).astype(np.float32) * np.float32(rng.uniform(0.8, 1.2) * exposure)
    img = np.clip(img, 0, 1) ** np.float32(rng.uniform(0.8, 1.25))
    if rng.random() < 0.5:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - np.float32(centre[0])) ** 2 + (yy - np.float32(centre[1])) ** 2) / np.float32(radius**2)
        img *= (1 - np.float32(rng.uniform(0.1, 0.45)) * r2)[..., None]
    blur = rng.random()
    if blur < 0.25:  # motion: a line kernel at a random angle
        length = int(rng.integers(3, 12))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (length, length))
        img = cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-6))
    elif blur < 0.45:  # defocus: a disc
        radius = float(rng.uniform(0.8, 2.5))
        size = 2 * int(np.ceil(radius)) + 1
        kernel = np.zeros((size, size), np.float32)
        cv2.circle(kernel, (size // 2, size // 2), int(round(radius)), 1.0, -1)
        img = cv2.filter2D(img, -1, kernel / kernel.sum())
    # Shot noise grows with the signal (Poisson, Gaussian-approximated), read noise does not.
    shot, read = float(rng.uniform(0.0, 0.02)), float(rng.uniform(0.002, 0.02))
    noise = np.empty(img.shape, np.float32)
    cv2.setRNGSeed(int(rng.integers(0, 2**31)))
    cv2.randn(noise, 0.0, 1.0)
    img = img + noise * np.sqrt(shot * shot * np.clip(img, 0, 1) + read * read)
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.85:
        quality = int(rng.integers(50, 96))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


# ----------------------------------------------------------------------------- windows

WINDOW_MAX_PX = 320  # the training render's side at most (its viewport is fixed: resizing costs)
WINDOW_OVERSAMPLING = 2.0  # render px per crop px at most: the crop is resampled from it
WINDOW_MARGIN_PX = 8  # camera-image px around the crop and the object (blur kernels reach that far)


@dataclass(frozen=True)
class Window:
    """The part of the camera image that is rendered: ``affine`` (3x3, a scale plus shift)
    maps camera-image pixels to window pixels, like a crop's (pixel centres at integers)."""

    affine: np.ndarray
    width: int
    height: int

    @property
    def scale(self) -> float:
        return float(self.affine[0, 0])


def render_window(K: np.ndarray, crop, vertices: np.ndarray, pose_gt: np.ndarray, width: int,
                  height: int) -> Window | None:
    """Training samples keep only the crop of the camera image, so only the part the crop and
    the object's true projection cover is rendered (the visible fraction needs the latter), at
    no more than WINDOW_OVERSAMPLING render pixels per crop pixel.  None when that part lies
    outside the image."""
    cam = vertices @ pose_gt[:3, :3].T + pose_gt[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    bx0, by0, bx1, by1 = crop.box_xyxy
    x0 = max(0.0, min(bx0, uv[:, 0].min() + 0.5) - WINDOW_MARGIN_PX)
    y0 = max(0.0, min(by0, uv[:, 1].min() + 0.5) - WINDOW_MARGIN_PX)
    x1 = min(float(width), max(bx1, uv[:, 0].max() + 0.5) + WINDOW_MARGIN_PX)
    y1 = min(float(height), max(by1, uv[:, 1].max() + 0.5) + WINDOW_MARGIN_PX)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    box_side = bx1 - bx0
    scale = min(1.0, WINDOW_OVERSAMPLING * crop.size / box_side, WINDOW_MAX_PX / max(x1 - x0, y1 - y0))
    # window pixel j has its centre at edge coordinate x0 + (j + 0.5) / scale (as in compute_crop)
    affine = np.array([[scale, 0.0, (0.5 - x0) * scale - 0.5], [0.0, scale, (0.5 - y0) * scale - 0.5], [0, 0, 1.0]])
    return Window(affine, max(1, int(np.ceil((x1 - x0) * scale))), max(1, int(np.ceil((y1 - y0) * scale))))


# ----------------------------------------------------------------------------- samples


class VisibleView(NamedTuple):
    """One arrangement in which the object is visible enough: what a sample is made from."""

    key: str  # the object's mesh key in the renderers' caches
    pose_gt: np.ndarray  # (4, 4) object -> camera
    pose_init: np.ndarray  # (4, 4) the perturbed start
    crop: Crop  # around the initial pose
    window: Window  # the part of the camera image that was rendered
    rgb: np.ndarray  # (h, w, 3) the window's scene render, before the background photo and sensor
    depth: np.ndarray  # (h, w) metres, 0 where nothing was drawn
    visib_fract: float


class V2SampleGenerator:
    """Renders v2 samples; owns GL contexts, so one generator per process.

    ``pool_seed`` seeds the shard's pool of distractor objects and background textures (built
    lazily, each a function of the pool seed and its index), so a sample depends only on its own
    rng and the shard it is in.  ``image_size`` fixes the camera image size for every sample
    (full-image shards stack their images); None draws it per sample.
    """

    def __init__(self, cfg: V2Config, pool_seed: Sequence[int] = (0,), image_size: tuple[int, int] | None = None) -> None:
        self.cfg = cfg
        self.image_size = image_size
        self.pool_seed = tuple(int(s) for s in pool_seed)
        self.scene_renderer = SceneRenderer(*(image_size or (WINDOW_MAX_PX, WINDOW_MAX_PX)))
        # Separate contexts because pyrender draws its whole viewport whatever the size asked:
        # depth-only renders of the object alone (untextured: nothing to upload) at window size,
        # and the service's render at the initial pose at crop size.
        self.depth_renderer = Renderer(*(image_size or (WINDOW_MAX_PX, WINDOW_MAX_PX)), max_meshes=4)
        self.source_renderer = Renderer(cfg.crop_size, cfg.crop_size, max_meshes=4)
        self._pool_objects: dict[int, GeneratedObject] = {}
        self._pool_textures: dict[int, np.ndarray] = {}

    # -- pools (deterministic per index) --

    def pool_object(self, index: int) -> GeneratedObject:
        if index not in self._pool_objects:
            rng = np.random.default_rng([*self.pool_seed, 1, index])
            offset = BENCHMARK_OBJECT_SEED_OFFSET if self.cfg.held_out else 0
            self._pool_objects[index] = make_generated_object(offset + int(rng.integers(0, 2**40)))
        return self._pool_objects[index]

    def _pool_texture(self, index: int) -> np.ndarray:
        if index not in self._pool_textures:
            rng = np.random.default_rng([*self.pool_seed, 2, index])
            self._pool_textures[index] = sample_appearance(rng, self.cfg.held_out).image
        return self._pool_textures[index]

    # -- one sample --

    def generate(self, rng: np.random.Generator, full_image: bool = False) -> dict:
        cfg = self.cfg
        offset = BENCHMARK_OBJECT_SEED_OFFSET if cfg.held_out else 0
        obj = make_generated_object(offset + int(rng.integers(0, 2**40)))
        width, height = self.image_size or IMAGE_SIZES[int(rng.random() < cfg.large_image_share)]
        K = self.camera(rng, width, height)
        up = self.up_direction(rng)
        for _draw in range(MAX_OBJECT_DRAWS):
            view = self._visible_view(rng, obj, K, width, height, up, full_image)
            if view is not None:
                break
            # this object cannot be shown visible enough here (a large one among the occluder-dense
            # split's occluders, say): draw another rather than stop the shard; samples whose first
            # object fits are unchanged by this
            obj = make_generated_object(offset + int(rng.integers(0, 2**40)))
        else:
            raise RuntimeError(f"could not place a sufficiently visible object: {MAX_OBJECT_DRAWS} objects, "
                               f"{MAX_PLACEMENT_ATTEMPTS} arrangements each")
        key, pose_gt, pose_init, crop, window, rgb, depth, visib_fract = view  # a VisibleView
        if not (depth > 0).all():  # where no geometry was drawn: a photo
            background = photo_background(rng, window.width, window.height, cfg.held_out)
            rgb = np.where((depth > 0)[..., None], rgb, background)
        # the vignetting is centred on the camera image, wherever the window lies in it
        centre = (window.affine @ np.array([(width - 1) / 2, (height - 1) / 2, 1.0]))[:2]
        image = apply_sensor(rgb, rng, centre=centre, radius=window.scale * np.hypot(width, height) / 2)
        crop_of_window = replace(crop, affine=crop.affine @ np.linalg.inv(window.affine))
        source = self.source_renderer.render([SceneItem(key, obj.mesh, pose_init)], crop.K_crop, cfg.crop_size,
                                      cfg.crop_size, lighting=FIXED_LIGHTING)
        sample = {
            "target": warp_to_crop(image, crop_of_window),
            "source": source.rgb,
            "source_depth": source.depth,
            "K_crop": crop.K_crop.astype(np.float32),
            "K": K.astype(np.float32),
            "pose_init": pose_init.astype(np.float32),
            "pose_gt": pose_gt.astype(np.float32),
            "points": obj.points.astype(np.float32),
            "diameter": np.float32(obj.diameter),
            "visib_fract": np.float32(visib_fract),
            "shape_seed": np.int64(obj.seed),
            "symmetries": obj.symmetries,
            "symmetric": np.bool_(obj.symmetric),
            "appearance_class": np.int8(APPEARANCE_CLASSES.index(obj.appearance.cls)),
            "family": np.int8(SHAPE_FAMILIES.index(obj.family)),
            "generator": np.int8(GENERATOR_VERSION),
        }
        if full_image:
            sample["image"] = image
            sample["scene_depth"] = encode_scene_depth(depth)
        return sample

    def _visible_view(self, rng: np.random.Generator, obj: GeneratedObject, K: np.ndarray, width: int, height: int,
                      up: np.ndarray, full_image: bool) -> VisibleView | None:
        """Arrange the scene until the object is at least ``min_visible`` visible; None after
        ``MAX_PLACEMENT_ATTEMPTS`` arrangements."""
        cfg = self.cfg
        key = f"v2-{obj.seed}"
        for _attempt in range(MAX_PLACEMENT_ATTEMPTS):
            placement = self.place(rng, obj, K, width, height, up)
            if placement is None:
                continue
            pose_gt, items, lights, ambient = placement
            pose_init = sample_initial_pose(pose_gt, rng, cfg)
            crop = compute_crop(K, pose_init, obj.points, cfg.crop_size, scale=float(rng.uniform(*cfg.crop_scale)))
            window = (Window(np.eye(3), width, height) if full_image
                      else render_window(K, crop, obj.shape.vertices, pose_gt, width, height))
            if window is None:
                continue
            K_win = window.affine @ K
            shape_only = SceneItem(key, obj.geometry, pose_gt)
            obj_only = self.depth_renderer.render([shape_only], K_win, window.width, window.height, depth_only=True)
            if not obj_only.mask.any():
                continue
            rgb, depth = self.scene_renderer.render(items, lights, ambient, K_win, window.width, window.height)
            # the object's own surface where the scene's nearest surface is the object (1 mm:
            # the support plane touches a standing object's lowest point)
            visible = obj_only.mask & (np.abs(depth - obj_only.depth) < 1e-3)
            total = self._full_projection_area(shape_only, obj.shape.vertices, K)
            visib_fract = min(1.0, float(visible.sum()) / window.scale**2 / max(total, 1.0))
            if visib_fract >= cfg.min_visible:
                return VisibleView(key, pose_gt, pose_init, crop, window, rgb, depth, visib_fract)
        return None

    def camera(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        cfg = self.cfg
        fx = rng.uniform(*cfg.focal_px)
        fy = fx * rng.uniform(0.97, 1.03)
        cx = width / 2 + rng.uniform(-cfg.principal_offset_px, cfg.principal_offset_px)
        cy = height / 2 + rng.uniform(-cfg.principal_offset_px, cfg.principal_offset_px)
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])

    def up_direction(self, rng: np.random.Generator) -> np.ndarray:
        """The world's up in the camera frame (OpenCV: y down): a camera pitched down by
        ``pitch`` sees up as (0, -cos, -sin), then rolled a little about its optical axis."""
        pitch = np.radians(rng.uniform(*self.cfg.pitch_deg))
        roll = np.radians(rng.uniform(-10, 10))
        up = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])
        return axis_angle_rotation(np.array([0.0, 0, 1]), roll) @ up

    def place(self, rng, obj: GeneratedObject, K, width, height, up):
        """One random arrangement: (object pose, target-image items, lights, ambient) or None."""
        cfg = self.cfg
        d = obj.diameter
        far = min(cfg.distance_m[1], K[0, 0] * d / cfg.min_projected_px)
        near = max(cfg.distance_m[0], K[0, 0] * d / (0.8 * min(width, height)))  # not larger than the image
        if far <= near:
            far = near * 1.05
        z = rng.uniform(near, far)
        u, v = rng.uniform(0, width), rng.uniform(0, height)  # anywhere: some are truncated
        centre = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        has_plane = rng.random() < cfg.support_plane_prob
        standing = has_plane and rng.random() < cfg.standing_prob
        if standing:  # the shape's up axis along the world's up, a random turn about it
            rotation = axis_angle_rotation(up, rng.uniform(0, 2 * np.pi)) @ _rotation_between(obj.shape.up_axis, up)
        else:
            rotation = random_rotation(rng)
        pose_gt = make_pose(rotation, centre)
        items = [Placed(None, obj.mesh, pose_gt, obj.appearance.image, obj.appearance.metallic, obj.appearance.roughness)]
        lowest = float((obj.shape.vertices @ rotation.T @ up).min())  # object's lowest point along up
        plane_point = centre + up * (lowest - (0.0 if standing else rng.uniform(0.0, 0.3)))
        if has_plane and float(np.dot(-plane_point, up)) > 0.05:  # the camera is above the plane
            items.append(self._backdrop(rng, plane_point, up))
        else:
            has_plane = False
        if rng.random() < cfg.wall_prob:
            forward = np.array([0.0, 0, 1]) - up * up[2]
            forward /= np.linalg.norm(forward)
            wall_point = centre + forward * rng.uniform(0.2, 1.2)
            items.append(self._backdrop(rng, wall_point, -forward))
        if rng.random() < cfg.occluder_prob:  # between the camera and the object
            for _ in range(int(rng.integers(*cfg.occluder_count))):
                occ_index = int(rng.integers(0, POOL_SIZE))
                occ = self.pool_object(occ_index)
                lateral = rng.normal(scale=d * cfg.occluder_spread, size=3)
                lateral -= centre * np.dot(lateral, centre) / np.dot(centre, centre)
                position = centre * rng.uniform(0.55, 0.9) + lateral
                items.append(Placed(("object", occ_index), occ.mesh, make_pose(random_rotation(rng), position),
                                    occ.appearance.image, occ.appearance.metallic, occ.appearance.roughness))
        if has_plane:  # distractors standing on the plane around the object
            side = np.cross(up, centre / np.linalg.norm(centre))
            side /= np.linalg.norm(side)
            depthwise = np.cross(side, up)
            for _ in range(int(rng.integers(*cfg.distractor_count))):
                other_index = int(rng.integers(0, POOL_SIZE))
                other = self.pool_object(other_index)
                turn = axis_angle_rotation(up, rng.uniform(0, 2 * np.pi)) @ _rotation_between(other.shape.up_axis, up)
                offset = (side * rng.choice([-1, 1]) * rng.uniform(0.6, 2.5) + depthwise * rng.uniform(-1.5, 2.5))
                base = plane_point + offset * (d + other.diameter) / 2
                lift = -float((other.shape.vertices @ turn.T @ up).min())
                items.append(Placed(("object", other_index), other.mesh, make_pose(turn, base + up * lift),
                                    other.appearance.image, other.appearance.metallic, other.appearance.roughness))
        lights, ambient = self._lights(rng, centre, up)
        return pose_gt, items, lights, ambient

    def _backdrop(self, rng, point: np.ndarray, normal: np.ndarray) -> Placed:
        """A large textured square through ``point`` facing ``normal`` (a table or a wall),
        turned about its normal and shifted within its plane so that the pool's few textures
        land differently every time."""
        index = int(rng.integers(0, POOL_SIZE))
        texture, tile_m = self._pool_backdrop(index)
        helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
        u_axis = np.cross(normal, helper)
        u_axis /= np.linalg.norm(u_axis)
        v_axis = np.cross(normal, u_axis)
        angle = rng.uniform(0, 2 * np.pi)
        u_axis, v_axis = np.cos(angle) * u_axis + np.sin(angle) * v_axis, -np.sin(angle) * u_axis + np.cos(angle) * v_axis
        shift = rng.uniform(-tile_m, tile_m, size=2)
        pose = make_pose(np.stack([u_axis, v_axis, normal], axis=1), point + shift[0] * u_axis + shift[1] * v_axis)
        return Placed(("backdrop", index), self._backdrop_mesh(tile_m), pose, texture, 0.0, 0.8)

    def _pool_backdrop(self, index: int) -> tuple[np.ndarray, float]:
        """The pool's backdrop texture ``index`` and the side of one texture tile (metres)."""
        tile = float(np.random.default_rng([*self.pool_seed, 3, index]).uniform(0.2, 1.5))
        return self._pool_texture(index), tile

    @staticmethod
    def _backdrop_mesh(tile_m: float) -> trimesh.Trimesh:
        half = BACKDROP_HALF_SIZE_M
        return _quad(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), half, uv_scale=2 * half / tile_m,
                     uv_offset=np.zeros(2))

    def _lights(self, rng, centre: np.ndarray, up: np.ndarray) -> tuple[list[Light], np.ndarray]:
        lights = []
        for _ in range(int(rng.integers(1, 4))):
            kind = str(rng.choice(["directional", "point", "spot"], p=[0.4, 0.35, 0.25]))
            colour = kelvin_to_rgb(rng.uniform(2700, 7500))
            # from above and in front of the object, off to a side
            offset = up * rng.uniform(0.3, 1.5) + rng.normal(scale=0.6, size=3)
            offset[2] = -abs(offset[2]) - 0.1  # on the camera's side of the object
            position = centre + offset
            direction = (centre - position) / np.linalg.norm(centre - position)
            distance2 = float(np.dot(offset, offset))
            if kind == "directional":
                intensity = rng.uniform(1.5, 5.0)
            else:  # pyrender's point and spot intensities fall off with the distance squared
                intensity = rng.uniform(3.0, 15.0) * distance2
            inner = rng.uniform(0.15, 0.45)
            lights.append(Light(kind, colour, float(intensity), position, direction, (inner, inner + rng.uniform(0.1, 0.4))))
        ambient = rng.uniform(0.05, 0.4) * np.asarray(kelvin_to_rgb(rng.uniform(3500, 7500)))
        return lights, ambient

    def _full_projection_area(self, item: SceneItem, vertices: np.ndarray, K: np.ndarray) -> float:
        """The object's projected area in camera-image pixels, border-truncated parts included:
        rendered alone in a window around its whole projection, scaled to fit the viewport."""
        cam = vertices @ item.pose[:3, :3].T + item.pose[:3, 3]
        uv = cam[:, :2] / cam[:, 2:] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
        lo, hi = uv.min(axis=0) - 2, uv.max(axis=0) + 2
        side = max(self.depth_renderer.width, 1)
        scale = min(1.0, min(self.depth_renderer.width, self.depth_renderer.height) / float(np.max(hi - lo)))
        affine = np.array([[scale, 0, -lo[0] * scale], [0, scale, -lo[1] * scale], [0, 0, 1.0]])
        wide = self.depth_renderer.render([item], affine @ K, side, self.depth_renderer.height, depth_only=True)
        return float(wide.mask.sum()) / scale**2

    def close(self) -> None:
        self.scene_renderer.close()
        self.depth_renderer.close()
        self.source_renderer.close()
