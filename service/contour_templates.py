"""Sparse viewpoint contour templates of one mesh (SRT3D's "sparse viewpoint model").

Why: the contour alignment (``service.contour``) moves contour points in 3D with the pose, and
the one render at the initial pose only has the contour *of that view*: for a curved object
the points on its outline (the contour generator) slide over the surface as the object turns,
so after the ~25 degrees a refinement typically corrects, the initial view's outline points
project up to ~10 % inside the true silhouette, a depth error far beyond 0.1 d.  So once per
mesh the outline is computed from ``VIEW_SUBDIVISIONS``' 162 view directions around it; at run
time the view nearest the current pose's supplies the 3D points and normals (the nearest is
within ~9 degrees, and the outline's error is second order in that angle: a sphere's outline
points seen 9 degrees off project 1.2 % inside, 5 degrees off 0.4 %).

Which distance: the outline seen from a camera at distance z lies where the surface turns away
from that camera, so it depends (a little) on z, and a depth error is that outline's relative
scale error times z / d: largest for far objects.  A sphere's outline points taken from 4 d
away and seen from 16 d project 0.4 % inside its true outline (0.065 d of depth), those taken
from far away (orthographically) 0.02 % (and from 2 d, -1.1 %, 0.02 d).  So the views are
taken from ``TEMPLATE_DISTANCE_DIAMETERS`` (50) diameters, nearly orthographic.

How: per view, a depth-only render of the mesh (the service's renderer; ~2-4 ms a view) gives
the silhouette, and its
outline is walked (``cv2.findContours``, holes included, a torus's inner rim say).  Each of
``points_per_view`` points evenly spaced along it takes its 3D position from the nearest point
of the mesh's silhouette edges there (edges between a face turned towards the camera and one
turned away): exact on the mesh, where a depth lookup at the outline's pixels would sit half a
pixel inside it.  Its outward normal comes from the mask's smoothed signed distance.  Frames:
everything is in the object frame; a view direction points from the object's centre (its
bounding-box centre) to the camera.  These renders happen once per mesh, when the catalog
first needs its templates, not per request.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Hashable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from service.rendering import Renderer, SceneItem

# (T_co 4x4 of each copy of the mesh, K 3x3, side px, near m, far m) -> (side, side) depth in
# metres of all copies in one render, 0 off them
DepthRender = Callable[[list[np.ndarray], np.ndarray, int, float, float], np.ndarray]

TEMPLATE_DISTANCE_DIAMETERS = 50.0  # camera distance of the template views: nearly orthographic (see below)
TEMPLATE_IMAGE_PX = 128  # side of each view's mask (the object spans ~70 % of it)
TILES = 4  # views per render along each side: 16 copies of the mesh in a 512 x 512 render
TEMPLATE_RENDER_PX = TILES * TEMPLATE_IMAGE_PX  # the side of a template renderer's viewport
VIEW_SUBDIVISIONS = 3  # icosphere subdivisions of the view directions: 642 views, the nearest within ~4.6 degrees
POINTS_PER_VIEW = 200


def view_directions(subdivisions: int) -> np.ndarray:
    """(V, 3) unit vectors, the vertices of a geodesic icosphere (subdivisions 2: 162, 3: 642)."""
    t = (1.0 + 5.0 ** 0.5) / 2.0
    vertices = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
                (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    points = [np.asarray(v, dtype=np.float64) / np.linalg.norm(v) for v in vertices]
    for _ in range(subdivisions):
        midpoints: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in midpoints:
                m = points[a] + points[b]
                points.append(m / np.linalg.norm(m))
                midpoints[key] = len(points) - 1
            return midpoints[key]

        faces = [f for a, b, c in faces
                 for f in ((a, midpoint(a, b), midpoint(a, c)), (b, midpoint(b, c), midpoint(a, b)),
                           (c, midpoint(a, c), midpoint(b, c)), (midpoint(a, b), midpoint(b, c), midpoint(a, c)))]
    return np.stack(points)


@dataclass(frozen=True)
class ContourTemplates:
    """One mesh's outline from ``V`` view directions, ``N`` points each (object frame, float32)."""

    directions: np.ndarray  # (V, 3) unit: from the object's centre towards the camera
    points: np.ndarray  # (V, N, 3) points on the outline, metres
    normals: np.ndarray  # (V, N, 3) unit outward normals of the outline, perpendicular to the view direction
    centre: np.ndarray  # (3,) the object's centre (bounding-box centre), metres
    diameter: float  # metres (bounding-sphere diameter of the vertices)

    @property
    def nbytes(self) -> int:
        return int(self.directions.nbytes + self.points.nbytes + self.normals.nbytes)

    def nearest_view(self, pose: np.ndarray) -> int:
        """The template view closest to the camera's direction at ``pose`` (4x4 T_co)."""
        camera_in_object = -pose[:3, :3].T @ pose[:3, 3]
        direction = camera_in_object - self.centre
        return int(np.argmax(self.directions @ direction))


