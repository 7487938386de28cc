"""Household-like shape families (model_export.families): reproducible by seed, well-formed
meshes in their size range, honest symmetries, and texture coordinates that render."""

from __future__ import annotations

from collections import Counter

import numpy as np
import PIL.Image
import pytest
import trimesh
from scipy.spatial import cKDTree

from model_export.families import (HELD_OUT_SHAPE_FAMILIES, MAX_FACES, MIN_FACES, SHAPE_FAMILIES, FamilyShape,
                                   _v1_blob_geometry, make_family_shape, sample_family)
from model_export.shapes import make_shape, mesh_diameter
from service.rendering import Renderer, SceneItem

SEEDS = range(20)
SIZE_RANGE = (0.04, 0.35)


@pytest.fixture(scope="module")
def shapes() -> dict[tuple[str, int], FamilyShape]:
    return {(family, seed): make_family_shape(seed, family) for family in SHAPE_FAMILIES for seed in SEEDS}


def surface_distance(mesh: trimesh.Trimesh, points: np.ndarray, candidates: int = 8) -> np.ndarray:
    """Distance from each point to the mesh surface: the closest point over candidate faces, those
    under the point's nearest dense surface samples and those around its nearest mesh vertices
    (an upper bound, exact unless some other face is closer)."""
    samples, sample_faces = trimesh.sample.sample_surface(mesh, 20_000, seed=0)
    _, nearest_samples = cKDTree(samples).query(points, k=candidates)
    _, nearest_vertices = cKDTree(mesh.vertices).query(points, k=candidates)
    around = mesh.vertex_faces[nearest_vertices].reshape(len(points), -1)  # padded with -1
    faces = np.concatenate([sample_faces[nearest_samples], around], axis=1)
    faces = np.where(faces < 0, faces[:, :1], faces)
    queries = np.repeat(points, faces.shape[1], axis=0)
    closest = trimesh.triangles.closest_point(mesh.triangles[faces.ravel()], queries)
    return np.linalg.norm(closest - queries, axis=1).reshape(len(points), -1).min(axis=1)


def symmetry_errors(shape: FamilyShape, transforms: list[np.ndarray], count: int = 200) -> np.ndarray:
    """For each transform, the largest distance (a fraction of the diameter) from the
    transformed vertices (a fixed sample of them) to the untransformed surface."""
    picked = shape.vertices[np.random.default_rng(0).choice(len(shape.vertices), size=count, replace=False)]
    moved = np.concatenate([picked @ t[:3, :3].T + t[:3, 3] for t in transforms])
    distances = surface_distance(shape.trimesh(), moved).reshape(len(transforms), count)
    return distances.max(axis=1) / shape.diameter


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, axis)


# ----------------------------------------------------------------------------- determinism and form


@pytest.mark.parametrize("family", SHAPE_FAMILIES)
def test_same_seed_and_family_give_identical_arrays_and_another_seed_differs(family, shapes):
    again = make_family_shape(3, family)
    first = shapes[(family, 3)]
    for name in ("vertices", "faces", "uv", "discrete_symmetries", "up_axis"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name), err_msg=name)
    assert again.diameter == first.diameter
    other = shapes[(family, 4)]
    assert other.vertices.shape != first.vertices.shape or not np.array_equal(other.vertices, first.vertices)


@pytest.mark.parametrize("family", SHAPE_FAMILIES)
def test_every_family_builds_well_formed_meshes_in_the_size_range(family, shapes):
    for seed in SEEDS:
        shape = shapes[(family, seed)]
        assert shape.family == family
        v, f, uv = shape.vertices, shape.faces, shape.uv
        assert v.dtype == np.float64 and v.shape[1] == 3 and np.isfinite(v).all()
        assert f.dtype == np.int64 and f.shape[1] == 3 and f.min() >= 0 and f.max() < len(v)
        assert uv.shape == (len(v), 2) and uv.min() >= 0.0 and uv.max() <= 1.0
        assert MIN_FACES <= len(f) <= MAX_FACES, (seed, len(f))
        assert SIZE_RANGE[0] * 0.99 <= shape.diameter <= SIZE_RANGE[1] * 1.01
        if seed < 3:  # the reference diameter is slow on smooth shapes
            assert mesh_diameter(v) == pytest.approx(shape.diameter, rel=1e-9)
        np.testing.assert_allclose((v.min(axis=0) + v.max(axis=0)) / 2, 0.0, atol=1e-9)
        assert np.linalg.norm(shape.up_axis) == pytest.approx(1.0)
        if shape.symmetric_axis is not None:
            assert np.linalg.norm(shape.symmetric_axis) == pytest.approx(1.0)
        assert shape.discrete_symmetries.shape[1:] == (4, 4)
        assert not v.flags.writeable and not uv.flags.writeable


@pytest.mark.parametrize("family", SHAPE_FAMILIES)
def test_faces_are_wound_outwards(family, shapes):
    for seed in SEEDS:
        mesh = shapes[(family, seed)].trimesh()
        # Outward on average: the area-weighted normal points away from the centre.
        outwardness = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center) @ mesh.area_faces
        assert outwardness > 0, seed
        assert mesh.volume > 0, seed  # surfaces are closed (a mug handle's open ends hide in the wall)


