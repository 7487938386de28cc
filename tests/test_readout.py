"""The flow-PnP pose readouts (service.readout) and how the pipeline and the model use them."""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest

from model_export.evaluation.config import EvalConfig
from model_export.evaluation.loop import run as run_evaluation
from model_export.evaluation.objects import ProceduralObjects
from model_export.evaluation.refiners import OnnxGMFlow, make_refiner
from model_export.evaluation.shards import load_benchmark
from model_export.synth import synth_v1_config, write_shard
from service import geometry as geo
from service import readout as readouts
from service.errors import ModelError
from service.model import OnnxRefinerModel
from service.pipeline import confirmed_score
from service.readout import (FLOW_PNP_FIRST_STEP, cell_render_target_ncc, cells_to_fit, confirmed_cells,
                             flow_pnp_pose)
from tests.support import REPO_ROOT, model_dir

SIZE = 128
K_CROP = np.array([[280.0, 0.0, 63.5], [0.0, 280.0, 63.5], [0.0, 0.0, 1.0]])


def bumpy_render(pose0: np.ndarray) -> geo.CoarseFlowProjector:
    """A render at ``pose0`` of a non-planar surface (a dome over a disc of 40 px radius)."""
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    r2 = ((u - 63.5) ** 2 + (v - 63.5) ** 2) / 40.0 ** 2
    depth = np.where(r2 < 1.0, pose0[2, 3] - 0.05 * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)), 0.0)
    return geo.CoarseFlowProjector(geo.backproject_depth(depth, K_CROP, pose0), depth > 0, K_CROP)


@pytest.fixture
def poses() -> tuple[np.ndarray, np.ndarray]:
    pose0 = geo.make_pose(geo.euler_to_matrix(np.radians([10.0, -20.0, 5.0])), [0.01, -0.02, 0.6])
    true = geo.make_pose(geo.euler_to_matrix(np.radians([13.0, -17.0, 4.0])), [0.02, -0.015, 0.64])
    return pose0, true


def test_the_fit_recovers_the_pose_that_induced_the_flow(poses):
    pose0, true = poses
    projector = bumpy_render(pose0)
    flow = projector.coarse_flow(true).transpose(2, 0, 1)  # (2, 16, 16) coarse pixels
    fitted, share = flow_pnp_pose(projector, flow, K_CROP, pose0, SIZE)
    assert share > 0.95
    # the cell means make the fit approximate (mean of projections, not projection of the mean)
    assert np.abs(fitted[:3, 3] - true[:3, 3]).max() < 2e-3
    assert geo.rotation_angle_deg(fitted[:3, :3], true[:3, :3]) < 0.5
    # while the starting pose was 4 cm and ~4 degrees off
    assert np.abs(pose0[:3, 3] - true[:3, 3]).max() > 0.03


