"""The classical render-and-compare refiner (service.classical) and its shard adapter: DIS flow + RANSAC PnP
must actually improve easy poses, and must keep the pose when there is nothing to lock on to."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model_export.classical import ShardClassicalRefiner
from model_export.shapes import make_shape
from model_export.synth import synth_v1_config, write_shard
from service.classical import ClassicalConfig, ClassicalRefiner, RigidObject
from service.metrics import add
from service.rendering import Renderer
from service.scenes import HEIGHT, WIDTH, make_scene, perturb

SEEDS = range(6)


@pytest.fixture(scope="module")
def renderer():
    with Renderer(WIDTH, HEIGHT) as r:
        yield r


@pytest.fixture(scope="module")
def refiner(demo_catalog, renderer):
    return ClassicalRefiner(demo_catalog, renderer, crop_size=160)


def easy_case(catalog, renderer, seed: int):
    """One demo object, no occluder, initial pose off by ~5 degrees and ~1 cm per axis."""
    object_id = catalog.ids()[seed % len(catalog.ids())]
    scene = make_scene(catalog, renderer, np.random.default_rng(seed), object_ids=[object_id], rot_sigma_deg=5.0)
    initial = perturb(scene.poses_gt[0], np.random.default_rng(1000 + seed), rot_sigma_deg=5.0,
                      trans_sigma_m=(0.01, 0.01, 0.01))
    return scene, object_id, initial


def test_refinement_improves_easy_poses(demo_catalog, renderer, refiner) -> None:
    before, after, diameters = [], [], []
    for seed in SEEDS:
        scene, object_id, initial = easy_case(demo_catalog, renderer, seed)
        pose, info = refiner.refine(scene.image, scene.K, object_id, initial, iterations=3)
        points = demo_catalog.get(object_id).points
        before.append(add(initial, scene.poses_gt[0], points))
        after.append(add(pose, scene.poses_gt[0], points))
        diameters.append(demo_catalog.get(object_id).info.diameter)
        assert 1 <= info.iterations_run <= 3
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
    before, after = np.array(before), np.array(after)
    improved = after < before
    assert improved.sum() >= len(SEEDS) - 2, (before, after)
    assert np.median(after) < 0.5 * np.median(before), (before, after)
    assert np.mean(after < 0.1 * np.array(diameters)) >= 0.5  # ADD-0.1d recall of the easy cases


def test_more_iterations_do_not_undo_the_first(demo_catalog, renderer, refiner) -> None:
    scene, object_id, initial = easy_case(demo_catalog, renderer, seed=0)
    points = demo_catalog.get(object_id).points
    one, _ = refiner.refine(scene.image, scene.K, object_id, initial, iterations=1)
    three, info = refiner.refine(scene.image, scene.K, object_id, initial, iterations=3)
    assert add(three, scene.poses_gt[0], points) <= add(one, scene.poses_gt[0], points) + 1e-4
    # each accepted iteration made the render match the image at least as well
    alignments = [info.initial_alignment] + [it.alignment for it in info.iterations if it.accepted]
    assert all(b >= a for a, b in zip(alignments, alignments[1:]))
    json.dumps(info.as_dict())  # diagnostics are plain data


@pytest.mark.parametrize("image_kind", ["grey", "noise"])
def test_nothing_to_lock_on_keeps_the_initial_pose(demo_catalog, renderer, refiner, image_kind: str) -> None:
    scene, object_id, initial = easy_case(demo_catalog, renderer, seed=1)
    if image_kind == "grey":
        image = np.full_like(scene.image, 128)
    else:
        image = np.random.default_rng(0).integers(0, 256, size=scene.image.shape, dtype=np.uint8)
    pose, info = refiner.refine(image, scene.K, object_id, initial, iterations=3)
    np.testing.assert_array_equal(pose, initial)
    assert info.kept_initial and info.final_alignment < refiner.config.min_alignment


def test_too_few_matches_keeps_the_pose(demo_catalog, renderer) -> None:
    """With a match requirement no render can meet, the first iteration fails and the pose stays."""
    scene, object_id, initial = easy_case(demo_catalog, renderer, seed=2)
    strict = ClassicalRefiner(demo_catalog, renderer, config=ClassicalConfig(min_matches=10**6))
    pose, info = strict.refine(scene.image, scene.K, object_id, initial, iterations=3)
    np.testing.assert_array_equal(pose, initial)
    assert info.iterations_run == 1 and not info.iterations[0].accepted
    assert "matches" in info.iterations[0].reason


def test_zero_iterations_return_the_initial_pose(demo_catalog, renderer, refiner) -> None:
    scene, object_id, initial = easy_case(demo_catalog, renderer, seed=3)
    pose, info = refiner.refine(scene.image, scene.K, object_id, initial, iterations=0)
    np.testing.assert_array_equal(pose, initial)
    assert info.iterations_run == 0


def test_trace_has_one_pose_per_asked_iteration(demo_catalog, renderer, refiner) -> None:
    scene, object_id, initial = easy_case(demo_catalog, renderer, seed=4)
    pose, info = refiner.refine(scene.image, scene.K, object_id, initial, iterations=6)
    assert len(info.trace) == 6  # early stopping repeats the last pose
    np.testing.assert_array_equal(info.trace[-1], pose)
    assert info.iterations_run <= 6


# ----------------------------------------------------------------------------- benchmark adapter


def test_shard_adapter_refines_benchmark_samples(tmp_path) -> None:
    """The evaluate command's adapter: reads a shard's full images, rebuilds meshes from their
    seeds, and returns one (B, 4, 4) pose array per iteration equal to direct refinement."""
    path = write_shard((synth_v1_config(), 7, 0, 3, str(tmp_path), True))
    with np.load(path) as shard:
        data = {k: shard[k] for k in ("K", "pose_init", "points", "diameter", "shape_seed", "image")}
    data["_shards"] = np.array([path])
    adapter = ShardClassicalRefiner()
    adapter.attach(data)
    idx = np.array([1, 2])
    batch = {k: v[idx] for k, v in data.items() if k not in ("_shards", "image")}
    batch["index"] = idx
    try:
        poses, scores = adapter.refine(batch, 3)
    finally:
        adapter.close()
    assert len(poses) == 3 and all(p.shape == (2, 4, 4) for p in poses)
    assert scores.shape == (2,) and ((scores >= -1) & (scores <= 1)).all()

    with Renderer(WIDTH, HEIGHT) as direct_renderer:
        direct = ClassicalRefiner(None, direct_renderer)
        for j, i in enumerate(idx):
            seed = int(data["shape_seed"][i])
            obj = RigidObject(seed, make_shape(seed), data["points"][i].astype(np.float64), float(data["diameter"][i]))
            pose, _ = direct.refine_object(data["image"][i], data["K"][i].astype(np.float64), obj,
                                           data["pose_init"][i].astype(np.float64), iterations=3)
            np.testing.assert_allclose(poses[-1][j], pose, atol=1e-9)


def test_shard_adapter_needs_full_images(tmp_path) -> None:
    path = tmp_path / "shard_00000.npz"
    np.savez(path, diameter=np.ones(2, dtype=np.float32))
    with pytest.raises(ValueError, match="no full-image data 'image'"):
        ShardClassicalRefiner().attach({"_shards": np.array([str(path)])})
