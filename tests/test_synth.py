"""The synthetic data generator: reproducible by seed, and every sample is what training and
the service assume (crop around the initial pose, noise model, ground-truth flow)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from model_export.synth import (NUM_POINTS, SHARD_KEYS, SampleGenerator, SynthConfig, fine_train_config,
                                occluded_train_config, sample_initial_pose)
from service import geometry as geo
from service.rendering import SceneItem

CROP = 64
CFG = SynthConfig(crop_size=CROP, num_shapes=3)


@pytest.fixture(scope="module")
def generator():
    gen = SampleGenerator(CFG)
    yield gen
    gen.close()


@pytest.fixture(scope="module")
def samples(generator) -> list[dict]:
    return [generator.generate(np.random.default_rng([5, 0, i])) for i in range(3)]


def test_same_seed_gives_identical_samples_and_another_seed_differs(generator, samples):
    again = generator.generate(np.random.default_rng([5, 0, 0]))
    for key in SHARD_KEYS:
        np.testing.assert_array_equal(again[key], samples[0][key], err_msg=key)
    other = samples[1]
    assert not np.array_equal(other["pose_gt"], samples[0]["pose_gt"])
    assert not np.array_equal(other["target"], samples[0]["target"])


def test_a_fresh_generator_reproduces_a_sample(samples):
    """Determinism does not hang on the generator's caches or its GL context."""
    gen = SampleGenerator(CFG)
    try:
        fresh = gen.generate(np.random.default_rng([5, 0, 2]))
    finally:
        gen.close()
    for key in SHARD_KEYS:
        np.testing.assert_array_equal(fresh[key], samples[2][key], err_msg=key)


def test_sample_keys_shapes_and_dtypes(samples):
    expected = {
        "target": ((CROP, CROP, 3), np.uint8), "source": ((CROP, CROP, 3), np.uint8),
        "source_depth": ((CROP, CROP), np.float32), "K_crop": ((3, 3), np.float32), "K": ((3, 3), np.float32),
        "pose_init": ((4, 4), np.float32), "pose_gt": ((4, 4), np.float32), "points": ((NUM_POINTS, 3), np.float32),
        "diameter": ((), np.float32), "visib_fract": ((), np.float32), "shape_seed": ((), np.int64),
    }
    assert set(expected) == set(SHARD_KEYS)
    for sample in samples:
        assert set(sample) == set(SHARD_KEYS)
        for key, (shape, dtype) in expected.items():
            assert np.shape(sample[key]) == shape and np.asarray(sample[key]).dtype == dtype, key


def test_sample_follows_the_noise_model_and_ranges(samples):
    for s in samples:
        assert CFG.min_visible <= float(s["visib_fract"]) <= 1.0
        assert CFG.depth_range[0] <= s["pose_gt"][2, 3] <= CFG.depth_range[1]
        r_init, r_gt = s["pose_init"][:3, :3].astype(np.float64), s["pose_gt"][:3, :3].astype(np.float64)
        assert geo.rotation_angle_deg(r_init, r_gt) <= CFG.rot_noise_max_deg + 1e-3
        dt = np.abs(s["pose_init"][:3, 3] - s["pose_gt"][:3, 3])
        assert (dt < 6 * np.asarray(CFG.trans_noise_m)).all()  # 6 sigma
        assert 0 <= int(s["shape_seed"]) < CFG.num_shapes
        pts = s["points"]
        assert 0.5 * s["diameter"] < np.ptp(pts, axis=0).max() <= s["diameter"] * 1.001


def test_crop_is_centred_on_the_initial_pose_and_the_render_is_there(samples):
    for s in samples:
        uv = geo.project_points(s["K_crop"].astype(np.float64),
                                geo.transform_points(s["pose_init"].astype(np.float64), s["points"].astype(np.float64)))
        centre = (uv.min(axis=0) + uv.max(axis=0)) / 2
        np.testing.assert_allclose(centre, [(CROP - 1) / 2] * 2, atol=0.6)
        side = float(np.max(uv.max(axis=0) - uv.min(axis=0)))
        assert CROP / CFG.crop_scale[1] - 1 <= side <= CROP / CFG.crop_scale[0] + 1
        mask = s["source_depth"] > 0
        assert mask.sum() > 0.1 * CROP * CROP
        assert (s["source"][~mask] == 0).all()  # plain black background, as the service renders


