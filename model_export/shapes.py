"""Procedural textured objects for synthetic training data and the demo objects.

Every shape is a function of one integer seed, so ``shape_seed`` identifies a shape forever:
training uses seeds ``[0, TRAIN_SHAPES)``, the ``synth-v1`` benchmark seeds from
``HELD_OUT_SHAPE_OFFSET`` on, which training never sees.

A shape is built from primitives (box, cylinder, cone, capsule, ellipsoid, torus, extruded
polygon), optionally a union of several, then deformed (taper, twist, bend, noise), subdivided
so that vertex colours can carry texture, and painted with a procedural 3D texture (sums of
oriented sinusoids, stripes, checkers and spots in a random palette).  Units: metres.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import trimesh
from shapely.geometry import Polygon  # trimesh's extrusion uses shapely

TRAIN_SHAPES = 600
HELD_OUT_SHAPE_OFFSET = 1_000_000


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)


def _primitive(rng: np.random.Generator) -> trimesh.Trimesh:
    kind = rng.choice(["box", "cylinder", "cone", "capsule", "ellipsoid", "torus", "extrusion"],
                      p=[0.2, 0.17, 0.1, 0.12, 0.14, 0.07, 0.2])
    if kind == "box":
        mesh = trimesh.creation.box(extents=rng.uniform(0.3, 1.0, size=3))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=rng.uniform(0.15, 0.5), height=rng.uniform(0.3, 1.0), sections=24)
    elif kind == "cone":
        mesh = trimesh.creation.cone(radius=rng.uniform(0.2, 0.5), height=rng.uniform(0.4, 1.0), sections=24)
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(height=rng.uniform(0.2, 0.7), radius=rng.uniform(0.1, 0.3), count=[16, 16])
    elif kind == "ellipsoid":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
        mesh.apply_scale(rng.uniform(0.4, 1.0, size=3))
    elif kind == "torus":
        mesh = trimesh.creation.torus(major_radius=0.35, minor_radius=rng.uniform(0.08, 0.18),
                                      major_sections=24, minor_sections=12)
    else:
        n = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, size=n))
        radii = rng.uniform(0.2, 0.5, size=n)
        if rng.random() < 0.5:  # star-like: alternate radii
            radii[::2] *= 0.5
        poly = Polygon(np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)).buffer(0)
        if poly.is_empty or poly.area < 1e-3:
            return trimesh.creation.box(extents=rng.uniform(0.3, 1.0, size=3))
        if poly.geom_type != "Polygon":
            poly = max(poly.geoms, key=lambda p: p.area)
        mesh = trimesh.creation.extrude_polygon(poly, height=rng.uniform(0.1, 0.6))
        mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def _deform(vertices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    v = vertices.copy()
    extent = np.ptp(v, axis=0).max() + 1e-9
    if rng.random() < 0.4:  # taper along z
        k = rng.uniform(-0.6, 0.6)
        s = 1.0 + k * v[:, 2] / extent
        v[:, :2] *= s[:, None]
    if rng.random() < 0.3:  # twist about z
        a = rng.uniform(-1.5, 1.5) * v[:, 2] / extent
        c, s = np.cos(a), np.sin(a)
        v[:, 0], v[:, 1] = c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]
    if rng.random() < 0.3:  # bend in the x-z plane
        v[:, 0] += rng.uniform(-0.5, 0.5) * (v[:, 2] / extent) ** 2 * extent
    if rng.random() < 0.4:  # low-frequency bumps
        d = rng.normal(size=(3, 3))
        phase = rng.uniform(0, 2 * np.pi, size=3)
        bump = np.sin(v @ d.T * (6.0 / extent) + phase).sum(axis=1, keepdims=True)
        centre = v.mean(axis=0)
        radial = (v - centre) / (np.linalg.norm(v - centre, axis=1, keepdims=True) + 1e-9)
        v += radial * bump * rng.uniform(0.01, 0.04) * extent
    return v


def _texture(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Procedural RGB (N, 3) in [0, 1] evaluated at object-frame points (scale ~ 1)."""
    n_waves = int(rng.integers(3, 8))
    field = np.zeros((len(points), 3))
    for _ in range(n_waves):
        direction = rng.normal(size=3)
        freq = rng.uniform(2.0, 30.0)
        phase = rng.uniform(0, 2 * np.pi)
        wave = np.sin(points @ direction * freq + phase)
        if rng.random() < 0.35:
            wave = np.sign(wave)  # stripes / checkers
        field += wave[:, None] * rng.normal(size=3)[None, :]
    if rng.random() < 0.5:  # spots
        centres = points[rng.integers(0, len(points), size=int(rng.integers(3, 12)))]
        d = np.min(np.linalg.norm(points[:, None, :] - centres[None], axis=-1), axis=1)
        field += (d < rng.uniform(0.05, 0.2))[:, None] * rng.normal(scale=2.0, size=3)[None, :]
    field = (field - field.mean(axis=0)) / (field.std(axis=0) + 1e-6)
    base = rng.uniform(0.15, 0.85, size=3)
    contrast = rng.uniform(0.1, 0.35)
    return np.clip(base + contrast * field, 0.0, 1.0)


