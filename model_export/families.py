"""Household-like procedural shape families for synthetic data generator v2.

``make_family_shape(seed, family)`` builds one shape of a family (boxes, cans, bottles, mugs,
bowls, fruit-like blobs, hand tools, and the v1 procedural blobs) as a :class:`FamilyShape`:
a triangle mesh with per-vertex texture coordinates (image textures are applied elsewhere) and
the symmetries of its geometry.  The same ``(seed, family)`` always gives identical arrays.

Object frame (every family): metres, origin at the bounding-box centre, +z points up when the
object stands (or lies) naturally on a table; surfaces of revolution are revolved about z.
Builders work in arbitrary units (a body radius or a handle length of about 1) and the shape is
scaled at the end to a diameter drawn uniformly from ``size_range``.

Texture coordinates: surfaces of revolution get cylindrical ones (u = angle / 2 pi with the seam
vertices duplicated, v = arc length along the profile), so a label wraps a can exactly once;
everything else gets a per-face box projection (vertices unmerged per face, the two object
coordinates across the face normal's dominant axis, scaled by 1 / diameter into [0, 1]).

Symmetries are those of the geometry alone (textures are applied elsewhere): a continuous
rotational symmetry axis for surfaces of revolution, and the proper rotations about the origin
that map the mesh onto itself (identity excluded).  A box lists its rotation group (3, 7 or 23
rotations by how many extents are equal; a lidded box keeps only those fixing +z); a surface of
revolution whose profile is symmetric end to end lists the half-turn about x, which with its
axis generates all its symmetries.  Mugs, organic shapes, tools and blobs have none.

Winding: every surface is built with outward normals (closed surfaces have positive volume);
the profile of a surface of revolution runs counter-clockwise in the (r, z) half-plane, from
the axis at the bottom, up the outside and back to the axis (inner walls included), which puts
the material on its left.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import trimesh

from model_export import shapes

SHAPE_FAMILIES: tuple[str, ...] = ("box", "cylinder", "bottle", "mug", "bowl", "organic", "tool", "blob")
HELD_OUT_SHAPE_FAMILIES: tuple[str, ...] = ("tool",)  # never drawn for training; the benchmark includes it

# Second entry of each family's seed sequence, so that one seed gives unrelated draws per family.
_FAMILY_SEED_TAGS: dict[str, int] = {
    "box": 60_101, "cylinder": 60_103, "bottle": 60_107, "mug": 60_111,
    "bowl": 60_113, "organic": 60_127, "tool": 60_131, "blob": 60_133,
}
MIN_FACES, MAX_FACES = 500, 8000  # every family stays within these (renders fast, still looks smooth)

_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)  # eq=False: field-wise == on arrays is ambiguous; identity is meant
class FamilyShape:
    """One procedural shape in its object frame (metres; see the module docstring).  Arrays are
    read-only."""

    family: str
    vertices: np.ndarray  # (V, 3) float64, metres, centred at the bounding-box centre
    faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside
    uv: np.ndarray  # (V, 2) float64 in [0, 1], per vertex (vertices duplicated at seams)
    symmetric_axis: np.ndarray | None  # unit axis of a continuous rotational symmetry, or None
    discrete_symmetries: np.ndarray  # (M, 4, 4) rigid maps of the geometry onto itself, identity excluded
    up_axis: np.ndarray  # unit axis pointing up when the object stands on a table
    diameter: float  # metres, max distance between vertices

    def trimesh(self) -> trimesh.Trimesh:
        """The mesh (copies of the arrays, ``process=False`` so nothing is merged, no visual)."""
        return trimesh.Trimesh(vertices=self.vertices.copy(), faces=self.faces.copy(), process=False)


def sample_family(rng: np.random.Generator, held_out: bool) -> str:
    """A family drawn uniformly: from the training families, or (``held_out``) from all of them."""
    pool = SHAPE_FAMILIES if held_out else tuple(f for f in SHAPE_FAMILIES if f not in HELD_OUT_SHAPE_FAMILIES)
    return pool[int(rng.integers(len(pool)))]


def make_family_shape(seed: int, family: str, size_range: tuple[float, float] = (0.04, 0.35)) -> FamilyShape:
    """The shape ``seed`` of ``family`` with a diameter drawn uniformly from ``size_range`` (metres)."""
    if family not in _BUILDERS:
        raise ValueError(f"unknown shape family {family!r}; expected one of {SHAPE_FAMILIES}")
    low, high = size_range
    if not 0 < low <= high:
        raise ValueError(f"size_range must satisfy 0 < low <= high, got {size_range}")
    rng = np.random.default_rng([seed, _FAMILY_SEED_TAGS[family]])
    diameter = float(rng.uniform(low, high))  # drawn first: independent of how many draws a builder makes
    geometry = _BUILDERS[family](rng, seed)
    return _finish(family, geometry, diameter)


# ----------------------------------------------------------------------------- mesh pieces


@dataclass
class _Surface:
    """A mesh piece in builder units: vertices (V, 3), faces (F, 3), and uv (V, 2) or None when
    the finished shape is to be box-projected."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None

    def moved(self, rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> _Surface:
        """This piece rotated about the origin (a proper rotation keeps the winding), then translated."""
        vertices = self.vertices if rotation is None else self.vertices @ np.asarray(rotation).T
        return _Surface(vertices + np.asarray(translation, dtype=np.float64), self.faces, self.uv)


@dataclass
class _Geometry:
    """A family builder's result: the surface plus the symmetries and up axis of its frame."""

    surface: _Surface
    symmetric_axis: np.ndarray | None = None
    discrete_symmetries: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    up_axis: np.ndarray = field(default_factory=lambda: _Z.copy())


def _concatenate(pieces: list[_Surface]) -> _Surface:
    """One surface from several (uv kept only when every piece has it)."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in pieces[:-1]])
    faces = np.concatenate([p.faces + o for p, o in zip(pieces, offsets)])
    uv = np.concatenate([p.uv for p in pieces]) if all(p.uv is not None for p in pieces) else None
    return _Surface(np.concatenate([p.vertices for p in pieces]), faces, uv)


def _grid_faces(rows: int, cols: int, collapsed_rows: np.ndarray | None = None) -> np.ndarray:
    """Two triangles per cell of a row-major ``rows x cols`` vertex grid, wound so that the
    normal is (step along a row) x (step to the next row).  Rows in ``collapsed_rows`` (a bool
    per row) are single points (a lathe profile on the axis): their zero-area triangles are left out."""
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = i * cols + j
    b, c, d = a + 1, a + cols, a + cols + 1
    lower = np.stack([a, b, c], axis=-1)  # two corners on row i
    upper = np.stack([b, d, c], axis=-1)  # two corners on row i + 1
    if collapsed_rows is not None:
        lower = lower[~collapsed_rows[:-1]]
        upper = upper[~collapsed_rows[1:]]
    return np.concatenate([lower.reshape(-1, 3), upper.reshape(-1, 3)]).astype(np.int64)


def _arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative length along a polyline, normalised to [0, 1]."""
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return length / max(length[-1], 1e-12)


def _segments(profile: np.ndarray, preferred: int = 48, face_budget: int = MAX_FACES - 500) -> int:
    """Angular segments for revolving ``profile``: ``preferred``, fewer (a multiple of 4) when a
    long profile would exceed ``face_budget`` triangles (two per segment per profile span)."""
    fitting = face_budget // (2 * max(len(profile) - 1, 1))
    return int(max(16, min(preferred, fitting - fitting % 4)))


def _lathe(profile: np.ndarray, segments: int) -> _Surface:
    """Surface of revolution about z of the (r, z) polyline ``profile`` (counter-clockwise in
    the half-plane for outward normals; end points with r = 0 close the surface at the axis; a
    profile ending where it started makes a ring).  ``segments`` is a multiple of 4 so that the
    bounding box is centred on the axis.  uv: u = angle / 2 pi, v = arc length along the profile."""
    profile = np.asarray(profile, dtype=np.float64)
    r, z = profile[:, 0], profile[:, 1]
    angle = 2 * np.pi * np.arange(segments + 1) / segments
    cos, sin = np.cos(angle), np.sin(angle)
    cos[-1], sin[-1] = cos[0], sin[0]  # seam column: the first column's positions again, with u = 1
    rows, cols = len(profile), segments + 1
    vertices = np.stack([r[:, None] * cos, r[:, None] * sin, np.repeat(z[:, None], cols, axis=1)], axis=-1)
    u = np.broadcast_to(np.arange(cols) / segments, (rows, cols))
    v = np.broadcast_to(_arc_length(profile)[:, None], (rows, cols))
    faces = _grid_faces(rows, cols, collapsed_rows=r <= 1e-12)
    return _Surface(vertices.reshape(-1, 3), faces, np.stack([u, v], axis=-1).reshape(-1, 2))


def _sweep_tube(path_xz: np.ndarray, half_width: float, half_thickness: float, sections: int) -> _Surface:
    """Open tube of elliptic cross-section swept along a polyline in the object's x-z plane:
    ``half_width`` across the plane (along y), ``half_thickness`` within it.  uv: u around the
    tube, v along the path."""
    path = np.stack([path_xz[:, 0], np.zeros(len(path_xz)), path_xz[:, 1]], axis=1)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    across = np.array([0.0, 1.0, 0.0])
    normal = np.cross(across, tangent)  # (tangent, normal, across) is right-handed: outward winding below
    psi = 2 * np.pi * np.arange(sections + 1) / sections
    cos, sin = np.cos(psi), np.sin(psi)
    cos[-1], sin[-1] = cos[0], sin[0]
    vertices = (path[:, None, :] + half_thickness * cos[None, :, None] * normal[:, None, :]
                + half_width * sin[None, :, None] * across[None, None, :])
    rows, cols = len(path), sections + 1
    u = np.broadcast_to(np.arange(cols) / sections, (rows, cols))
    v = np.broadcast_to(_arc_length(path)[:, None], (rows, cols))
    return _Surface(vertices.reshape(-1, 3), _grid_faces(rows, cols), np.stack([u, v], axis=-1).reshape(-1, 2))


def _bevel_coordinates(half_extent: float, radius: float, bevel_steps: int, flat_spans: int) -> np.ndarray:
    """Grid positions along one axis of the box surface that :func:`_rounded_box` inflates: the
    flat part in ``flat_spans`` equal spans and ``bevel_steps`` spans per side whose images are
    equal angles of the rounded edge (the image of position flat + r tan(t) is at angle t)."""
    flat = half_extent - radius
    side = flat + radius * np.tan(np.linspace(0.0, np.pi / 4, bevel_steps + 1)[1:])
    coords = np.concatenate([-side[::-1], np.linspace(-flat, flat, flat_spans + 1), side])
    return (coords - coords[::-1]) / 2  # exactly antisymmetric: mirror symmetries map vertices onto vertices


def _rounded_box(extents, radius: float, bevel_steps: int = 3, flat_spans=(1, 1, 1)) -> _Surface:
    """Axis-aligned box centred at the origin with every edge rounded to ``radius`` (corners
    become sphere octants): a grid on each face of the box is pushed onto the rounded surface,
    point p -> q + radius * (p - q) / |p - q| with q = p clamped to the box shrunk by ``radius``."""
    half = np.asarray(extents, dtype=np.float64) / 2
    radius = float(min(radius, 0.95 * half.min()))
    coords = [_bevel_coordinates(h, radius, bevel_steps, k) for h, k in zip(half, flat_spans)]
    pieces = []
    for axis in range(3):
        b, c = (axis + 1) % 3, (axis + 2) % 3
        grid_b, grid_c = np.meshgrid(coords[b], coords[c], indexing="ij")
        faces = _grid_faces(*grid_b.shape)  # normal e_c x e_b = -e_axis: flipped for the + side
        for sign in (1.0, -1.0):
            points = np.zeros(grid_b.shape + (3,))
            points[..., axis], points[..., b], points[..., c] = sign * half[axis], grid_b, grid_c
            pieces.append(_Surface(points.reshape(-1, 3), faces[:, ::-1] if sign > 0 else faces))
    box = _concatenate(pieces)
    inner = half - radius
    core = np.clip(box.vertices, -inner, inner)
    offset = box.vertices - core
    box.vertices = core + radius * offset / np.linalg.norm(offset, axis=1, keepdims=True)
    return box


@functools.lru_cache(maxsize=4)
def _unit_icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a unit icosphere (cached: building one costs more than displacing it)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    vertices, faces = np.array(sphere.vertices), np.array(sphere.faces, dtype=np.int64)
    vertices.flags.writeable = faces.flags.writeable = False
    return vertices, faces


# ----------------------------------------------------------------------------- profiles (r, z)


def _left_normals(points: np.ndarray) -> np.ndarray:
    """Unit normals of a polyline's segments, to the left of the direction of travel."""
    step = np.diff(points, axis=0)
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    return np.stack([-step[:, 1], step[:, 0]], axis=1)


def _fillet(points: np.ndarray, radii, steps_per_quarter: int = 4) -> np.ndarray:
    """The polyline with each interior corner replaced by a circular arc of its radius in
    ``radii`` (a scalar or one per point; 0 keeps the corner sharp).  A fillet takes at most 45 %
    of either adjacent segment, so neighbouring fillets never overlap."""
    points = np.asarray(points, dtype=np.float64)
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(points),))
    out = [points[:1]]
    for k in range(1, len(points) - 1):
        corner = points[k]
        incoming, outgoing = corner - points[k - 1], points[k + 1] - corner
        len_in, len_out = np.linalg.norm(incoming), np.linalg.norm(outgoing)
        incoming, outgoing = incoming / len_in, outgoing / len_out
        turn = float(np.arccos(np.clip(incoming @ outgoing, -1.0, 1.0)))
        if radii[k] <= 0 or turn < 1e-3 or turn > np.pi - 1e-3:
            out.append(corner[None])
            continue
        setback = min(radii[k] * np.tan(turn / 2), 0.45 * len_in, 0.45 * len_out)
        radius = setback / np.tan(turn / 2)
        side = np.sign(incoming[0] * outgoing[1] - incoming[1] * outgoing[0])  # +1: turning left
        start = corner - incoming * setback
        centre = start + side * radius * np.array([-incoming[1], incoming[0]])
        angle0 = np.arctan2(*(start - centre)[::-1])
        count = int(np.ceil(steps_per_quarter * turn / (np.pi / 2))) + 1
        angles = angle0 + side * turn * np.linspace(0.0, 1.0, count)
        out.append(centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1))
    out.append(points[-1:])
    return np.concatenate(out)