def test_the_fit_ignores_cells_whose_flow_is_wrong(poses):
    """RANSAC: a quarter of the cells (the GMC's guesses for occluded parts, say) moved far away."""
    pose0, true = poses
    projector = bumpy_render(pose0)
    flow = projector.coarse_flow(true).transpose(2, 0, 1).copy()
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(projector.coarse_mask)
    wrong = rng.choice(len(rows), size=len(rows) // 4, replace=False)
    flow[:, rows[wrong], cols[wrong]] += rng.uniform(3.0, 6.0, size=(2, len(wrong)))  # 24-48 crop px
    fitted, share = flow_pnp_pose(projector, flow, K_CROP, pose0, SIZE)
    assert 0.6 < share < 0.8
    assert np.abs(fitted[:3, 3] - true[:3, 3]).max() < 3e-3
    # OpenCV's RANSAC seeds its own generator per call: the same request gives the same pose
    cv2.setRNGSeed(12345)
    again, _ = flow_pnp_pose(projector, flow, K_CROP, pose0, SIZE)
    np.testing.assert_array_equal(again, fitted)


def test_too_few_cells_give_back_the_heads_pose(poses):
    pose0, true = poses
    depth = np.zeros((SIZE, SIZE))
    depth[64:72, 64:80] = 0.6  # two coarse cells
    projector = geo.CoarseFlowProjector(geo.backproject_depth(depth, K_CROP, pose0), depth > 0, K_CROP)
    fitted, share = flow_pnp_pose(projector, projector.coarse_flow(true).transpose(2, 0, 1), K_CROP, pose0, SIZE)
    assert share == 0.0
    np.testing.assert_array_equal(fitted, pose0)


def noise_texture(seed: int) -> np.ndarray:
    """(SIZE, SIZE, 3) uint8 colour noise, blurred a little so that bilinear sampling is smooth."""
    noise = np.random.default_rng(seed).uniform(0, 255, size=(SIZE, SIZE, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (3, 3), 0.8), 0, 255).astype(np.uint8)


SHIFT_CELLS = 1  # the target is the render moved one coarse cell (8 px) right and down


def shifted_scene(poses):
    """The dome's render, its noise texture, and a target crop that is that texture moved by
    SHIFT_CELLS; the flow that says so."""
    projector = bumpy_render(poses[0])
    render = noise_texture(1)
    target = np.roll(render, (8 * SHIFT_CELLS, 8 * SHIFT_CELLS), axis=(0, 1))
    flow = np.full((2, SIZE // 8, SIZE // 8), float(SHIFT_CELLS), dtype=np.float32)
    return projector, render, target, flow


def test_cells_correlate_where_the_flow_lands_on_their_own_texture(poses):
    projector, render, target, flow = shifted_scene(poses)
    ncc = cell_render_target_ncc(projector, flow, render, target)
    well_covered = projector.count[projector.count > 0] >= 8
    assert ncc[well_covered].min() > 0.99
    # a flow one cell off lands on unrelated noise
    assert np.median(cell_render_target_ncc(projector, flow + 1.0, render, target)) < 0.2


def test_an_occluder_fails_the_cells_it_covers(poses):
    projector, render, target, flow = shifted_scene(poses)
    occluded = target.copy()
    occluded[:, 72:] = noise_texture(2)[:, 72:]  # covers what the render's columns >= 64 move to
    seen = confirmed_cells(projector, flow, render, occluded)
    cell_cols = (np.nonzero(projector.count)[0] % (SIZE // 8)) * 8  # each cell's first render column
    well_covered = projector.count[projector.count > 0] >= 8
    assert seen[(cell_cols < 64) & well_covered].all()
    assert not seen[cell_cols >= 64].any()


def test_a_textureless_render_confirms_nothing_so_every_cell_is_fitted(poses):
    projector, _, target, flow = shifted_scene(poses)
    flat = np.full((SIZE, SIZE, 3), 128, dtype=np.uint8)
    assert (cell_render_target_ncc(projector, flow, flat, target) < 0.5).all()
    assert not confirmed_cells(projector, flow, flat, target).any()
    assert cells_to_fit(confirmed_cells(projector, flow, flat, target)) is None


def test_the_score_counts_the_confirmed_cells(poses):
    """score = exp(-c / 2 px) x confirmed share, c over the confirmed cells only."""
    pose0, true = poses
    projector = bumpy_render(pose0)
    pose_flow = projector.coarse_flow(true)  # (16, 16, 2)
    flow = pose_flow.transpose(2, 0, 1).copy()
    every = np.ones(int(projector.coarse_mask.sum()), dtype=bool)
    assert confirmed_score(flow, pose_flow, projector, every) == pytest.approx((1.0, 0.0), abs=1e-6)
    # an occluder on half of the cells: their flow is off, but only the confirmed half counts
    rows, cols = np.nonzero(projector.coarse_mask)
    half = cols >= np.median(cols)
    flow[:, rows[half], cols[half]] += 2.0
    score, consistency = confirmed_score(flow, pose_flow, projector, ~half)
    assert consistency == pytest.approx(0.0, abs=1e-6)
    assert score == pytest.approx((~half).mean())
    # too few confirmed cells: the consistency is over every cell, and the score is low
    few = np.zeros_like(every)
    few[:3] = True
    score, consistency = confirmed_score(flow, pose_flow, projector, few)
    assert consistency == pytest.approx(half.mean() * 2.0 * np.sqrt(2) * 8, rel=1e-4)
    assert score < 0.01


def test_the_fit_to_confirmed_cells_ignores_a_consistent_majority(poses):
    """The GMC's guesses for hidden parts agree with *a* rigid motion, just not the true one:
    with 60 % of the cells moving as ``wrong``, RANSAC on every cell follows them; restricted to
    the confirmed cells the fit finds the true pose."""
    pose0, true = poses
    wrong = true.copy()
    wrong[2, 3] += 0.04
    projector = bumpy_render(pose0)
    rows, cols = np.nonzero(projector.coarse_mask)
    flow = projector.coarse_flow(true).transpose(2, 0, 1).copy()
    hidden = cols >= np.quantile(cols, 0.4)
    flow[:, rows[hidden], cols[hidden]] = projector.coarse_flow(wrong).transpose(2, 0, 1)[:, rows[hidden], cols[hidden]]
    every, _ = flow_pnp_pose(projector, flow, K_CROP, pose0, SIZE)
    confirmed, share = flow_pnp_pose(projector, flow, K_CROP, pose0, SIZE, cells=~hidden)
    assert abs(every[2, 3] - wrong[2, 3]) < abs(every[2, 3] - true[2, 3])
    assert np.abs(confirmed[:3, 3] - true[:3, 3]).max() < 3e-3
    assert share > 0.95


def test_a_manifest_naming_an_unknown_readout_is_refused(tmp_path):
    folder = tmp_path / "model"
    shutil.copytree(model_dir(), folder, ignore=shutil.ignore_patterns("eval-*", "*.pt", "*.png", "*.csv"))
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["pose_readout"] = "ouija"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="pose readout 'ouija'"):
        OnnxRefinerModel(folder)


def test_the_shipped_model_names_its_readout():
    """The aligned fit followed by the contour alignment, where it was measured better: synth-v2
    28.4 -> 32.1 %, synth-v1 60.8 -> 63.7 % against the aligned fit alone at N = 4, paired
    (docs/results/contour/paired-2026-12-24.md); its score calibration is fitted for it."""
    spec = OnnxRefinerModel(REPO_ROOT / "models" / "gmflow-small").spec
    assert spec.pose_readout == "flow_pnp_visible_aligned_contour"
    manifest = json.loads((REPO_ROOT / "models" / "gmflow-small" / "manifest.json").read_text())
    assert manifest["score_calibration"]["pose_readout"] == spec.pose_readout


def test_evaluate_refuses_a_readout_where_there_is_no_loop():
    for method in ("init", "classical"):
        with pytest.raises(ValueError, match="--pose-readout"):
            make_refiner(EvalConfig(method=method, pose_readout="flow_pnp"))


def test_the_readout_changes_what_is_reported_not_the_loop(tmp_path):
    """Through the evaluation on a tiny synth set: step 1 reports the head's pose under every
    readout (the loop is driven by the head); later steps differ, and each result is scored
    for the pose it reports."""
    size = json.loads((model_dir() / "manifest.json").read_text())["input_size"]
    write_shard((replace(synth_v1_config(), num_shapes=2, crop_size=size), 99, 0, 4, str(tmp_path), False))
    data = load_benchmark(tmp_path)
    batch = {k: v for k, v in data.items() if k != "_shards"}
    traces = {}
    align_ms = {}
    for readout in ("head", "flow_pnp", "flow_pnp_visible", "flow_pnp_visible_aligned"):
        refiner = OnnxGMFlow(str(model_dir()), threads=1, pose_readout=readout)
        results, times, _ = refiner.pipeline.iterate(refiner.prepared(batch), 3, return_trace=True)
        traces[readout], align_ms[readout] = results, times.ms["align"]
    assert align_ms["flow_pnp_visible"] == 0.0 < align_ms["flow_pnp_visible_aligned"]
    for readout in ("flow_pnp", "flow_pnp_visible", "flow_pnp_visible_aligned"):
        for head, fit in zip(traces["head"], traces[readout]):
            for k in range(FLOW_PNP_FIRST_STEP - 1):
                np.testing.assert_array_equal(head.trace[k], fit.trace[k])
            assert 0.0 <= fit.score <= 1.0
            np.testing.assert_array_equal(fit.pose, fit.trace[-1])
        assert any(not np.allclose(h.pose, f.pose) for h, f in zip(traces["head"], traces[readout]))


def test_the_score_drops_where_the_image_does_not_show_the_object(tmp_path):
    """The same renders refined against their crops and against noise: where nothing in the
    image confirms the object, the score falls to ~0 whatever the flow agrees with (the
    calibrated score: below 0.1, the chance of a correct pose that the image shows nothing of)."""
    size = json.loads((model_dir() / "manifest.json").read_text())["input_size"]
    write_shard((replace(synth_v1_config(), num_shapes=2, crop_size=size), 98, 0, 4, str(tmp_path), False))
    batch = {k: v for k, v in load_benchmark(tmp_path).items() if k != "_shards"}
    refiner = OnnxGMFlow(str(model_dir()), threads=1, objects=ProceduralObjects())  # (the contour readout's meshes)
    seen, _, _ = refiner.pipeline.iterate(refiner.prepared(batch), 4)
    noise = np.random.default_rng(0).integers(0, 256, size=batch["target"].shape, dtype=np.uint8)
    unseen, _, _ = refiner.pipeline.iterate(refiner.prepared(batch | {"target": noise}), 4)
    assert max(u.score for u in unseen) < 0.1
    # a refinement that failed on its crop may score at the calibration's floor too: a tie
    assert all(r.score >= u.score for r, u in zip(seen, unseen))
    assert np.mean([r.score for r in seen]) > np.mean([u.score for u in unseen]) + 0.2


def test_a_new_readout_is_one_registered_class(tmp_path, monkeypatch):
    """The pipeline knows readouts only through their interface: a class registered under a
    name is accepted as a pose readout and reports what it reads; the loop itself is unchanged
    (the head's pose still drives it: the scores equal the head readout's where the reported
    pose is the head's)."""
    monkeypatch.setattr(readouts, "_REGISTERED", dict(readouts._REGISTERED))  # register for this test only

    @readouts.register
    class InitialPoseReadout(readouts.Readout):
        name = "initial_pose"

        def read(self, p, flow_inter, head_pose, step, last):
            return readouts.Reading(p.target.initial_pose.copy())

    size = json.loads((model_dir() / "manifest.json").read_text())["input_size"]
    write_shard((replace(synth_v1_config(), num_shapes=2, crop_size=size), 97, 0, 2, str(tmp_path), False))
    batch = {k: v for k, v in load_benchmark(tmp_path).items() if k != "_shards"}
    refiner = OnnxGMFlow(str(model_dir()), threads=1, pose_readout="initial_pose")
    assert refiner.pipeline.pose_readout == "initial_pose"
    results, _, _ = refiner.pipeline.iterate(refiner.prepared(batch), 2, return_trace=True)
    for r, pose0 in zip(results, batch["pose_init"]):
        np.testing.assert_array_equal(r.pose, pose0)
        assert len(r.trace) == 2 and all(np.array_equal(t, pose0) for t in r.trace)
    with pytest.raises(ValueError, match="initial_pose"):  # the registry is the test's own
        readouts.check_readout("no_such_readout")


def test_the_evaluation_time_leaves_out_the_contour_templates_builds(tmp_path, monkeypatch):
    """Templates are built once per shape (the service at warm-up), so the report's time per
    refinement must not carry them: each build made 3 s slower here would add 1.5 s to each of
    the 4 samples' time if it were counted."""
    import model_export.evaluation.templates as benchmark_templates  # noqa: PLC0415

    size = json.loads((model_dir() / "manifest.json").read_text())["input_size"]
    (tmp_path / "set").mkdir()
    write_shard((replace(synth_v1_config(), num_shapes=2, crop_size=size), 96, 0, 4, str(tmp_path / "set"), False))
    real = benchmark_templates.mesh_templates

    def slow(*args, **kwargs):
        time.sleep(3.0)
        return real(*args, **kwargs)

    monkeypatch.setattr(benchmark_templates, "mesh_templates", slow)
    cfg = EvalConfig(data=str(tmp_path / "set"), model=str(model_dir()), iterations=(4,), threads=1, batch_size=4,
                     pose_readout="flow_pnp_visible_aligned_contour")
    err = run_evaluation(cfg, progress=False)
    assert len(set(load_benchmark(tmp_path / "set")["shape_seed"].tolist())) == 2  # two builds: 6 s of sleep
    assert err.seconds < 0.75, err.seconds
