"""The object catalog (service.catalog): BOP models folders, mm -> m, the bounded mesh cache,
and clear errors for every kind of bad folder.  Bad folders are written by the tests."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from service.catalog import ObjectCatalog
from service.errors import ModelError, NotFound
from tests.support import DEMO_OBJECTS

BOX_MM = (100.0, 60.0, 40.0)


def write_box(path: Path, extents_mm=BOX_MM) -> None:
    box = trimesh.creation.box(extents=extents_mm)
    box.visual.vertex_colors = np.array([180, 120, 60, 255], dtype=np.uint8)
    box.export(path)


def write_folder(root: Path, entries: dict[str, dict], meshes: dict[str, tuple] | None = None) -> Path:
    """A BOP models folder: ``models_info.json`` from ``entries`` and a box mesh per id
    (``meshes`` maps id -> extents in mm; every entry gets a default box when omitted)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "models_info.json").write_text(json.dumps(entries))
    for object_id in entries:
        if meshes is None or object_id in meshes:
            extents = (meshes or {}).get(object_id, BOX_MM)
            write_box(root / f"obj_{int(object_id):06d}.ply", extents)
    return root


def box_info(extents_mm=BOX_MM, **extra) -> dict:
    return {"diameter": float(np.linalg.norm(extents_mm)), **extra}


# ----------------------------------------------------------------------------- the demo folder


def test_demo_folder_loads_in_metres(demo_catalog: ObjectCatalog) -> None:
    info_json = json.loads((DEMO_OBJECTS / "models_info.json").read_text())
    assert demo_catalog.ids() == sorted(info_json, key=int)
    assert len(demo_catalog.ids()) >= 5
    for object_id, entry in info_json.items():
        obj = demo_catalog.get(object_id)
        assert obj.info.diameter == pytest.approx(entry["diameter"] / 1000.0)
        assert obj.info.name == entry["name"]
        assert obj.points.shape == (demo_catalog.num_points, 3)
        # points and mesh in metres: inside the bounding box models_info gives in mm
        lo = np.array([entry["min_x"], entry["min_y"], entry["min_z"]]) / 1000.0
        size = np.array([entry["size_x"], entry["size_y"], entry["size_z"]]) / 1000.0
        assert (obj.points >= lo - 1e-6).all() and (obj.points <= lo + size + 1e-6).all()
        np.testing.assert_allclose(obj.mesh.bounds, [lo, lo + size], atol=1e-6)
        np.testing.assert_allclose(obj.bbox_corners.min(axis=0), lo, atol=1e-6)
        # no two surface points are further apart than the diameter
        assert np.linalg.norm(obj.points.max(axis=0) - obj.points.min(axis=0)) <= np.linalg.norm(size) + 1e-6
        assert obj.vertex_count > 0 and obj.face_count > 0
        assert obj.mesh.visual.kind in ("vertex", "texture")  # coloured for rendering


def test_folder_of_boxes_converts_millimetres(tmp_path: Path) -> None:
    folder = write_folder(tmp_path / "models", {"7": box_info(name="crate")})
    catalog = ObjectCatalog(folder, num_points=500)
    obj = catalog.get("7")
    assert obj.info.name == "crate"
    assert obj.info.diameter == pytest.approx(np.linalg.norm(BOX_MM) / 1000.0)
    np.testing.assert_allclose(obj.mesh.extents, np.array(BOX_MM) / 1000.0)
    np.testing.assert_allclose(np.abs(obj.points).max(axis=0), np.array(BOX_MM) / 2000.0, rtol=0.05)
    assert obj.info.mesh_path == (folder / "obj_000007.ply").resolve()
    assert not obj.info.symmetric and obj.symmetries[0].shape == (4, 4) and len(obj.symmetries) == 1


def test_symmetries_are_converted_to_metres(tmp_path: Path) -> None:
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    flip[:3, 3] = [0.0, 0.0, 20.0]  # mm
    entry = box_info(symmetries_discrete=[flip.ravel().tolist()],
                     symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 5.0, 0]}])
    catalog = ObjectCatalog(write_folder(tmp_path / "models", {"1": entry}))
    info = catalog.info("1")
    assert info.symmetric
    np.testing.assert_allclose(info.symmetries_discrete[0][:3, 3], [0.0, 0.0, 0.02])
    np.testing.assert_allclose(info.symmetries_continuous[0]["offset"], [0.0, 0.005, 0.0])
    assert len(catalog.get("1").symmetries) > 2


