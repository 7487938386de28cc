"""Contour templates on disk (service.template_cache): read back equal, keyed by geometry, rebuilt
when unreadable; and a real server that builds them at warm-up and reads them on its next start."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh

from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from model_export.evaluation.objects import ProceduralObjects
from model_export.evaluation.templates import BenchmarkTemplates
from service.client import pose_array
from service.contour_templates import ContourTemplates
from service.template_cache import TemplateCache, geometry_key, read_templates, write_templates
from tests.support import DEMO_OBJECTS, ServerProcess, make_scenes, refine_request, scrape_metrics


def some_templates(seed: int = 0) -> ContourTemplates:
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(12, 3)).astype(np.float32)
    return ContourTemplates(directions / np.linalg.norm(directions, axis=1, keepdims=True),
                            rng.normal(size=(12, 20, 3)).astype(np.float32),
                            rng.normal(size=(12, 20, 3)).astype(np.float32),
                            rng.normal(size=3).astype(np.float32), 0.123)


def must_not_build() -> ContourTemplates:
    raise AssertionError("built although the folder holds this mesh's templates")


def test_written_templates_read_back_equal(tmp_path):
    t = some_templates()
    write_templates(tmp_path / "a.npz", t)
    back = read_templates(tmp_path / "a.npz")
    for name in ("directions", "points", "normals", "centre"):
        np.testing.assert_array_equal(getattr(back, name), getattr(t, name))
    assert back.diameter == t.diameter
    assert [p.name for p in tmp_path.iterdir()] == ["a.npz"]  # no temporary file left behind


def test_the_key_follows_the_geometry_not_the_name():
    box = trimesh.creation.box((0.1, 0.05, 0.02))
    same = trimesh.creation.box((0.1, 0.05, 0.02))
    moved = box.copy()
    moved.vertices[0] += 1e-4
    assert geometry_key(box.vertices, box.faces) == geometry_key(same.vertices, same.faces)
    assert geometry_key(box.vertices, box.faces) != geometry_key(moved.vertices, moved.faces)
    assert geometry_key(box.vertices, box.faces) != geometry_key(box.vertices, box.faces, subdivisions=2)


def test_a_second_cache_on_the_folder_reads_instead_of_building(tmp_path):
    mesh = trimesh.creation.box((0.1, 0.05, 0.02))
    first = TemplateCache(tmp_path)
    built = first.get(mesh, some_templates)
    assert (first.builds, first.hits) == (1, 0)

    second = TemplateCache(tmp_path)
    np.testing.assert_array_equal(second.get(mesh, must_not_build).points, built.points)
    assert (second.builds, second.hits) == (0, 1)
    # another mesh is built, not confused with the first
    other = second.get(trimesh.creation.box((0.2, 0.05, 0.02)), lambda: some_templates(1))
    assert not np.array_equal(other.points, built.points) and second.builds == 1


def test_the_evaluation_keeps_its_templates_as_the_server_does(tmp_path):
    """``BenchmarkTemplates`` (the evaluation's) writes the files the server's cache names: a
    server on the folder reads them, and so does a second evaluation; other view subdivisions
    are other files."""
    objects = ProceduralObjects()
    first = BenchmarkTemplates(objects, str(tmp_path), subdivisions=1)
    built = first.get(7)
    first.close()
    assert len(first.build_seconds) == 1 and (first.disk.builds, first.disk.hits) == (1, 0)
    np.testing.assert_array_equal(TemplateCache(tmp_path, subdivisions=1).get(objects.mesh(7), must_not_build).points,
                                  built.points)
    second = BenchmarkTemplates(objects, str(tmp_path), subdivisions=1)
    np.testing.assert_array_equal(second.get(7).points, built.points)
    assert second.build_seconds == [] and second.disk.hits == 1
    assert not TemplateCache(tmp_path).path(objects.mesh(7)).exists()  # the default subdivisions: another file


def test_an_unreadable_file_is_built_again_and_replaced(tmp_path, caplog):
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    cache = TemplateCache(tmp_path)
    path = cache.path(mesh)
    path.write_bytes(b"PK\x03\x04 truncated")
    with caplog.at_level(logging.WARNING, logger="service.template_cache"):
        got = cache.get(mesh, some_templates)
    assert cache.builds == 1 and "unreadable" in caplog.text
    np.testing.assert_array_equal(read_templates(path).points, got.points)


@pytest.fixture(scope="module")
def demo_scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=5)[0]


def test_the_server_builds_templates_at_warm_up_and_reads_them_after_a_restart(tmp_path, shipped_model_dir,
                                                                              demo_scene):
    folder = tmp_path / "templates"
    objects = sorted(DEMO_OBJECTS.glob("*.ply"))
    with ServerProcess(model=shipped_model_dir, workers=1, template_cache=folder) as proc:
        built = sorted(folder.glob("*.npz"))
        assert len(built) == len(objects)  # one per demo mesh, written before SERVING
        assert "with contour templates" in proc.log()
        metrics = scrape_metrics(proc.metrics_url)
        assert (metrics.value("gmflow_contour_templates_built_total"),
                metrics.value("gmflow_contour_templates_read_total")) == (len(objects), 0)
        with proc.channel() as channel:
            first = pb_grpc.PoseRefinerStub(channel).RefinePose(refine_request(demo_scene), timeout=60)
    stamps = {p: p.stat().st_mtime_ns for p in built}
    with ServerProcess(model=shipped_model_dir, workers=1, template_cache=folder) as proc:
        with proc.channel() as channel:
            again = pb_grpc.PoseRefinerStub(channel).RefinePose(refine_request(demo_scene), timeout=60)
        metrics = scrape_metrics(proc.metrics_url)
        assert (metrics.value("gmflow_contour_templates_built_total"),
                metrics.value("gmflow_contour_templates_read_total")) == (0, len(objects))
    assert {p: p.stat().st_mtime_ns for p in sorted(folder.glob("*.npz"))} == stamps  # read, not rewritten
    np.testing.assert_array_equal(pose_array(again.pose), pose_array(first.pose))