def test_ground_truth_flow_carries_render_pixels_onto_the_true_silhouette(generator, samples):
    """u + flow_gt(u) must land on the object rendered at the true pose (same K_crop): the
    flow from the source depth and the two poses is the one the loss trains towards."""
    for s in samples:
        K_crop = s["K_crop"].astype(np.float64)
        pose0, pose_gt = s["pose_init"].astype(np.float64), s["pose_gt"].astype(np.float64)
        depth = s["source_depth"].astype(np.float64)
        mask = depth > 0
        flow = geo.pose_to_flow(geo.backproject_depth(depth, K_crop, pose0), mask, K_crop, pose_gt)
        mesh = generator._shape(int(s["shape_seed"]))[0]
        truth = generator.renderer.render([SceneItem(int(s["shape_seed"]), mesh, pose_gt)], K_crop, CROP, CROP,
                                          depth_only=True).mask
        # a one-pixel margin absorbs rasterisation at the silhouette
        grown = np.pad(truth, 1)
        grown = grown[:-2, 1:-1] | grown[2:, 1:-1] | grown[1:-1, :-2] | grown[1:-1, 2:] | truth
        v, u = np.nonzero(mask)

        def landing_on_truth(f: np.ndarray) -> float:
            dest = np.rint(np.stack([u, v], axis=1) + f[v, u]).astype(int)
            inside = ((dest >= 0) & (dest < CROP)).all(axis=1)
            assert inside.sum() > 0.5 * len(u)
            return float(grown[dest[inside, 1], dest[inside, 0]].mean())

        assert landing_on_truth(flow) > 0.99
        # the initial pose is off the truth: staying put (zero flow) misses the silhouette
        assert landing_on_truth(np.zeros_like(flow)) < 0.97


def test_the_occluded_training_split_is_more_occluded(generator):
    """``train-occluded`` puts 1-3 occluders near the centre of every scene: over the same 16
    seeds its visible fractions are lower on average than the plain split's, never under its
    floor, and most fall below 0.7."""
    cfg = replace(occluded_train_config(), crop_size=CROP, num_shapes=3)
    occluded_gen = SampleGenerator(cfg)
    try:
        visib = np.array([occluded_gen.generate(np.random.default_rng([6, 0, i]))["visib_fract"] for i in range(16)])
    finally:
        occluded_gen.close()
    plain = np.array([generator.generate(np.random.default_rng([6, 0, i]))["visib_fract"] for i in range(16)])
    assert np.all(visib >= cfg.min_visible) and np.all(visib <= 1.0)
    assert visib.mean() < plain.mean()
    assert (visib < 0.7).mean() > 0.5


def test_the_fine_split_perturbs_like_a_second_pass():
    """``train-fine``: median initial errors about those left after one pass (~6 deg, ~13 mm in
    depth), every rotation error under its 20 deg cap, far below the plain split's."""
    gt = geo.make_pose(np.eye(3), [0.0, 0.0, 0.8])

    def errors(cfg):
        rng = np.random.default_rng(0)
        poses = [sample_initial_pose(gt, rng, cfg) for _ in range(2000)]
        rot = np.array([geo.rotation_angle_deg(p[:3, :3], gt[:3, :3]) for p in poses])
        return rot, np.array([abs(p[2, 3] - 0.8) for p in poses])

    rot, dz = errors(fine_train_config())
    assert 4.0 < np.median(rot) < 8.0 and rot.max() <= 20.0
    assert 0.009 < np.median(dz) < 0.018
    rot_plain, dz_plain = errors(SynthConfig())
    assert np.median(rot_plain) > 3 * np.median(rot) and np.median(dz_plain) > 2 * np.median(dz)


def test_flat_objects_are_one_colour(samples):
    """``flat_fraction``: the object (scene and source render alike) is painted one flat colour,
    so the render's chromaticity hardly varies (its shading divides out), unlike a textured one's."""
    flat_gen = SampleGenerator(replace(CFG, flat_fraction=1.0))
    try:
        flat = flat_gen.generate(np.random.default_rng([5, 0, 0]))
    finally:
        flat_gen.close()

    def albedo_spread(sample):  # colour spread inside the render, normalised by brightness (shading)
        rgb = sample["source"][sample["source_depth"] > 0].astype(np.float64)
        chroma = rgb / (rgb.sum(axis=1, keepdims=True) + 1e-6)
        return chroma.std(axis=0).mean()

    assert albedo_spread(flat) < 0.01 < albedo_spread(samples[0])


def test_gmflow_synth_keeps_a_training_splits_full_images_when_asked(tmp_path):
    """``--full-image`` on a training split stores the camera image and scene depth (as the
    benchmarks do), so passes can be evaluated on held-out training-split samples."""
    from model_export.synth import main  # noqa: PLC0415

    main(["--split", "train", "--seed", "7", "--num-samples", "2", "--shard-size", "2", "--workers", "1",
          "--crop-size", str(CROP), "--full-image", "--out", str(tmp_path / "full")])
    main(["--split", "train", "--seed", "7", "--num-samples", "2", "--shard-size", "2", "--workers", "1",
          "--crop-size", str(CROP), "--out", str(tmp_path / "crops")])
    full, crops = (np.load(tmp_path / name / "shard_00000.npz") for name in ("full", "crops"))
    assert full["image"].shape == (2, 480, 640, 3) and "scene_depth" in full.files
    assert "image" not in crops.files
    np.testing.assert_array_equal(full["target"], crops["target"])  # the same samples, only more kept