# ----------------------------------------------------------------------------- the cache


def test_cache_counts_hits_and_misses(tmp_path: Path) -> None:
    catalog = ObjectCatalog(write_folder(tmp_path / "models", {"1": box_info(), "2": box_info()}))
    first = catalog.get("1")
    assert (catalog.hits, catalog.misses) == (0, 1)
    assert catalog.get("1") is first
    catalog.get("2")
    catalog.get("1")
    assert (catalog.hits, catalog.misses) == (2, 2)
    assert catalog.cached_bytes == first.nbytes + catalog.get("2").nbytes


def test_cache_is_bounded_and_evicts_least_recently_used(tmp_path: Path) -> None:
    ids = [str(i) for i in range(1, 6)]
    folder = write_folder(tmp_path / "models", {i: box_info() for i in ids})
    one = ObjectCatalog(folder).get("1").nbytes  # all boxes are the same size
    catalog = ObjectCatalog(folder, max_cache_bytes=int(2.5 * one))
    for object_id in ids:
        catalog.get(object_id)
        assert catalog.cached_bytes <= catalog.max_cache_bytes
    assert catalog.cached_bytes == 2 * one
    misses = catalog.misses
    catalog.get("5")  # most recent: still cached
    catalog.get("4")
    assert catalog.misses == misses
    catalog.get("1")  # evicted long ago: loaded again
    assert catalog.misses == misses + 1
    catalog.get("4")  # "5" was the least recently used, not "4"
    assert catalog.misses == misses + 1


def write_textured_box(path: Path, side_px: int) -> None:
    """A box with UVs and a ``side_px`` square RGB texture, as a binary glTF (texture embedded)."""
    box = trimesh.creation.box(extents=BOX_MM)
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    pixels = np.random.default_rng(1).integers(0, 255, (side_px, side_px, 3), dtype=np.uint8)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(pixels))
    box.export(path)


def test_a_texture_counts_against_the_cache_bound(tmp_path: Path) -> None:
    folder = tmp_path / "models"
    folder.mkdir()
    (folder / "models_info.json").write_text(json.dumps({i: box_info() for i in ("1", "2", "3")}))
    for object_id in ("1", "2"):
        write_textured_box(folder / f"obj_{int(object_id):06d}.glb", 512)
    write_box(folder / "obj_000003.ply")
    textured, plain = ObjectCatalog(folder).get("1"), ObjectCatalog(folder).get("3")
    assert textured.mesh.visual.kind == "texture"
    assert textured.nbytes >= plain.nbytes + 3 * 512 * 512 * 3  # the pixels, in memory about three times
    catalog = ObjectCatalog(folder, max_cache_bytes=int(1.5 * textured.nbytes))
    catalog.get("1")
    catalog.get("2")
    assert catalog.cached_bytes == textured.nbytes  # the second texture evicted the first


def test_an_object_bigger_than_the_bound_is_still_served(tmp_path: Path) -> None:
    catalog = ObjectCatalog(write_folder(tmp_path / "models", {"1": box_info(), "2": box_info()}), max_cache_bytes=1)
    assert catalog.get("1").mesh is not None
    catalog.get("2")
    assert catalog.cached_bytes == catalog.get("2").nbytes  # only the newest is kept