class TemplateBuilder:
    """Computes :class:`ContourTemplates` for a mesh (``vertices`` (P, 3), ``faces`` (F, 3))."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        # meshes stored with per-face vertices (flat shading) share no edges: weld them first
        vertices, faces = _welded(vertices, faces)
        self.vertices, self.faces = vertices, faces
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        self.centre = (lo + hi) / 2.0
        self.radius = float(np.linalg.norm(vertices - self.centre, axis=1).max())
        corners = vertices[faces]  # (F, 3, 3)
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        self.face_normals = normals  # (F, 3) unnormalised: only signs are used
        self.face_points = corners.mean(axis=1)  # (F, 3)
        self.edge_vertices, self.edge_faces = _shared_edges(faces)  # (E, 2), (E, 2)

    def build(self, directions: np.ndarray, points_per_view: int, depth_render: DepthRender) -> ContourTemplates:
        """Templates for every view in ``directions`` (V, 3): ``TILES`` x ``TILES`` views per
        render, one copy of the mesh per tile (a render's cost is mostly per call)."""
        n = len(directions)
        points = np.zeros((n, points_per_view, 3), np.float32)
        normals = np.zeros((n, points_per_view, 3), np.float32)
        per_render = TILES * TILES
        for first in range(0, n, per_render):
            batch = directions[first:first + per_render]
            for k, (p, q) in enumerate(self.views(batch, points_per_view, depth_render)):
                points[first + k], normals[first + k] = p, q
        return ContourTemplates(directions.astype(np.float32), points, normals, self.centre.astype(np.float32),
                                2.0 * self.radius)

    def views(self, directions: np.ndarray, count: int,
              depth_render: DepthRender) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per direction ((count, 3) outline points, (count, 3) outward normals), from one render.

        Camera frame: the render's camera at the origin, tile (a, b) centred on the ray ``ray_i``;
        copy i sits ``distance`` along it, turned so that the camera lies along ``directions[i]``
        from it (``R_i v_i = -ray_i``): each tile shows exactly that view, from that distance."""
        tile = TEMPLATE_IMAGE_PX
        side = TILES * tile
        distance = TEMPLATE_DISTANCE_DIAMETERS * 2.0 * self.radius
        focal = 0.35 * tile * distance / self.radius  # the bounding sphere spans ~70 % of a tile
        principal = (side - 1) / 2.0
        K = np.array([[focal, 0.0, principal], [0.0, focal, principal], [0.0, 0.0, 1.0]])
        poses, corners = [], []
        for i, direction in enumerate(directions):
            corner = np.array([(i % TILES) * tile, (i // TILES) * tile], dtype=np.float64)
            centre_px = corner + (tile - 1) / 2.0
            ray = np.array([(centre_px[0] - principal) / focal, (centre_px[1] - principal) / focal, 1.0])
            ray /= np.linalg.norm(ray)
            rotation = _frame(ray) @ _frame(-direction).T  # object frame -> camera frame
            pose = np.eye(4)  # X_cam = rotation (X - centre) + distance ray
            pose[:3, :3], pose[:3, 3] = rotation, distance * ray - rotation @ self.centre
            poses.append(pose)
            corners.append(corner)
        depth = depth_render(poses, K, side, distance - 2.0 * self.radius, distance + 2.0 * self.radius)
        mask = (depth > 0).astype(np.uint8)
        # outward normals from the smoothed signed distance to the outline (tiles do not touch)
        signed = (cv2.distanceTransform(1 - mask, cv2.DIST_L2, 5) - cv2.distanceTransform(mask, cv2.DIST_L2, 5))
        signed = cv2.GaussianBlur(signed, (0, 0), 1.5)
        grad_u = cv2.Sobel(signed, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        grad_v = cv2.Sobel(signed, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        out = []
        for direction, pose, corner in zip(directions, poses, corners):
            out.append(self._tile(direction, pose, K, corner, mask, grad_u, grad_v, count))
        return out

    def _tile(self, direction: np.ndarray, pose: np.ndarray, K: np.ndarray, corner: np.ndarray, mask: np.ndarray,
              grad_u: np.ndarray, grad_v: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
        tile = TEMPLATE_IMAGE_PX
        x0, y0 = int(corner[0]), int(corner[1])
        # the outline: every boundary of the tile's mask, outer ones and holes, as closed pixel chains
        chains, _ = cv2.findContours(np.ascontiguousarray(mask[y0:y0 + tile, x0:x0 + tile]), cv2.RETR_LIST,
                                     cv2.CHAIN_APPROX_NONE)
        chains = [c[:, 0, :].astype(np.float64) + corner for c in chains if len(c) >= 8]
        camera = -pose[:3, :3].T @ pose[:3, 3]  # the camera centre in the object frame

        def project(p: np.ndarray) -> np.ndarray:
            cam = p @ pose[:3, :3].T + pose[:3, 3]
            return cam[:, :2] / cam[:, 2:3] * K[0, 0] + K[:2, 2]

        edge_points = self._silhouette_edge_points(camera, project)
        if not chains or len(edge_points) == 0:
            return np.zeros((count, 3)), np.zeros((count, 3))
        samples = _evenly_along(chains, count)  # (count, 2) boundary pixel centres
        normal_2d = np.stack([_bilinear(grad_u, samples), _bilinear(grad_v, samples)], axis=1)
        normal_2d /= np.linalg.norm(normal_2d, axis=1, keepdims=True) + 1e-12
        # the 3D point: the silhouette-edge point nearest the outline half a pixel out of the
        # boundary pixel (edge points every ~0.5 px: exact on the mesh, unlike a depth lookup)
        _, nearest = cKDTree(project(edge_points)).query(samples + 0.5 * normal_2d)
        outline = edge_points[nearest]
        # the 3D normal: one pixel along the image normal at the point's depth, in the object
        # frame, without its component along the view direction
        depth = (outline @ pose[:3, :3].T + pose[:3, 3])[:, 2:3]
        step_cam = np.concatenate([normal_2d / K[0, 0] * depth, np.zeros_like(depth)], axis=1)
        step = step_cam @ pose[:3, :3]  # camera -> object frame (R^T applied to each row)
        step -= (step @ direction)[:, None] * direction
        return outline, step / (np.linalg.norm(step, axis=1, keepdims=True) + 1e-12)

    def _silhouette_edge_points(self, camera: np.ndarray, project: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """(P, 3) points every ~0.5 px along the edges between a face turned towards ``camera``
        and one turned away, plus the mesh's open edges."""
        facing = np.einsum("fk,fk->f", self.face_normals, camera - self.face_points) > 0
        f0, f1 = self.edge_faces[:, 0], self.edge_faces[:, 1]
        open_edge = f1 < 0
        silhouette = open_edge | (facing[f0] != facing[np.where(open_edge, 0, f1)])
        a = self.vertices[self.edge_vertices[silhouette, 0]]
        b = self.vertices[self.edge_vertices[silhouette, 1]]
        if len(a) == 0:
            return np.zeros((0, 3))
        length_px = np.linalg.norm(project(a) - project(b), axis=1)
        steps = np.maximum(1, np.ceil(2.0 * length_px).astype(np.int64))  # samples per edge
        edge = np.repeat(np.arange(len(a)), steps + 1)
        start = np.repeat(np.cumsum(steps + 1) - (steps + 1), steps + 1)
        fraction = (np.arange(len(edge)) - start) / np.repeat(steps, steps + 1)
        return a[edge] + fraction[:, None] * (b[edge] - a[edge])


def build_templates(vertices: np.ndarray, faces: np.ndarray, depth_render: DepthRender,
                    subdivisions: int = VIEW_SUBDIVISIONS, points_per_view: int = POINTS_PER_VIEW) -> ContourTemplates:
    """:class:`ContourTemplates` of a mesh from the views of a geodesic icosphere."""
    return TemplateBuilder(vertices, faces).build(view_directions(subdivisions), points_per_view, depth_render)


def mesh_templates(mesh: object, depth_render: DepthRender, subdivisions: int = VIEW_SUBDIVISIONS) -> ContourTemplates:
    """:func:`build_templates` of a ``trimesh.Trimesh`` (metres)."""
    return build_templates(np.asarray(mesh.vertices), np.asarray(mesh.faces), depth_render, subdivisions)


def renderer_depth(renderer: Renderer, key: Hashable, mesh: object) -> DepthRender:
    """A :data:`DepthRender` of ``mesh`` by one of the service's GL renderers (this thread's)."""
    return lambda poses, K, size, near, far: renderer.render([SceneItem(key, mesh, pose) for pose in poses], K, size,
                                                             size, depth_only=True, znear=near, zfar=far).depth


def _frame(axis: np.ndarray) -> np.ndarray:
    """(3, 3) an orthonormal right-handed basis (columns) whose third column is ``axis`` (unit)."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    first = np.cross(helper, axis)
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(axis, first), axis], axis=1)


def _welded(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices at the same position (to 1e-7 of the extent) merged, faces re-indexed."""
    extent = float(np.ptp(vertices, axis=0).max()) or 1.0
    keys = np.round(vertices / (extent * 1e-7)).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return vertices[first], inverse.reshape(-1)[faces]


def _shared_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every undirected edge (E, 2) and the faces on its two sides (E, 2); -1 where an edge has
    one face (an open boundary).  An edge on more than two faces pairs its first two."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F, 2)
    owner = np.repeat(np.arange(len(faces)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, owner = edges[order], owner[order]
    first = np.r_[True, (edges[1:] != edges[:-1]).any(axis=1)]
    starts = np.flatnonzero(first)
    counts = np.diff(np.r_[starts, len(edges)])
    second = np.where(counts > 1, owner[np.minimum(starts + 1, len(owner) - 1)], -1)
    return edges[starts], np.stack([owner[starts], second], axis=1)


def _evenly_along(chains: list[np.ndarray], count: int) -> np.ndarray:
    """(count, 2) points evenly spaced by arc length over closed polylines ``chains`` ((L, 2) each)."""
    segments = []
    for chain in chains:
        closed = np.vstack([chain, chain[:1]])
        segments.append((closed[:-1], closed[1:]))
    a = np.concatenate([s[0] for s in segments])
    b = np.concatenate([s[1] for s in segments])
    length = np.linalg.norm(b - a, axis=1)
    cumulative = np.r_[0.0, np.cumsum(length)]
    at = (np.arange(count) + 0.5) * cumulative[-1] / count
    k = np.clip(np.searchsorted(cumulative, at, side="right") - 1, 0, len(a) - 1)
    t = ((at - cumulative[k]) / np.maximum(length[k], 1e-12))[:, None]
    return a[k] + t * (b[k] - a[k])


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M,) samples of a single-channel float image at ``uv`` (M, 2) pixel positions."""
    out = cv2.remap(image, uv[:, 0].astype(np.float32).reshape(1, -1), uv[:, 1].astype(np.float32).reshape(1, -1),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1).astype(np.float64)