def test_diameters_spread_over_the_size_range():
    diameters = [make_family_shape(seed, "box", size_range=(0.1, 0.2)).diameter for seed in range(40)]
    assert min(diameters) < 0.125 and max(diameters) > 0.175
    assert all(0.1 <= d <= 0.2 for d in diameters)


def test_unknown_family_is_refused():
    with pytest.raises(ValueError, match="unknown shape family"):
        make_family_shape(0, "teapot")


def test_blob_family_is_the_v1_shape_geometry():
    for seed in range(4):
        vertices, faces = _v1_blob_geometry(seed)
        v1 = make_shape(seed)
        np.testing.assert_array_equal(faces, v1.faces)

        def unit(points):
            points = points - (points.min(axis=0) + points.max(axis=0)) / 2
            return points / mesh_diameter(points)

        np.testing.assert_allclose(unit(vertices), unit(np.asarray(v1.vertices)), atol=1e-9)


# ----------------------------------------------------------------------------- families drawn


def test_training_draws_never_give_a_held_out_family_and_benchmark_draws_do():
    rng = np.random.default_rng(0)
    training = Counter(sample_family(rng, held_out=False) for _ in range(4000))
    assert not set(training) & set(HELD_OUT_SHAPE_FAMILIES)
    assert set(training) == set(SHAPE_FAMILIES) - set(HELD_OUT_SHAPE_FAMILIES)
    benchmark = Counter(sample_family(rng, held_out=True) for _ in range(4000))
    assert set(benchmark) == set(SHAPE_FAMILIES)
    for family in HELD_OUT_SHAPE_FAMILIES:  # its fair share: one in len(SHAPE_FAMILIES)
        assert benchmark[family] / 4000 == pytest.approx(1 / len(SHAPE_FAMILIES), abs=0.03)


# ----------------------------------------------------------------------------- symmetries


@pytest.mark.parametrize("family", SHAPE_FAMILIES)
def test_declared_symmetries_map_the_geometry_onto_itself(family, shapes):
    for seed in range(8):
        shape = shapes[(family, seed)]
        transforms = list(shape.discrete_symmetries)
        for transform in transforms:
            np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-12)
        if shape.symmetric_axis is not None:
            transforms += [rotation_about(shape.symmetric_axis, angle) for angle in (0.37, 1.9, 3.3)]
        if transforms:
            errors = symmetry_errors(shape, transforms)
            assert errors.max() < 0.01, (seed, errors)


def test_symmetry_check_catches_a_rotation_that_is_not_one(shapes):
    mug = shapes[("mug", 0)]
    assert mug.symmetric_axis is None and len(mug.discrete_symmetries) == 0
    quarter_turn = rotation_about(mug.up_axis, np.pi / 2)
    assert symmetry_errors(mug, [quarter_turn])[0] > 0.05  # the handle moves off the surface


def test_symmetries_per_family():
    counts = Counter(len(make_family_shape(seed, "box").discrete_symmetries) for seed in range(40))
    assert counts[3] > 0 and counts[23] > 0  # a box of three different extents; a cube
    assert set(counts) <= {1, 3, 7, 23}  # the rotation groups of boxes (lidded ones keep +z up)
    for family in ("cylinder", "bottle", "bowl"):
        assert all(make_family_shape(seed, family).symmetric_axis is not None for seed in range(5))
    for family in ("mug", "organic", "tool", "blob"):
        for seed in range(5):
            shape = make_family_shape(seed, family)
            assert shape.symmetric_axis is None and len(shape.discrete_symmetries) == 0


# ----------------------------------------------------------------------------- texture


def checker(first=(220, 40, 40), second=(40, 60, 220), squares=8, size=512) -> PIL.Image.Image:
    y, x = np.mgrid[0:size, 0:size] * squares // size
    return PIL.Image.fromarray(np.where(((x + y) % 2 == 0)[..., None], first, second).astype(np.uint8))


@pytest.mark.parametrize("family", ["box", "cylinder", "mug", "organic"])
def test_textured_shape_renders_with_its_texture(family):
    shape = make_family_shape(1, family)
    mesh = shape.trimesh()
    mesh.visual = trimesh.visual.TextureVisuals(uv=shape.uv, image=checker())
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.euler_matrix(2.2, 0.3, 0.6)[:3, :3]  # oblique: several sides visible
    pose[2, 3] = 2.5 * shape.diameter
    K = np.array([[400.0, 0.0, 127.5], [0.0, 400.0, 127.5], [0.0, 0.0, 1.0]])
    with Renderer(256, 256) as renderer:
        out = renderer.render([SceneItem(("family", family), mesh, pose)], K)
    pixels = out.rgb[out.mask].astype(np.int64)
    assert len(pixels) > 2000
    reddish = (pixels[:, 0] > pixels[:, 2] + 30).mean()
    bluish = (pixels[:, 2] > pixels[:, 0] + 30).mean()
    assert reddish > 0.15 and bluish > 0.15, (reddish, bluish)  # both checker colours show