def _offset_left(points: np.ndarray, distance: float) -> np.ndarray:
    """The polyline moved ``distance`` to its left (mitred at the vertices)."""
    normals = _left_normals(points)
    vertex_normals = np.concatenate([normals[:1], normals[:-1] + normals[1:], normals[-1:]])
    vertex_normals /= np.linalg.norm(vertex_normals, axis=1, keepdims=True)
    # A mitre keeps both adjacent segments at the full distance: scale by 1 / cos(half the turn).
    adjacent = np.concatenate([normals[:1], normals])
    scale = 1.0 / np.maximum(np.sum(vertex_normals * adjacent, axis=1), 0.3)
    return points + distance * vertex_normals * scale[:, None]


def _thin_walled_profile(outer: np.ndarray, wall: float, rim_steps: int = 7) -> np.ndarray:
    """Closed-section profile of an open vessel: ``outer`` runs from the axis at the bottom to
    the rim; the inner surface is ``outer`` offset by ``wall`` into the material, joined to it by a
    half-round rim, and runs back down to the axis (a bottom as thick as the wall)."""
    inner = _offset_left(outer, wall)
    tangent = outer[-1] - outer[-2]
    tangent /= np.linalg.norm(tangent)
    outward = (outer[-1] - inner[-1]) / np.linalg.norm(outer[-1] - inner[-1])
    centre = (outer[-1] + inner[-1]) / 2
    phi = np.linspace(0.0, np.pi, rim_steps + 2)[1:-1, None]
    rim = centre + 0.5 * wall * (np.cos(phi) * outward + np.sin(phi) * tangent)
    return np.concatenate([outer, rim, inner[::-1]])