def shape_rng(seed: int) -> np.random.Generator:
    """The draws of v1 shape ``seed``: its geometry (:func:`blob_geometry`), then its scale and texture."""
    return np.random.default_rng([seed, 7919])


def make_shape(seed: int, diameter_range: tuple[float, float] = (0.06, 0.28), max_faces: int = 6000) -> trimesh.Trimesh:
    """Textured (vertex-coloured) mesh for ``seed``, centred at its bbox centre, in metres."""
    rng = shape_rng(seed)
    vertices, faces = blob_geometry(rng, max_faces)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    diameter = mesh_diameter(mesh.vertices)
    mesh.apply_scale(rng.uniform(*diameter_range) / diameter)
    colours = _texture(mesh.vertices / (mesh_diameter(mesh.vertices) + 1e-9), rng)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=(colours * 255).astype(np.uint8))
    return mesh


def blob_geometry(rng: np.random.Generator, max_faces: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a v1 blob before its centring and final scale: a union of 1-4
    primitives, rotated, stretched, subdivided and deformed, drawn from ``rng`` (generator v2's
    blob family draws the same shapes from the same seeds)."""
    parts = []
    for i in range(int(rng.choice([1, 1, 2, 3, 4]))):
        part = _primitive(rng)
        if i > 0:
            part.apply_transform(_random_rotation(rng))
            part.apply_translation(rng.uniform(-0.35, 0.35, size=3))
        parts.append(part)
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_transform(_random_rotation(rng))
    mesh.apply_scale(rng.uniform(0.6, 1.4, size=3))
    # Subdivide so that vertex colours and deformations have resolution.
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=extent / 14, max_iter=6)
    if len(faces) > max_faces:
        vertices, faces = mesh.vertices, mesh.faces
        while len(faces) * 4 <= max_faces:
            vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    return _deform(np.asarray(vertices, dtype=np.float64), rng), np.asarray(faces, dtype=np.int64)


def mesh_diameter(vertices: np.ndarray) -> float:
    """Max pairwise distance (on the convex hull's vertices when there are many)."""
    pts = vertices
    if len(pts) > 400:
        try:
            pts = trimesh.convex.convex_hull(pts).vertices
        except Exception:  # degenerate hulls: fall back to a subsample
            pts = pts[:: max(1, len(pts) // 400)]
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    return float(d.max())


def sample_surface_points(mesh: trimesh.Trimesh, count: int, seed: int) -> np.ndarray:
    """``count`` points sampled uniformly on the surface (deterministic by seed)."""
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, dtype=np.float32)


class ShapeCache:
    """Meshes by shape seed, built on first use (``make_shape`` is deterministic, so a mesh
    dropped from the cache comes back identical); the ``max_meshes`` last used are kept."""

    def __init__(self, max_meshes: int = 64) -> None:
        self.max_meshes = max_meshes
        self._meshes: OrderedDict[int, trimesh.Trimesh] = OrderedDict()

    def get(self, seed: int) -> trimesh.Trimesh:
        if seed not in self._meshes:
            self._meshes[seed] = make_shape(seed)
            while len(self._meshes) > self.max_meshes:
                self._meshes.popitem(last=False)
        self._meshes.move_to_end(seed)
        return self._meshes[seed]
