"""Generator v2: determinism, coverage of families and appearance classes, the camera's
ranges, the texture pipeline, held-out objects, and the reserved asset packages."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from model_export.families import HELD_OUT_SHAPE_FAMILIES, SHAPE_FAMILIES
from model_export.synth import SHARD_KEYS, write_shard
from model_export.synth_v2 import (BENCHMARK_OBJECT_SEED_OFFSET, V2_KEYS, V2Config, V2SampleGenerator, apply_sensor,
                                   kelvin_to_rgb, make_generated_object, synth_v2_config)
from model_export.textures import APPEARANCE_CLASSES, HELD_OUT_TEXTURE_FAMILIES
from model_export.track_v2 import export_objects, make_sequence, markdown, perturbed_start, summarize
from service.catalog import ObjectCatalog
from service.rendering import FIXED_LIGHTING, Renderer, SceneItem

ROOT = Path(__file__).resolve().parents[1]
RESERVED_PACKAGES = ("pybullet", "pybullet_data", "robosuite")


@pytest.fixture(scope="module")
def generator():
    gen = V2SampleGenerator(V2Config(), pool_seed=(7, 0))
    yield gen
    gen.close()


def test_a_sample_is_a_function_of_its_seed(generator):
    other = V2SampleGenerator(V2Config(), pool_seed=(7, 0))
    try:
        a = generator.generate(np.random.default_rng([5, 0, 1]), full_image=True)
        b = other.generate(np.random.default_rng([5, 0, 1]), full_image=True)
    finally:
        other.close()
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    c = generator.generate(np.random.default_rng([5, 0, 2]))
    assert not np.array_equal(a["target"], c["target"])


def test_a_sample_has_every_key_and_sane_values(generator):
    s = generator.generate(np.random.default_rng([11, 0, 0]), full_image=True)
    for key in SHARD_KEYS + V2_KEYS + ("image", "scene_depth"):
        assert key in s, key
    assert s["target"].shape == (128, 128, 3) and s["source"].shape == (128, 128, 3)
    assert s["source_depth"].max() > 0
    assert 0.15 <= float(s["visib_fract"]) <= 1.0
    assert s["symmetries"].shape == (64, 4, 4)
    np.testing.assert_allclose(s["symmetries"][0], np.eye(4), atol=1e-6)
    assert s["image"].shape in ((480, 640, 3), (720, 1280, 3))
    assert 0.04 * 0.99 <= float(s["diameter"]) <= 0.35 * 1.01


def test_an_object_that_cannot_be_shown_visible_enough_is_replaced_by_another(generator, monkeypatch):
    """A sample whose first object finds no arrangement visible enough (it happened on the
    occluder-dense split) draws another object instead of failing the whole shard."""
    tried = []
    arrange = generator._visible_view

    def first_object_never_fits(rng, obj, *args):
        tried.append(obj.seed)
        return None if len(tried) == 1 else arrange(rng, obj, *args)

    monkeypatch.setattr(generator, "_visible_view", first_object_never_fits)
    s = generator.generate(np.random.default_rng([11, 0, 0]))
    assert len(tried) == 2 and tried[0] != tried[1]
    assert int(s["shape_seed"]) == tried[1]
    assert float(s["visib_fract"]) >= V2Config().min_visible

    monkeypatch.setattr(generator, "_visible_view", lambda *args: None)
    with pytest.raises(RuntimeError, match="sufficiently visible"):
        generator.generate(np.random.default_rng([11, 0, 0]))


def test_the_camera_reaches_its_ranges(generator):
    rng = np.random.default_rng(3)
    Ks = np.array([generator.camera(rng, 640, 480) for _ in range(400)])
    fx, fy, cx, cy = Ks[:, 0, 0], Ks[:, 1, 1], Ks[:, 0, 2], Ks[:, 1, 2]
    assert fx.min() < 470 and fx.max() > 730 and fx.min() >= 450 and fx.max() <= 750
    assert np.all(np.abs(fy / fx - 1) <= 0.03 + 1e-9)
    assert np.abs(cx - 320).max() > 25 and np.abs(cx - 320).max() <= 30
    assert np.abs(cy - 240).max() > 25 and np.abs(cy - 240).max() <= 30
    ups = np.array([generator.up_direction(rng) for _ in range(400)])
    pitch = np.degrees(np.arcsin(-ups[:, 2]))
    assert pitch.min() < 15 and pitch.max() > 65


def test_every_family_and_appearance_class_appears_and_benchmark_objects_are_held_out():
    train = [make_generated_object(seed) for seed in range(150)]
    bench = [make_generated_object(BENCHMARK_OBJECT_SEED_OFFSET + seed) for seed in range(150)]
    train_families = {o.family for o in train}
    assert train_families == set(SHAPE_FAMILIES) - set(HELD_OUT_SHAPE_FAMILIES)
    assert {o.family for o in bench} == set(SHAPE_FAMILIES)
    for objs in (train, bench):
        assert {o.appearance.cls for o in objs} == set(APPEARANCE_CLASSES)
    assert not {o.appearance.family for o in train} & set(HELD_OUT_TEXTURE_FAMILIES)
    assert {o.appearance.family for o in bench} & set(HELD_OUT_TEXTURE_FAMILIES)


def test_objects_rebuild_identically_and_only_flat_symmetric_shapes_are_symmetric():
    for seed in range(40):
        a, b = make_generated_object(seed), make_generated_object(seed)
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        np.testing.assert_array_equal(a.appearance.image, b.appearance.image)
        np.testing.assert_array_equal(a.points, b.points)
        geometric = a.shape.symmetric_axis is not None or len(a.shape.discrete_symmetries) > 0
        assert a.symmetric == (geometric and a.appearance.cls == "flat")
        if a.symmetric:  # every stored transform maps the model points onto the surface
            tree_pts = a.points.astype(np.float64)
            for transform in a.symmetries[:8]:
                moved = tree_pts @ transform[:3, :3].T + transform[:3, 3]
                d = np.linalg.norm(moved[:, None] - tree_pts[None], axis=-1).min(axis=1)
                assert np.median(d) < 0.03 * a.diameter


def test_the_texture_pipeline_renders_uv_texture_pixels_where_they_belong():
    """A square facing the camera whose texture is red on its left half and blue on its right:
    the rendered pixels take the texture's colours on the matching sides."""
    texture = np.zeros((64, 64, 3), np.uint8)
    texture[:, :32] = (220, 30, 30)
    texture[:, 32:] = (30, 30, 220)
    quad = trimesh.Trimesh(vertices=[[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]],
                           faces=[[0, 2, 1], [0, 3, 2]], process=False)
    # u along +x (image right), v = 1 - y so that the texture's top row is at the square's top
    quad.visual = trimesh.visual.TextureVisuals(uv=[[0, 1], [1, 1], [1, 0], [0, 0]], image=Image.fromarray(texture))
    pose = np.eye(4)
    pose[2, 3] = 0.5
    K = np.array([[500.0, 0, 63.5], [0, 500.0, 63.5], [0, 0, 1]])
    with Renderer(128, 128) as renderer:
        out = renderer.render([SceneItem("quad", quad, pose)], K, lighting=FIXED_LIGHTING)
    assert out.mask[64, 40] and out.mask[64, 88]
    left, right = out.rgb[50:78, 25:55].reshape(-1, 3).mean(0), out.rgb[50:78, 73:103].reshape(-1, 3).mean(0)
    assert left[0] > 2 * left[2] and right[2] > 2 * right[0], (left, right)