def _mirrored_profile(lower: np.ndarray) -> np.ndarray:
    """A profile symmetric about z = 0 from its lower half (axis at the bottom to z = 0)."""
    upper = lower[::-1][1:] * np.array([1.0, -1.0])
    return np.concatenate([lower, upper])


# ----------------------------------------------------------------------------- symmetries


def _rotation(axis, angle: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, np.asarray(axis, dtype=np.float64))


@functools.lru_cache(maxsize=1)
def _cube_rotations() -> np.ndarray:
    """The 23 non-identity rotations mapping the coordinate axes onto themselves (signed
    permutation matrices with determinant +1): every candidate symmetry of an axis-aligned box."""
    rotations = []
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)):
        for signs in np.ndindex(2, 2, 2):
            matrix = np.zeros((3, 3))
            matrix[np.arange(3), perm] = 1.0 - 2.0 * np.array(signs)
            if np.linalg.det(matrix) > 0 and not np.array_equal(matrix, np.eye(3)):
                rotations.append(matrix)
    out = np.stack(rotations)
    out.flags.writeable = False
    return out


def _box_symmetries(boxes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(M, 4, 4) rotations about the origin that map each (centre, extents) axis-aligned rounded
    box of a shape onto itself (same bevel for equal extents assumed)."""
    kept = []
    for matrix in _cube_rotations():
        if all(np.allclose(matrix @ centre, centre, atol=1e-12) and np.allclose(np.abs(matrix) @ extents, extents,
                                                                                rtol=1e-12, atol=0)
               for centre, extents in boxes):
            transform = np.eye(4)
            transform[:3, :3] = matrix
            kept.append(transform)
    return np.stack(kept) if kept else np.zeros((0, 4, 4))


def _half_turn_about_x() -> np.ndarray:
    """The symmetry of a surface of revolution whose profile is symmetric about z = 0."""
    return _rotation([1.0, 0.0, 0.0], np.pi)[None]


# ----------------------------------------------------------------------------- families


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _box_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """Cartons, cubes, square-based boxes, books, soap-like rounded blocks and lidded boxes."""
    kind = _pick(rng, {"carton": 0.3, "cube": 0.12, "square": 0.1, "book": 0.15, "rounded": 0.13, "lidded": 0.2})
    if kind == "cube":
        extents = np.full(3, 1.0)
    elif kind == "square":
        side = rng.uniform(0.3, 1.0)
        extents = np.array([side, side, rng.uniform(0.2, 1.5)])
    elif kind == "book":
        width = rng.uniform(0.6, 1.0)
        extents = np.array([width, width * rng.uniform(0.7, 1.5), rng.uniform(0.04, 0.2)])
    else:
        extents = np.array([rng.uniform(0.4, 1.0), rng.uniform(0.15, 1.0), rng.uniform(0.2, 1.6)])
        if kind == "lidded" and rng.random() < 0.3:
            extents[1] = extents[0]
    fraction = {"cube": (0.02, 0.4), "book": (0.05, 0.3), "rounded": (0.25, 0.45)}.get(kind, (0.02, 0.12))
    bevel = rng.uniform(*fraction) * extents.min()
    steps = int(rng.integers(3, 5))
    body = _rounded_box(extents, bevel, steps)
    boxes = [(np.zeros(3), extents)]
    pieces = [body]
    if kind == "lidded":
        # A telescoping lid: a shallow box a little wider than the body, over its top.
        overhang, lid_height = rng.uniform(0.01, 0.04), rng.uniform(0.1, 0.3) * extents[2]
        lid_extents = np.array([extents[0] + 2 * overhang, extents[1] + 2 * overhang, lid_height])
        lid_centre = np.array([0.0, 0.0, extents[2] / 2 + rng.uniform(0.01, 0.03) - lid_height / 2])
        lid_bevel = min(rng.uniform(0.2, 0.6) * lid_height, 0.5 * lid_extents.min())
        pieces.append(_rounded_box(lid_extents, lid_bevel, steps).moved(translation=lid_centre))
        boxes.append((lid_centre, lid_extents))
    surface = _concatenate(pieces)
    shift = (surface.vertices.min(axis=0) + surface.vertices.max(axis=0)) / 2
    surface.vertices = surface.vertices - shift  # centred here so that the symmetries are about the final origin
    return _Geometry(surface, discrete_symmetries=_box_symmetries([(c - shift, e) for c, e in boxes]))


def _can_profile(rng: np.random.Generator, height: float) -> np.ndarray:
    """Lower half of a food can: recessed lid inside a rolled rim, optional beads (shallow
    grooves) on the body."""
    rim, recess, bottom = rng.uniform(0.03, 0.07), rng.uniform(0.02, 0.08), -height / 2
    corners = np.array([(0.0, bottom + recess), (1 - 2 * rim, bottom + recess), (1 - 1.4 * rim, bottom),
                        (1 - 0.5 * rim, bottom), (1.0, bottom + 1.5 * rim)])
    profile = [_fillet(corners, 0.3 * rim, steps_per_quarter=3)]
    beads = int(rng.integers(0, 4))
    spacing = (height / 2 - 1.5 * rim) / (beads + 1)
    depth, half_width = rng.uniform(0.01, 0.025), min(rng.uniform(0.03, 0.06), 0.4 * spacing)
    s = np.linspace(-1.0, 1.0, 5)
    for centre in bottom + 1.5 * rim + (np.arange(beads) + 1) * spacing:
        profile.append(np.stack([1.0 - depth * (1 + np.cos(np.pi * s)) / 2, centre + half_width * s], axis=1))
    profile.append(np.array([(1.0, 0.0)]))
    return np.concatenate(profile)


def _cylinder_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """Cans (food cans symmetric end to end, drink cans), plain bevelled cylinders and discs,
    capped tubes, and rings (tape, paper rolls).  Body radius 1."""
    kind = _pick(rng, {"food_can": 0.25, "drink_can": 0.2, "plain": 0.25, "capped_tube": 0.15, "roll": 0.15})
    mirrored = kind in ("food_can", "plain", "roll")
    if kind == "food_can":
        profile = _mirrored_profile(_can_profile(rng, rng.uniform(1.0, 3.0)))
    elif kind == "plain":
        height = rng.uniform(0.15, 4.0)
        bevel = rng.uniform(0.01, 0.45) * min(1.0, height / 2)
        profile = _mirrored_profile(_fillet(np.array([(0.0, -height / 2), (1.0, -height / 2), (1.0, 0.0)]), bevel))
    elif kind == "roll":
        height, hole = rng.uniform(0.3, 2.5), rng.uniform(0.3, 0.85)
        bevel = rng.uniform(0.05, 0.45) * min(1.0 - hole, height) / 2
        loop = np.array([(1.0, 0.0), (1.0, height / 2), (hole, height / 2), (hole, -height / 2),
                         (1.0, -height / 2), (1.0, 0.0)])  # starts and ends mid-side: every corner is filleted
        profile = _fillet(loop, bevel)
    elif kind == "drink_can":
        height, lid = rng.uniform(1.6, 4.5), rng.uniform(0.75, 0.9)
        dome, neck = rng.uniform(0.08, 0.2), rng.uniform(0.15, 0.4)
        corners = [(0.0, dome), (0.72, 0.0), (0.85, 0.0), (1.0, 0.2), (1.0, height - neck),
                   (lid + 0.04, height - 0.04), (lid, height), (lid - 0.05, height), (lid - 0.06, height - 0.05),
                   (0.0, height - 0.05)]
        profile = _fillet(np.array(corners), [0, 0.1, 0.08, 0.2, 0.3, 0.1, 0.02, 0.02, 0.02, 0], steps_per_quarter=3)
    else:  # capped tube: chips tube, glue stick, marker
        height, cap_radius = rng.uniform(3.0, 8.0), rng.uniform(1.02, 1.12)
        cap_height = rng.uniform(0.15, 0.35) * height
        dome = rng.uniform(0.0, 0.3)
        corners = [(0.0, 0.0), (1.0, 0.0), (1.0, height - cap_height), (cap_radius, height - cap_height),
                   (cap_radius, height), (0.0, height + dome)]
        profile = _fillet(np.array(corners), [0, rng.uniform(0.02, 0.3), 0.01, 0.01, rng.uniform(0.02, 0.4), 0])
    geometry = _Geometry(_lathe(profile, _segments(profile)), symmetric_axis=_Z.copy())
    if mirrored:
        geometry.discrete_symmetries = _half_turn_about_x()
    return geometry


def _bottle_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """Bottles (body, shoulder, neck, cap) and jars (wide neck, lid).  Body radius 1."""
    jar = rng.random() < 0.3
    body_height = rng.uniform(0.8, 2.0) if jar else rng.uniform(1.2, 3.5)
    neck_radius = rng.uniform(0.75, 0.95) if jar else rng.uniform(0.18, 0.5)
    shoulder_height = rng.uniform(0.05, 0.25) if jar else rng.uniform(0.3, 1.3)
    neck_height = rng.uniform(0.03, 0.15) if jar else rng.uniform(0.15, 1.5)
    # Body side: straight, waisted or bulging (a sine bump over the height).
    bulge = rng.uniform(-0.12, 0.12) if rng.random() < 0.5 else 0.0
    s = np.linspace(0.0, 1.0, 7 if bulge else 2)
    body = np.stack([1.0 + bulge * np.sin(np.pi * s), body_height * s], axis=1)
    # Shoulder: smooth step from the body radius to the neck radius (warp q moves its bend).
    s = np.linspace(0.0, 1.0, 10)[1:]
    q = rng.uniform(0.6, 1.8)
    shoulder = np.stack([neck_radius + (1.0 - neck_radius) * (1 + np.cos(np.pi * s**q)) / 2,
                         body_height + shoulder_height * s], axis=1)
    neck_top = body_height + shoulder_height + neck_height
    corners = [(0.0, 0.0), (1.0, 0.0)]
    radii = [0.0, rng.uniform(0.05, 0.3)]
    rest: list[tuple[float, float]] = [(neck_radius, neck_top)]
    rest_radii = [0.0]
    if rng.random() < 0.85:  # cap or lid, a little wider than the neck
        cap_radius = neck_radius * (rng.uniform(1.02, 1.08) if jar else rng.uniform(1.03, 1.25))
        cap_height = rng.uniform(0.15, 0.4) if jar else neck_radius * rng.uniform(0.6, 2.0)
        rest += [(cap_radius, neck_top), (cap_radius, neck_top + cap_height)]
        rest_radii = [0.0, 0.02 * cap_radius, rng.uniform(0.05, 0.3) * cap_radius]
        neck_top += cap_height
    else:
        rest_radii = [rng.uniform(0.02, 0.1) * neck_radius]
    rest.append((0.0, neck_top))
    rest_radii.append(0.0)
    profile = np.concatenate([np.array(corners), body[1:], shoulder, np.array(rest)])
    radii = np.concatenate([radii, np.zeros(len(body) - 1 + len(shoulder)), rest_radii])
    profile = _fillet(profile, radii, steps_per_quarter=3)
    return _Geometry(_lathe(profile, _segments(profile)), symmetric_axis=_Z.copy())


def _mug_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """Mugs and cups: a thin-walled open cup (straight, tapered or barrel-shaped) with a D-shaped
    handle on +x whose ends sink into the wall.  Bottom radius about 1."""
    height = rng.uniform(0.8, 2.4)
    top_radius = rng.uniform(0.9, 1.3)
    wall = rng.uniform(0.04, 0.09)
    bulge = rng.uniform(0.0, 0.12) if rng.random() < 0.3 else 0.0
    s = np.linspace(0.0, 1.0, 7 if bulge else 2)
    side = np.stack([1.0 + (top_radius - 1.0) * s + bulge * np.sin(np.pi * s), height * s], axis=1)
    outer = _fillet(np.concatenate([[(0.0, 0.0)], side]), [0.0, rng.uniform(2.0, 4.0) * wall] + [0.0] * (len(side) - 1))
    cup_profile = _thin_walled_profile(outer, wall)
    cup = _lathe(cup_profile, _segments(cup_profile, 40, face_budget=MAX_FACES - 1500))  # room for the handle

    # Handle centre line in the x-z plane: out from the wall, up, and back, with rounded corners.
    low, high = height * rng.uniform(0.12, 0.3), height * rng.uniform(0.7, 0.9)
    tube = rng.uniform(0.07, 0.13) * min(1.0, height)
    low, high = max(low, 4 * wall + tube), min(high, height - wall - tube)

    def attach(z: float) -> float:  # mid-wall radius at height z: the tube's open ends hide in the wall
        return float(np.interp(z, side[:, 1], side[:, 0])) - wall / 2

    reach = max(top_radius, 1.0 + bulge) + tube + rng.uniform(0.25, 0.6) * max(high - low, 0.5)
    path = np.array([(attach(low), low), (reach, low), (reach, high), (attach(high), high)])
    path = _fillet(path, rng.uniform(0.3, 0.5) * (high - low), steps_per_quarter=6)
    handle = _sweep_tube(path, tube * rng.uniform(1.0, 2.0), tube, 16)
    return _Geometry(_concatenate([cup, handle]))


def _bowl_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """Thin-walled bowls (a superellipse quarter from a flat base to the rim) and plates with a
    well and a brim.  Rim radius 1."""
    wall = rng.uniform(0.02, 0.05)
    if rng.random() < 0.65:
        height, base = rng.uniform(0.3, 0.9), rng.uniform(0.25, 0.6)
        exponent = rng.uniform(1.6, 3.0)
        t = np.linspace(0.0, np.pi / 2, 14)
        curve = np.stack([base + (1.0 - base) * np.sin(t) ** (2 / exponent),
                          height * (1.0 - np.cos(t) ** (2 / exponent))], axis=1)
        outer = np.concatenate([[(0.0, 0.0)], curve])
    else:  # plate or saucer
        base = rng.uniform(0.45, 0.7)
        well_radius, well_height = base + rng.uniform(0.05, 0.15), rng.uniform(0.04, 0.1)
        corners = np.array([(0.0, 0.0), (base, 0.0), (well_radius, well_height),
                            (1.0, well_height + rng.uniform(0.02, 0.07))])
        outer = _fillet(corners, [0.0, rng.uniform(2.0, 4.0) * wall, rng.uniform(2.0, 4.0) * wall, 0.0])
    profile = _thin_walled_profile(outer, wall)
    return _Geometry(_lathe(profile, _segments(profile)), symmetric_axis=_Z.copy())


def _noisy_ellipsoid(rng: np.random.Generator, semi_axes, roughness: float, subdivisions: int = 3) -> _Surface:
    """An icosphere displaced along its normals by a few low-frequency waves, then scaled to
    ``semi_axes`` (radial displacement keeps it star-shaped, so it never self-intersects)."""
    unit, faces = _unit_icosphere(subdivisions)
    waves = int(rng.integers(3, 7))
    directions = rng.normal(size=(waves, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    frequency, phase = rng.uniform(1.0, 3.5, size=waves), rng.uniform(0, 2 * np.pi, size=waves)
    amplitude = roughness * rng.uniform(0.3, 1.0, size=waves) / np.sqrt(waves)
    radial = 1.0 + np.sin(unit @ directions.T * frequency + phase) @ amplitude
    return _Surface(unit * np.maximum(radial, 0.5)[:, None] * np.asarray(semi_axes), faces)


def _organic_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """Fruit- and toy-like shapes: round fruit (optional dimples and stem), elongated bent fruit,
    and unions of 2-4 overlapping blobs.  Size about 1."""
    kind = _pick(rng, {"round": 0.35, "elongated": 0.25, "cluster": 0.4})
    pieces = []
    if kind == "round":
        semi = np.array([rng.uniform(0.85, 1.1), rng.uniform(0.85, 1.1), rng.uniform(0.7, 1.05)])
        fruit = _noisy_ellipsoid(rng, semi, rng.uniform(0.02, 0.12))
        if rng.random() < 0.5:  # apple-like dimples at the poles: a vertical shear, so no folds
            radius_xy = np.hypot(fruit.vertices[:, 0], fruit.vertices[:, 1])
            dimple = rng.uniform(0.08, 0.2) * np.exp(-(radius_xy / rng.uniform(0.25, 0.4)) ** 2)
            fruit.vertices[:, 2] -= dimple * np.sign(fruit.vertices[:, 2])
        pieces.append(fruit)
        if rng.random() < 0.4:  # stem
            top = fruit.vertices[:, 2].max()
            stem_radius = rng.uniform(0.03, 0.06)
            stem = _lathe(_fillet(np.array([(0.0, 0.0), (stem_radius, 0.0), (0.7 * stem_radius, 1.0),
                                            (0.0, 1.0)]), [0, 0, 0.5 * stem_radius, 0]), 12)
            stem.uv = None
            stem.vertices = stem.vertices * np.array([1.0, 1.0, rng.uniform(0.15, 0.35)])
            pieces.append(stem.moved(_rotation([1.0, 0.0, 0.0], rng.uniform(-0.4, 0.4))[:3, :3],
                                     (0.0, 0.0, top - 0.15)))
    elif kind == "elongated":  # banana, cucumber, eggplant: long along x, bent upwards, tapered
        thickness = rng.uniform(0.18, 0.4)
        blob = _noisy_ellipsoid(rng, [1.0, thickness, thickness * rng.uniform(0.8, 1.0)], rng.uniform(0.02, 0.08))
        x = blob.vertices[:, 0]
        blob.vertices[:, 1:] *= (1.0 + rng.uniform(-0.5, 0.5) * x)[:, None]  # taper: Jacobian stays positive
        blob.vertices[:, 2] += rng.uniform(0.0, 0.45) * x**2  # bend: a shear, volume- and winding-preserving
        pieces.append(blob)
    else:
        count = int(rng.integers(2, 5))
        main = rng.uniform(0.8, 1.0)
        pieces.append(_noisy_ellipsoid(rng, main * rng.uniform(0.8, 1.1, size=3), rng.uniform(0.02, 0.1)))
        for _ in range(count - 1):
            size = main * rng.uniform(0.3, 0.8)
            direction = rng.normal(size=3) + np.array([0.0, 0.0, rng.uniform(0.0, 1.5)])  # tends to stack up
            direction /= np.linalg.norm(direction)
            blob = _noisy_ellipsoid(rng, size * rng.uniform(0.75, 1.15, size=3), rng.uniform(0.02, 0.1), 2)
            pieces.append(blob.moved(translation=direction * (main + size) * rng.uniform(0.45, 0.8)))
    return _Geometry(_concatenate(pieces))


_Z_TO_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # rotation taking z onto x


def _round_handle(rng: np.random.Generator, length: float, radius: float) -> _Surface:
    """A turned handle along +x from 0 to ``length``: tapered, maybe with a grip bulge, round butt."""
    s = np.linspace(0.0, 1.0, 9)
    taper, bulge = rng.uniform(0.6, 1.2), rng.uniform(0.0, 0.25) * (rng.random() < 0.5)
    r = radius * (1.0 + (taper - 1.0) * s + bulge * np.sin(np.pi * s))
    profile = np.concatenate([[(0.0, 0.0)], np.stack([r, length * s], axis=1), [(0.0, length)]])
    radii = np.zeros(len(profile))
    radii[1] = rng.uniform(0.3, 0.9) * radius
    return _lathe(_fillet(profile, radii, steps_per_quarter=3), 24).moved(_Z_TO_X)


def _flat_handle(rng: np.random.Generator, length: float, width: float) -> _Surface:
    """A slab handle along +x from 0 to ``length`` (knives, spatulas, forks)."""
    thickness = width * rng.uniform(0.3, 0.6)
    return _rounded_box([length, width, thickness], 0.45 * thickness, 2).moved(translation=(length / 2, 0.0, 0.0))


def _tool_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """Hand tools and utensils, lying with the handle along x and the head at +x: hammers, axes,
    knives, turners (plate or disc), ladles, pans and forks/rakes.  Every head is lopsided (a peen, a blade edge, a tilt
    up, a bowl opening upwards), so no tool has a rotational symmetry.  Handle length 1."""
    head = _pick(rng, {"hammer": 1, "axe": 1, "knife": 1, "turner": 1, "ladle": 0.5, "pan": 0.5, "fork": 1})
    length = 1.0
    radius = rng.uniform(0.035, 0.07)
    pieces: list[_Surface] = []
    if head == "hammer":
        extents = np.array([rng.uniform(0.1, 0.16), rng.uniform(0.3, 0.45), rng.uniform(0.1, 0.15)])
        block = _rounded_box(extents, rng.uniform(0.05, 0.2) * extents[0], 2, (1, 6, 1))
        peen = np.clip(block.vertices[:, 1] / (extents[1] / 2), 0.0, 1.0)  # +y half narrows to a peen
        block.vertices[:, 2] *= 1.0 - rng.uniform(0.4, 0.75) * peen
        pieces += [_round_handle(rng, length, radius), block.moved(translation=(length, 0.0, 0.0))]
    elif head == "axe":
        extents = np.array([rng.uniform(0.12, 0.2), rng.uniform(0.25, 0.4), rng.uniform(0.06, 0.1)])
        block = _rounded_box(extents, 0.2 * extents[2], 2, (1, 6, 1))
        to_edge = 0.5 - block.vertices[:, 1] / extents[1]  # 0 at the butt (+y), 1 at the edge (-y)
        block.vertices[:, 2] *= 1.0 - 0.85 * to_edge
        block.vertices[:, 0] *= 1.0 + rng.uniform(0.2, 0.8) * to_edge  # the blade flares
        centre = (length - extents[0] / 2, -0.3 * extents[1], 0.0)
        pieces += [_round_handle(rng, length, radius), block.moved(translation=centre)]
    elif head == "knife":
        blade_length, blade_width = rng.uniform(0.6, 1.3), rng.uniform(0.1, 0.25)
        blade = _rounded_box([blade_length, blade_width, rng.uniform(0.012, 0.025)], 0.004, 2, (10, 1, 1))
        along = np.clip(blade.vertices[:, 0] / blade_length + 0.5, 0.0, 1.0)
        across = np.clip(0.5 - blade.vertices[:, 1] / blade_width, 0.0, 1.0)  # 0 at the spine (+y), 1 at the edge
        spine = blade_width / 2
        narrowing = np.maximum(1 - along ** rng.uniform(1.5, 4), 0.05)  # the edge curves up to the tip
        blade.vertices[:, 1] = spine - (spine - blade.vertices[:, 1]) * narrowing
        blade.vertices[:, 2] *= 1.0 - 0.75 * across  # thin towards the edge
        pieces += [_flat_handle(rng, length, 2.2 * radius),
                   blade.moved(translation=(length + blade_length / 2 - 0.01, 0.0, 0.0))]
    elif head == "turner":  # a flat plate or disc, tilted up
        thickness = rng.uniform(0.012, 0.025)
        if rng.random() < 0.6:
            extents = np.array([rng.uniform(0.25, 0.45), rng.uniform(0.15, 0.35), thickness])
            plate = _rounded_box(extents, rng.uniform(0.1, 0.4) * extents[1], 2, (2, 2, 1))
            reach = extents[0]
        else:
            reach = 2 * rng.uniform(0.1, 0.2)
            section = np.array([(0.0, -thickness / 2), (reach / 2, -thickness / 2), (reach / 2, thickness / 2),
                                (0.0, thickness / 2)])
            plate = _lathe(_fillet(section, 0.4 * thickness), 32)
            plate.uv = None
        tilt = _rotation([0.0, 1.0, 0.0], -rng.uniform(0.17, 0.5))[:3, :3]  # rises away from the handle
        plate = plate.moved(translation=(reach / 2 - 0.02, 0.0, 0.0)).moved(tilt, (length, 0.0, 0.0))
        handle = _round_handle(rng, length, radius) if rng.random() < 0.5 else _flat_handle(rng, length, 2 * radius)
        pieces += [handle, plate]
    elif head in ("ladle", "pan"):  # a thin-walled vessel opening upwards, the handle at its rim
        if head == "ladle":
            vessel_radius, depth, handle_radius = rng.uniform(0.12, 0.22), rng.uniform(0.5, 1.0), 0.5 * radius
        else:
            vessel_radius, depth, handle_radius = rng.uniform(0.3, 0.55), rng.uniform(0.15, 0.35), radius
        t = np.linspace(0.0, np.pi / 2, 10)
        base = rng.uniform(0.3, 0.8)
        outer = np.concatenate([[(0.0, 0.0)], np.stack([base + (1 - base) * np.sin(t), depth * (1 - np.cos(t))], axis=1)])
        vessel = _lathe(_thin_walled_profile(outer * vessel_radius, 0.04 * vessel_radius), 32)
        vessel.uv = None
        rim_height = depth * vessel_radius
        centre = (length + 0.95 * vessel_radius, 0.0, -rim_height + handle_radius)
        pieces += [_round_handle(rng, length, handle_radius), vessel.moved(translation=centre)]
    else:  # fork or rake: a plate with 2-5 tapered prongs, tilted up
        prongs = int(rng.integers(2, 6))
        width, thickness = rng.uniform(0.08, 0.3), rng.uniform(0.012, 0.03)
        base_length, prong_length = rng.uniform(0.05, 0.12), rng.uniform(0.15, 0.4)
        prong_width = width / prongs * rng.uniform(0.3, 0.6)
        parts = [_rounded_box([base_length, width, thickness], 0.4 * thickness, 2)
                 .moved(translation=(base_length / 2, 0.0, 0.0))]
        for y in (np.arange(prongs) + 0.5) / prongs * width - width / 2:
            prong = _rounded_box([prong_length, prong_width, thickness], 0.4 * min(prong_width, thickness), 2, (4, 1, 1))
            toward_tip = np.clip(prong.vertices[:, 0] / prong_length + 0.5, 0.0, 1.0)
            prong.vertices[:, 1:] *= (1.0 - 0.5 * toward_tip)[:, None]
            parts.append(prong.moved(translation=(base_length + prong_length / 2 - 0.01, y, 0.0)))
        tilt = _rotation([0.0, 1.0, 0.0], -rng.uniform(0.1, 0.35))[:3, :3]
        pieces += [_flat_handle(rng, length, rng.uniform(1.5, 2.5) * radius),
                   _concatenate(parts).moved(tilt, (length - 0.02, 0.0, 0.0))]
    return _Geometry(_concatenate(pieces))


def _v1_blob_geometry(seed: int, max_faces: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of ``shapes.make_shape(seed)`` up to its final scale: the same draws
    and steps up to its deformation, without the texture and the two diameter evaluations that
    make up most of its cost (a test checks that the two stay the same)."""
    return shapes.blob_geometry(shapes.shape_rng(seed), max_faces)


def _blob_family(rng: np.random.Generator, seed: int) -> _Geometry:
    """The v1 procedural blob of ``seed`` (``shapes.make_shape``'s geometry); up is its thinnest
    bounding-box axis."""
    vertices, faces = _v1_blob_geometry(seed)
    while len(faces) < MIN_FACES:  # a few v1 shapes are coarse: subdividing keeps the geometry
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    up = np.zeros(3)
    up[int(np.argmin(np.ptp(vertices, axis=0)))] = 1.0
    return _Geometry(_Surface(vertices, faces), up_axis=up)


# A builder takes the family's generator and the seed (only the blob family uses the seed: it
# rebuilds the v1 shape of that seed) and returns the geometry in builder units.
_BUILDERS = {
    "box": _box_family, "cylinder": _cylinder_family, "bottle": _bottle_family, "mug": _mug_family,
    "bowl": _bowl_family, "organic": _organic_family, "tool": _tool_family, "blob": _blob_family,
}


# ----------------------------------------------------------------------------- finishing


def _box_projection(vertices: np.ndarray, faces: np.ndarray, diameter: float) -> _Surface:
    """Per-face box-projected uv: vertices unmerged per face; a face takes the two coordinates
    across its normal's dominant axis, scaled by 1 / diameter into [0, 1] (the frame is centred,
    so |coordinate| <= diameter / 2), with u mirrored on faces looking down an axis so that a
    texture reads the same way round from outside on every side."""
    corners = vertices[faces]  # (F, 3, 3)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    axis = np.argmax(np.abs(normals), axis=1)
    sign = np.where(normals[np.arange(len(faces)), axis] < 0, -1.0, 1.0)
    b, c = (axis + 1) % 3, (axis + 2) % 3
    u = 0.5 + sign[:, None] * np.take_along_axis(corners, b[:, None, None], axis=2)[..., 0] / diameter
    v = 0.5 + np.take_along_axis(corners, c[:, None, None], axis=2)[..., 0] / diameter
    uv = np.clip(np.stack([u, v], axis=-1).reshape(-1, 2), 0.0, 1.0)
    return _Surface(corners.reshape(-1, 3), np.arange(3 * len(faces), dtype=np.int64).reshape(-1, 3), uv)


def _finish(family: str, geometry: _Geometry, diameter: float) -> FamilyShape:
    """Centre at the bounding-box centre, scale to ``diameter`` metres, add box-projected uv where
    the builder gave none, and freeze the arrays."""
    surface = geometry.surface
    vertices = surface.vertices - (surface.vertices.min(axis=0) + surface.vertices.max(axis=0)) / 2
    vertices = vertices * (diameter / _diameter(vertices))
    if surface.uv is None:
        surface = _box_projection(vertices, surface.faces, diameter)
    else:
        surface = _Surface(vertices, surface.faces, np.clip(surface.uv, 0.0, 1.0))
    axis = None if geometry.symmetric_axis is None else _frozen(geometry.symmetric_axis)
    return FamilyShape(
        family=family,
        vertices=_frozen(surface.vertices),
        faces=_frozen(surface.faces.astype(np.int64)),
        uv=_frozen(surface.uv),
        symmetric_axis=axis,
        discrete_symmetries=_frozen(geometry.discrete_symmetries.reshape(-1, 4, 4)),
        up_axis=_frozen(geometry.up_axis),
        diameter=float(diameter),
    )


def _diameter(vertices: np.ndarray) -> float:
    """Max distance between vertices (what ``shapes.mesh_diameter`` computes; it is quadratic in
    the hull's vertex count, which is large on smooth convex shapes, and dominated the build time).

    Pruning: with any centre c and R = max |v - c|, a pair at distance D has |p - c| >= D - R for
    both ends, and D >= L, the distance from a far vertex to the vertex farthest from it; so only
    vertices with |v - c| >= L - R can end the diameter.  Their pairwise maximum comes from a
    Gram matrix, and the winning pair's distance is then taken directly."""
    radius = np.linalg.norm(vertices, axis=1)  # centre c = the origin (the bounding-box centre)
    far = vertices[np.argmax(radius)]
    lower_bound = np.linalg.norm(vertices - far, axis=1).max()
    candidates = np.unique(vertices[radius >= lower_bound - radius.max() - 1e-12], axis=0)
    squared = np.sum(candidates**2, axis=1)
    gram = squared[:, None] + squared[None, :] - 2.0 * candidates @ candidates.T
    i, j = np.unravel_index(np.argmax(gram), gram.shape)
    return float(max(np.linalg.norm(candidates[i] - candidates[j]), lower_bound))


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=np.float64 if array.dtype.kind == "f" else array.dtype)
    out.flags.writeable = False
    return out