def test_concurrent_gets_load_each_mesh_once(tmp_path: Path) -> None:
    catalog = ObjectCatalog(write_folder(tmp_path / "models", {"1": box_info(), "2": box_info()}))
    start = threading.Barrier(6)
    got: list = []

    def work(object_id: str) -> None:
        start.wait(timeout=30)
        got.append(catalog.get(object_id))

    threads = [threading.Thread(target=work, args=(str(1 + i % 2),)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(got) == 6 and catalog.misses == 2 and catalog.hits == 4
    assert len({id(model) for model in got}) == 2


# ----------------------------------------------------------------------------- bad folders


def test_unknown_object_id_is_not_found(demo_catalog: ObjectCatalog) -> None:
    with pytest.raises(NotFound, match="'999'"):
        demo_catalog.get("999")
    with pytest.raises(NotFound):
        demo_catalog.info("")
    assert "999" not in demo_catalog and "1" in demo_catalog


def test_missing_models_info(tmp_path: Path) -> None:
    (tmp_path / "models").mkdir()
    write_box(tmp_path / "models" / "obj_000001.ply")
    with pytest.raises(ModelError, match="models_info.json"):
        ObjectCatalog(tmp_path / "models")
    with pytest.raises(ModelError, match="models_info.json"):
        ObjectCatalog(tmp_path / "does-not-exist")


@pytest.mark.parametrize("text, message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "keyed by object id"),
    ('{"1": {"name": "no diameter"}}', "diameter"),
    ('{"1": {"diameter": -3}}', "positive"),
    ('{"1": {"diameter": "NaN"}}', "positive"),
    ('{"abc": {"diameter": 10}}', "integers"),
    ('{"1": {"diameter": "ten"}}', "number"),
    ('{"1": {"diameter": 10, "symmetries_discrete": [[1, 0, 0]]}}', "symmetries"),
    ('{"1": {"diameter": 10, "symmetries_continuous": [{"offset": [0, 0, 0]}]}}', "symmetries"),
    ('{"1": {"diameter": 10, "symmetries_continuous": [{"axis": [0, 0, 0]}]}}', "symmetries"),
])
def test_malformed_models_info(tmp_path: Path, text: str, message: str) -> None:
    folder = tmp_path / "models"
    folder.mkdir()
    (folder / "models_info.json").write_text(text)
    write_box(folder / "obj_000001.ply")
    with pytest.raises(ModelError, match=message):
        ObjectCatalog(folder)


def test_missing_mesh_file_is_named(tmp_path: Path) -> None:
    folder = write_folder(tmp_path / "models", {"1": box_info(), "2": box_info()}, meshes={"1": BOX_MM})
    with pytest.raises(ModelError, match="obj_000002"):
        ObjectCatalog(folder)


@pytest.mark.parametrize("content", [b"", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2", b"\x00\xff" * 500])
def test_corrupt_mesh_file_is_named(tmp_path: Path, content: bytes) -> None:
    folder = write_folder(tmp_path / "models", {"1": box_info(), "2": box_info()})
    (folder / "obj_000002.ply").write_bytes(content)
    catalog = ObjectCatalog(folder)  # meshes load lazily; the good one still works
    assert catalog.get("1").face_count == 12
    with pytest.raises(ModelError, match="obj_000002.ply"):
        catalog.get("2")
    with pytest.raises(ModelError, match="obj_000002.ply"):  # and again: a failure is not cached
        catalog.get("2")


def test_mesh_without_triangles_is_refused(tmp_path: Path) -> None:
    folder = write_folder(tmp_path / "models", {"1": box_info()}, meshes={})
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(10, 3))).export(folder / "obj_000001.ply")
    with pytest.raises(ModelError, match="obj_000001.ply"):
        ObjectCatalog(folder).get("1")


def test_symlink_escaping_the_folder_is_refused(tmp_path: Path) -> None:
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    write_box(outside / "secret.ply")
    folder = write_folder(tmp_path / "models", {"1": box_info()}, meshes={})
    (folder / "obj_000001.ply").symlink_to(outside / "secret.ply")
    with pytest.raises(ModelError, match="outside"):
        ObjectCatalog(folder)


def test_symlink_inside_the_folder_is_allowed(tmp_path: Path) -> None:
    folder = write_folder(tmp_path / "models", {"1": box_info(), "2": box_info()}, meshes={"1": BOX_MM})
    (folder / "obj_000002.ply").symlink_to(folder / "obj_000001.ply")
    assert ObjectCatalog(folder).get("2").face_count == 12


@pytest.mark.parametrize("object_id", ["../1", "1/../../x", "/etc/passwd", "-1", "1.0", "\u00b2"])
def test_ids_that_could_name_a_path_are_refused(tmp_path: Path, object_id: str) -> None:
    """Mesh paths are built from the id, so an id is a non-negative integer and nothing else."""
    folder = write_folder(tmp_path / "models", {object_id: box_info()}, meshes={})
    with pytest.raises(ModelError, match="integers"):
        ObjectCatalog(folder)


def test_catalog_folder_given_through_a_symlink(tmp_path: Path) -> None:
    """The folder itself may be a link (e.g. a mounted volume): its meshes are inside it."""
    folder = write_folder(tmp_path / "real", {"1": box_info()})
    (tmp_path / "link").symlink_to(folder, target_is_directory=True)
    assert ObjectCatalog(tmp_path / "link").get("1").face_count == 12
