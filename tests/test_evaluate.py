"""The evaluate command end to end on a tiny synth-v1-like set: ADD recall as computed by hand,
BOP AR with VSD from the stored scene depth, the results CSV and the per-sample errors."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from model_export.evaluation.config import EvalConfig
from model_export.evaluation.loop import SampleErrors, with_true_depth
from model_export.evaluation.objects import ProceduralObjects, VsdScorer
from model_export.evaluation.report import WORSE_MARGIN_D, evaluate, markdown, summarize
from model_export.evaluation.shards import ShardArrays, load_benchmark, shard_symmetries
from model_export.synth import SCENE_DEPTH_KEY, decode_scene_depth, synth_v1_config, write_shard
from model_export.textures import APPEARANCE_CLASSES
from service import metrics
from service.geometry import make_pose
from tests.support import model_dir

SAMPLES = 4


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    """Crops at the tested model's input size (the shipped 128², or GMFLOW_TEST_MODEL's)."""
    folder = tmp_path_factory.mktemp("synth-v1-tiny")
    size = json.loads((model_dir() / "manifest.json").read_text())["input_size"]
    write_shard((replace(synth_v1_config(), num_shapes=3, crop_size=size), 2024, 0, SAMPLES, str(folder), True))
    return folder


def test_full_image_sets_store_the_scene_depth_in_metres(tiny_set):
    with np.load(tiny_set / "shard_00000.npz") as shard:
        depth = decode_scene_depth(shard[SCENE_DEPTH_KEY])
        pose_gt, K = shard["pose_gt"], shard["K"]
    assert depth.shape == (SAMPLES, 480, 640)
    for d, pose, k in zip(depth, pose_gt, K):
        u, v, _ = k @ (pose[:3, 3] / pose[2, 3])  # the object's centre, where it is in view
        if 0 <= u < 640 and 0 <= v < 480:
            assert 0.1 < d[int(v), int(u)] <= pose[2, 3] + 0.3  # the object or an occluder before it
        assert (d == 0).any()  # the background has no surface


def test_vsd_scorer_gives_zero_at_the_truth_and_one_for_a_disjoint_estimate(tiny_set):
    data = load_benchmark(tiny_set)
    objects = ProceduralObjects()
    scorer = VsdScorer(objects, 640, 480)
    depth = ShardArrays("the test", SCENE_DEPTH_KEY)
    depth.attach(data)
    try:
        i = int(np.argmax(data["visib_fract"]))
        gt, K, d = data["pose_gt"][i].astype(np.float64), data["K"][i].astype(np.float64), float(data["diameter"][i])
        aside = make_pose(gt[:3, :3], gt[:3, 3] + [1.5 * d, 0, 0])  # no overlap with the truth
        errors = scorer.errors(int(data["shape_seed"][i]), [gt, aside], gt, K,
                               decode_scene_depth(depth[i]), d)
    finally:
        scorer.close()
    assert errors.shape == (2, len(metrics.BOP_VSD_TAUS))
    np.testing.assert_allclose(errors[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(errors[1], 1.0, atol=1e-9)


def test_evaluate_the_initial_poses(tiny_set, tmp_path):
    cfg = EvalConfig(data=str(tiny_set), method="init", iterations=(1,), default_iterations=1, out=str(tmp_path))
    report = evaluate(cfg, progress=False)
    data = load_benchmark(tiny_set)
    add = np.array([metrics.add(p0, gt, pts) for p0, gt, pts in zip(data["pose_init"].astype(np.float64),
                                                                    data["pose_gt"].astype(np.float64),
                                                                    data["points"].astype(np.float64))])
    assert report["add_recall_pct"]["ADD-0.1d all"]["init"] == pytest.approx(
        100 * np.mean(add < 0.1 * data["diameter"]), abs=0.01)
    bop = report["bop"]["init"]
    assert set(bop) == {"AR_VSD", "AR_MSSD", "AR_MSPD", "AR"}
    assert 0.0 <= bop["AR_VSD"] <= 100.0
    assert bop["AR"] == pytest.approx(np.mean([bop["AR_VSD"], bop["AR_MSSD"], bop["AR_MSPD"]]), abs=0.01)
    errors = np.load(tmp_path / "errors.npz")
    assert errors["vsd"].shape == (SAMPLES, 2, len(metrics.BOP_VSD_TAUS))
    assert ((errors["vsd"] >= 0) & (errors["vsd"] <= 1)).all()
    with open(tmp_path / "bop_results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == SAMPLES and [int(r["obj_id"]) for r in rows] == data["shape_seed"].tolist()
    assert "AR_VSD" in (tmp_path / "report.md").read_text()


def test_evaluate_the_shipped_model_improves_vsd_on_average(tiny_set, tmp_path):
    cfg = EvalConfig(data=str(tiny_set), model=str(model_dir()), iterations=(1, 4), default_iterations=4,
                        out=str(tmp_path))
    report = evaluate(cfg, progress=False)
    errors = np.load(tmp_path / "errors.npz")
    assert errors["vsd"][:, 1].mean() < errors["vsd"][:, 0].mean()  # refined poses (N = 4) against the initial ones
    assert report["bop"]["N=4"]["AR_VSD"] >= report["bop"]["init"]["AR_VSD"]
    for column, k in (("N=1", 1), ("N=4", 4)):  # errors.npz: the initial pose, then one per iteration
        worse = errors["add"][:, k] > errors["add"][:, 0] + WORSE_MARGIN_D * errors["diameter"]
        assert report["worse_than_initial_pct"]["all"][column] == pytest.approx(100 * worse.mean(), abs=0.01)
    assert "add_metric" not in report and not any("appearance" in row for row in report["add_recall_pct"])


def test_a_set_without_scene_depth_reports_why_vsd_is_missing(tmp_path):
    folder = tmp_path / "set"
    folder.mkdir()
    write_shard((replace(synth_v1_config(), num_shapes=3), 7, 0, 2, str(folder), False))
    report = evaluate(EvalConfig(data=str(folder), method="init", iterations=(1,), default_iterations=1,
                                       out=str(tmp_path / "out")), progress=False)
    assert "AR_VSD" not in report["bop"]["init"]
    assert "no scene depth" in report["bop_note"]


def test_shard_symmetries_drop_the_identity_padding():
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z
    padded = np.tile(np.eye(4, dtype=np.float32), (8, 1, 1))
    padded[1] = flip
    syms = shard_symmetries(padded)
    assert len(syms) == 2
    np.testing.assert_allclose(syms[0], np.eye(4))
    np.testing.assert_allclose(syms[1], flip)
    assert len(shard_symmetries(np.tile(np.eye(4), (8, 1, 1)))) == 1  # no symmetry: ADD, not ADD-S


def test_with_true_depth_keeps_the_rotation_and_the_viewing_ray():
    gt = make_pose(np.eye(3), [0.05, -0.02, 0.80])
    pose = make_pose(np.diag([1.0, -1.0, -1.0]), [0.06, -0.03, 0.90])
    fixed = with_true_depth(pose, gt)
    assert fixed[2, 3] == pytest.approx(0.80)
    np.testing.assert_allclose(fixed[:2, 3] / fixed[2, 3], pose[:2, 3] / pose[2, 3])  # same image position
    np.testing.assert_allclose(fixed[:3, :3], pose[:3, :3])
    along_ray = make_pose(gt[:3, :3], gt[:3, 3] * 1.1)  # only a depth error
    np.testing.assert_allclose(with_true_depth(along_ray, gt), gt, atol=1e-12)


def test_the_error_budget_of_the_initial_poses_matches_a_direct_computation(tiny_set, tmp_path):
    cfg = EvalConfig(data=str(tiny_set), method="init", iterations=(1,), default_iterations=1, out=str(tmp_path))
    report = evaluate(cfg, progress=False)
    data = load_benchmark(tiny_set)
    p0, gt = data["pose_init"].astype(np.float64), data["pose_gt"].astype(np.float64)
    pts, d = data["points"].astype(np.float64), data["diameter"].astype(np.float64)
    dt = np.abs(p0[:, :3, 3] - gt[:, :3, 3]) / d[:, None]
    budget = report["error_budget"]
    for axis, column in zip("xyz", dt.T):
        assert budget["median_translation_error_over_diameter"]["init"][axis] == pytest.approx(np.median(column), abs=1e-4)
    add = np.array([metrics.add(p, g, x) for p, g, x in zip(p0, gt, pts)])
    add_true_z = np.array([metrics.add(with_true_depth(p, g), g, x) for p, g, x in zip(p0, gt, pts)])
    assert budget["failures"]["init"] == int((add >= 0.1 * d).sum())
    assert budget["failures_with_depth_error_over_0.1d"]["init"] == int(((add >= 0.1 * d) & (dt[:, 2] >= 0.1)).sum())
    assert budget["add_recall_with_true_depth_pct"]["ADD-0.1d all"]["init"] == pytest.approx(
        100 * np.mean(add_true_z < 0.1 * d), abs=0.01)
    errors = np.load(tmp_path / "errors.npz")
    np.testing.assert_allclose(errors["translation_err"][:, 0], p0[:, :3, 3] - gt[:, :3, 3], atol=1e-9)
    assert "true depth" in (tmp_path / "report.md").read_text()


def _evaluate_n2(tiny_set, out, **fields) -> dict:
    """The shipped model on the tiny set at N = 2, report in ``out``; ``fields`` set EvalConfig."""
    return evaluate(EvalConfig(data=str(tiny_set), model=str(model_dir()), iterations=(2,), default_iterations=2,
                                     out=str(out), **fields), progress=False)


def test_evaluate_with_passes_reports_one_column_per_pass(tiny_set, tmp_path):
    """--passes 2: the columns are the passes; pass 1 is exactly the single-pass N = 2 result,
    pass 2 renders again at it (the service's another_pass) and moves the poses further."""
    single = _evaluate_n2(tiny_set, tmp_path / "one")
    report = _evaluate_n2(tiny_set, tmp_path / "two", passes=2)
    assert list(report["add_recall_pct"]["ADD-0.1d all"]) == ["init", "pass=1", "pass=2", "count"]
    assert set(report["bop"]) == {"init", "pass=2"}
    one, two = np.load(tmp_path / "one" / "errors.npz"), np.load(tmp_path / "two" / "errors.npz")
    assert two["add"].shape == (SAMPLES, 3)
    np.testing.assert_allclose(two["add"][:, 1], one["add"][:, 2], atol=1e-9)
    assert not np.allclose(two["add"][:, 2], two["add"][:, 1])
    assert report["add_recall_pct"]["ADD-0.1d all"]["pass=1"] == single["add_recall_pct"]["ADD-0.1d all"]["N=2"]
    ran = two["passes_run"]  # the pass policy stops a sample whose first pass scored 0.9 or more
    assert set(ran) <= {1, 2} and report["mean_passes_run"]["all"] == pytest.approx(ran.mean(), abs=1e-3)
    np.testing.assert_array_equal(two["add"][ran == 1, 2], two["add"][ran == 1, 1])
    assert "passes_run" not in one.files


def test_evaluate_with_polish_adds_one_column_after_the_passes(tiny_set, tmp_path):
    """--polish 1 after one pass: columns init, pass=1, polish=1; pass 1 is the single-pass
    result and the headline (BOP, default column) is the polished one."""
    _evaluate_n2(tiny_set, tmp_path / "one")
    report = _evaluate_n2(tiny_set, tmp_path / "pol", polish=1)
    assert list(report["add_recall_pct"]["ADD-0.1d all"]) == ["init", "pass=1", "polish=1", "count"]
    assert set(report["bop"]) == {"init", "polish=1"}
    one, pol = np.load(tmp_path / "one" / "errors.npz"), np.load(tmp_path / "pol" / "errors.npz")
    np.testing.assert_allclose(pol["add"][:, 1], one["add"][:, 2], atol=1e-9)
    assert "1 polish iterations" in report["seconds_note"]


def test_passes_need_the_onnx_gmflow_refiner(tiny_set, tmp_path):
    with pytest.raises(ValueError, match="--passes"):
        evaluate(EvalConfig(data=str(tiny_set), method="init", iterations=(1,), default_iterations=1, passes=2,
                                  out=str(tmp_path)), progress=False)
    with pytest.raises(ValueError, match="--polish"):
        evaluate(EvalConfig(data=str(tiny_set), method="classical", iterations=(1,), default_iterations=1,
                                  polish=1, out=str(tmp_path)), progress=False)


def _errors(add_over_d: list[list[float]], visib: list[float], **fields) -> SampleErrors:
    """Per-sample errors of one refiner with ADD given in diameters (d = 0.1 m), columns init, N=1, N=2."""
    add = 0.1 * np.array(add_over_d)
    n = len(add)
    return SampleErrors(add=add, rot_deg=np.zeros_like(add), mssd=np.zeros((n, 2)), mspd=np.zeros((n, 2)),
                        score=np.zeros(n), diameter=np.full(n, 0.1), visib=np.array(visib),
                        object_id=np.arange(n), poses=np.tile(np.eye(4), (n, 1, 1)), **fields)


def test_the_summary_counts_the_refinements_that_end_worse_than_they_started():
    """Worse = ADD(-S) above the initial pose's by more than 0.01 d, per visibility bin and column."""
    cfg = EvalConfig(method="init", iterations=(1, 2), default_iterations=2)
    err = _errors([[0.20, 0.25, 0.05],   # worse after one step, better after two
                   [0.20, 0.205, 0.208],  # within 0.01 d of the start: not worse
                   [0.05, 0.30, 0.40],   # worse at both
                   [0.30, 0.10, 0.50]], visib=[0.9, 0.9, 0.5, 0.1])
    worse = summarize(err, cfg)["worse_than_initial_pct"]
    assert worse["all"] == {"N=1": 50.0, "N=2": 50.0, "count": 4}
    assert worse["visib>=0.7"] == {"N=1": 50.0, "N=2": 0.0, "count": 2}
    assert worse["visib 0.4-0.7"] == {"N=1": 100.0, "N=2": 100.0, "count": 1}
    assert worse["visib<0.4"] == {"N=1": 0.0, "N=2": 100.0, "count": 1}
    assert "| worse than initial (ADD > +0.01 d, %) all |  | 50.0 | 50.0 | 4 |" in markdown(summarize(err, cfg))


def test_appearance_classes_get_their_own_recall_rows_with_counts():
    cfg = EvalConfig(method="init", iterations=(1, 2), default_iterations=2)
    textured, flat = APPEARANCE_CLASSES.index("textured"), APPEARANCE_CLASSES.index("flat")
    err = _errors([[0.2, 0.05, 0.05], [0.2, 0.05, 0.30], [0.2, 0.30, 0.30]], visib=[0.9, 0.9, 0.9],
                  appearance=np.array([textured, textured, flat]))
    report = summarize(err, cfg)
    table = report["add_recall_pct"]
    assert table["ADD-0.1d appearance textured"] == {"init": 0.0, "N=1": 100.0, "N=2": 50.0, "count": 2}
    assert table["ADD-0.1d appearance flat"] == {"init": 0.0, "N=1": 0.0, "N=2": 0.0, "count": 1}
    assert table["ADD-0.1d appearance weak"]["count"] == 0
    assert report["worse_than_initial_pct"]["appearance flat"] == {"N=1": 100.0, "N=2": 100.0, "count": 1}
    # marginal: the visibility rows still cover every sample
    assert table["ADD-0.1d all"]["count"] == table["ADD-0.1d visib>=0.7"]["count"] == 3
    assert "| ADD-0.1d appearance textured | 0.0 | 100.0 | 50.0 | 2 |" in markdown(report)


def test_samples_a_set_flags_symmetric_are_scored_with_adds(tiny_set, tmp_path):
    """A set with per-sample ``symmetric`` and ``appearance_class`` keys: the flagged samples get
    ADD-S, the others ADD, and the report says ADD(-S); its appearance rows count the samples."""
    folder = tmp_path / "flagged"
    folder.mkdir()
    flagged = np.array([True, False, True, False])
    appearance = np.array([0, 2, 2, 1], dtype=np.int8)
    with np.load(tiny_set / "shard_00000.npz") as shard:
        np.savez(folder / "shard_00000.npz", **dict(shard), symmetric=flagged, appearance_class=appearance)
    report = evaluate(EvalConfig(data=str(folder), method="init", iterations=(1,), default_iterations=1,
                                 out=str(tmp_path / "out")), progress=False)
    data = load_benchmark(folder)
    p0, gt, pts = (data[k].astype(np.float64) for k in ("pose_init", "pose_gt", "points"))
    expected = [metrics.adds(*a) if s else metrics.add(*a) for s, a in zip(flagged, zip(p0, gt, pts))]
    np.testing.assert_allclose(np.load(tmp_path / "out" / "errors.npz")["add"][:, 0], expected)
    assert metrics.adds(p0[0], gt[0], pts[0]) < metrics.add(p0[0], gt[0], pts[0])  # ADD-S did change something
    assert report["add_metric"] == "ADD(-S)" and report["symmetric_samples"] == 2
    assert [report["add_recall_pct"][f"ADD-0.1d appearance {c}"]["count"] for c in APPEARANCE_CLASSES] == [1, 1, 2]
    text = (tmp_path / "out" / "report.md").read_text()
    assert "| ADD(-S)-0.1d all |" in text and "| ADD(-S)-0.1d appearance flat |" in text