def test_the_sensor_model_keeps_the_image_and_changes_it():
    rng = np.random.default_rng(0)
    image = np.full((48, 64, 3), 128, np.uint8)
    image[:, 32:] = 40
    out = apply_sensor(image, rng)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert not np.array_equal(out, image)
    assert out[:, :28].mean() > out[:, 36:].mean() + 40  # the edge survives the noise and blur
    assert kelvin_to_rgb(2700)[2] < kelvin_to_rgb(6500)[2]


def test_a_benchmark_shard_stacks_one_image_size_per_shard(tmp_path):
    cfg = synth_v2_config()
    path = write_shard((cfg, 2026, 3, 2, str(tmp_path), True))  # shard 3: the 1280x720 one
    with np.load(path) as shard:
        assert shard["image"].shape == (2, 720, 1280, 3)
        assert shard["scene_depth"].shape == (2, 720, 1280)
        assert np.all(shard["generator"] == 2)
        assert np.all(shard["shape_seed"] >= BENCHMARK_OBJECT_SEED_OFFSET)


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "import_module", "__import__", "find_spec"):
            names |= {a.value.split(".")[0] for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)}
    return names


def test_no_module_of_the_project_imports_a_reserved_asset_package():
    """pybullet / pybullet_data / robosuite assets are reserved for held-out checks."""
    files = [p for folder in ("service", "model_export", "scripts", "tests", "research") if (ROOT / folder).exists()
             for p in (ROOT / folder).rglob("*.py")]
    assert len(files) > 50
    offenders = {str(p.relative_to(ROOT)): sorted(_imported_modules(p) & set(RESERVED_PACKAGES)) for p in files}
    assert not {k: v for k, v in offenders.items() if v}
    dependencies = (ROOT / "pyproject.toml").read_text().lower()
    assert not any(name in dependencies for name in ("pybullet", "robosuite"))


def test_tracking_sequences_are_deterministic_and_their_objects_load_as_a_bop_folder(tmp_path):
    a, b = make_sequence(0, 5, frames=4), make_sequence(0, 5, frames=4)
    for x, y in zip(a.images, b.images):
        np.testing.assert_array_equal(x, y)
    assert a.occluder_from == 2 and not np.array_equal(a.images[1], a.images[2])
    steps = [np.degrees(np.arccos(np.clip((np.trace(p[:3, :3].T @ q[:3, :3]) - 1) / 2, -1, 1)))
             for p, q in zip(a.poses_gt, a.poses_gt[1:])]
    np.testing.assert_allclose(steps, 1.0, atol=1e-6)
    start = perturbed_start(a.poses_gt[0], np.random.default_rng(0))
    assert abs(np.linalg.norm(start[:3, 3] - a.poses_gt[0][:3, 3]) - 0.005) < 1e-9
    export_objects([a], tmp_path)
    model = ObjectCatalog(tmp_path).get(a.object_id)
    assert abs(model.info.diameter - a.obj.diameter) < 1e-6
    assert abs(float(np.ptp(model.mesh.vertices, axis=0).max()) - float(np.ptp(a.obj.mesh.vertices, axis=0).max())) < 1e-4


def test_a_tracking_report_counts_lost_tracks_and_names_the_server_flags_it_ran_with():
    sequences = [make_sequence(i, 5, frames=4) for i in range(2)]
    errors = [np.array([0.05, 0.08, 0.2, 0.09]), np.array([0.4, 0.05, 0.05, 0.05])]
    report = summarize(sequences, errors)
    assert report["tracks_lost"] == 1 and report["first_lost_frame"] == [None, 0]
    assert report["within_0.1d_pct"] == 75.0
    report.update({"model": "m", "seed": 5, "iterations": 4, "families": ["a", "b"], "appearance": ["x", "y"]})
    assert "server flags" not in markdown(report, "cmd")
    report["serve_args"] = ["--never-worse", "true"]
    assert "server flags: --never-worse true." in markdown(report, "cmd")
