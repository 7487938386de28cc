"""Generated test scenes of catalog objects (for the demo, the load tester and the tests).

A scene is a camera image of one or more objects on a cluttered background, optionally with
an occluding box, its intrinsics, the true poses and perturbed initial poses (the same noise
model as training: Euler N(0, sigma) per axis capped at 45 deg, translation N(0, (1, 1, 5) cm)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service import geometry as geo
from service.catalog import ObjectCatalog
from service.rendering import Lighting, Renderer, SceneItem

WIDTH, HEIGHT, FOCAL = 640, 480, 572.4


@dataclass
class Scene:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    K: np.ndarray
    object_ids: list[str]
    poses_gt: list[np.ndarray]
    poses_init: list[np.ndarray]


def perturb(pose: np.ndarray, rng: np.random.Generator, rot_sigma_deg: float = 15.0,
            trans_sigma_m: tuple[float, float, float] = (0.01, 0.01, 0.05), max_deg: float = 45.0) -> np.ndarray:
    while True:
        r = geo.euler_to_matrix(rng.normal(scale=np.radians(rot_sigma_deg), size=3))
        if geo.rotation_angle_deg(np.eye(3), r) <= max_deg:
            break
    t = pose[:3, 3] + rng.normal(scale=trans_sigma_m)
    t[2] = max(t[2], 0.15)
    return geo.make_pose(r @ pose[:3, :3], t)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def background(rng: np.random.Generator, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    import cv2  # noqa: PLC0415

    low = rng.uniform(0, 255, size=(6, 8, 3)).astype(np.float32)
    img = cv2.resize(low, (width, height), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)
    for _ in range(15):
        colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 150)), y + int(rng.integers(10, 150))), colour, -1)
    return img


def make_scene(catalog: ObjectCatalog, renderer: Renderer, rng: np.random.Generator, object_ids: list[str] | None = None,
               occluded: bool = False, rot_sigma_deg: float = 15.0, depth_range: tuple[float, float] = (0.45, 0.8)) -> Scene:
    """Objects spread over the image; ``occluded`` adds a grey box over the first object."""
    import trimesh  # noqa: PLC0415

    ids = object_ids or [str(rng.choice(catalog.ids()))]
    K = np.array([[FOCAL, 0, WIDTH / 2 - 0.5], [0, FOCAL, HEIGHT / 2 - 0.5], [0, 0, 1.0]])
    items, poses_gt = [], []
    for i, object_id in enumerate(ids):
        obj = catalog.get(object_id)
        z = rng.uniform(*depth_range)
        if len(ids) == 1:
            u, v = rng.uniform(0.3, 0.7) * WIDTH, rng.uniform(0.3, 0.7) * HEIGHT
        else:  # spread left to right
            u, v = (i + 0.5) / len(ids) * WIDTH, rng.uniform(0.35, 0.65) * HEIGHT
        t = np.array([(u - K[0, 2]) / FOCAL * z, (v - K[1, 2]) / FOCAL * z, z])
        pose = geo.make_pose(random_rotation(rng), t)
        poses_gt.append(pose)
        items.append(SceneItem(object_id, obj.mesh, pose))
    if occluded:
        box = trimesh.creation.box(extents=(0.05, 0.05, 0.01))
        box.visual.vertex_colors = np.array([110, 110, 120, 255], dtype=np.uint8)
        t = poses_gt[0][:3, 3] * 0.8 + np.array([rng.normal(scale=0.01), rng.normal(scale=0.01), 0])
        items.append(SceneItem("scene-occluder", box, geo.make_pose(np.eye(3), t)))
    light = Lighting(ambient=float(rng.uniform(0.4, 0.7)), directional=float(rng.uniform(1.5, 3.0)))
    rendered = renderer.render(items, K, WIDTH, HEIGHT, lighting=light)
    image = np.where(rendered.mask[..., None], rendered.rgb, background(rng))
    noise = rng.normal(scale=3.0, size=image.shape)
    image = np.clip(image + noise, 0, 255).astype(np.uint8)
    return Scene(image, K, ids, poses_gt, [perturb(p, rng, rot_sigma_deg) for p in poses_gt])
