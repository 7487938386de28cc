"""gmflow eval's score report: AUROC, ECE (10 equal-width bins), the reliability table and
diagram, overall, per visibility bin and per appearance class, and --never-worse."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from model_export.evaluation.calibration import expected_calibration_error, reliability_table, threshold_table
from model_export.evaluation.config import EvalConfig
from model_export.evaluation.loop import SampleErrors
from model_export.evaluation.report import evaluate, markdown, summarize
from model_export.synth import synth_v1_config, write_shard
from model_export.textures import APPEARANCE_CLASSES
from tests.support import model_dir

SAMPLES = 6


def test_ece_is_the_count_weighted_gap_per_equal_width_bin():
    scores = np.array([0.05, 0.05, 0.95, 0.95, 0.55, 1.0])
    correct = np.array([False, True, True, True, False, True])
    # bins: [0, 0.1): 2 samples, mean 0.05, half right -> |0.05 - 0.5|; [0.5, 0.6): 1, 0.55 vs 0;
    # [0.9, 1.0] (1.0 included): 3, mean 0.9667 vs 1
    expected = (2 * 0.45 + 1 * 0.55 + 3 * abs((0.95 + 0.95 + 1.0) / 3 - 1.0)) / 6
    assert expected_calibration_error(scores, correct) == pytest.approx(expected)
    rows = reliability_table(scores, correct)
    assert len(rows) == 10 and sum(r["count"] for r in rows) == 6
    assert rows[9] == {"bin": "0.9-1.0", "count": 3, "mean_score": pytest.approx(0.9667, abs=1e-4), "share_correct": 1.0}
    assert expected_calibration_error(np.array([0.3] * 10), np.arange(10) < 3) == pytest.approx(0.0)
    at_half = next(r for r in threshold_table(scores, correct) if r["threshold"] == 0.5)
    assert at_half == {"threshold": 0.5, "accepted_pct": 66.7, "precision_pct": 75.0, "recall_pct": 75.0}


def test_the_report_gives_auroc_and_ece_per_visibility_bin_and_appearance_class():
    rng = np.random.default_rng(0)
    n = 400
    score = rng.uniform(size=n)
    correct = rng.uniform(size=n) < score  # calibrated by construction
    add = np.where(correct, 0.05, 0.3)[:, None] * np.array([[2.0, 1.0]])  # init, N=1 in diameters (d = 1)
    err = SampleErrors(add=add, rot_deg=np.zeros_like(add), mssd=np.zeros((n, 2)), mspd=np.zeros((n, 2)),
                       score=score, diameter=np.ones(n), visib=rng.uniform(size=n), object_id=np.arange(n),
                       poses=np.tile(np.eye(4), (n, 1, 1)), appearance=rng.integers(0, 3, n),
                       score_kind="p_add_0.1d")
    report = summarize(err, EvalConfig(iterations=(1,), default_iterations=1))
    groups = report["score_calibration"]
    assert list(groups) == ["all", "visib>=0.7", "visib 0.4-0.7", "visib<0.4"] + [
        f"appearance {c}" for c in APPEARANCE_CLASSES]
    assert groups["all"]["count"] == n and groups["all"]["correct"] == int(correct.sum())
    assert groups["all"]["ece"] < 0.08 and groups["all"]["auroc"] > 0.7
    assert sum(groups["visib<0.4"]["reliability"][b]["count"] for b in range(10)) == groups["visib<0.4"]["count"]
    text = markdown(report)
    assert "## Score (p_add_0.1d)" in text and "| appearance flat |" in text and "Thresholds" in text


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synth-v1-tiny")
    size = json.loads((model_dir() / "manifest.json").read_text())["input_size"]
    write_shard((replace(synth_v1_config(), num_shapes=3, crop_size=size), 2024, 0, SAMPLES, str(folder), False))
    return folder


def test_eval_never_worse_returns_the_initial_pose_where_it_kept_it(tiny_set, tmp_path):
    """--never-worse: the default column is the guard's pose (the initial one where it kept it,
    else the plain refinement's), the report says how often, and the diagram is written."""
    def run(out, **fields):
        cfg = EvalConfig(data=str(tiny_set), model=str(model_dir()), iterations=(2, 4), default_iterations=2,
                         threads=1, out=str(out), **fields)
        return evaluate(cfg, progress=False), np.load(out / "errors.npz")

    plain, plain_errors = run(tmp_path / "plain")
    guarded, errors = run(tmp_path / "guarded", never_worse=True)
    kept = errors["initial_kept"]
    assert "initial_kept_pct" in guarded and "initial_kept_pct" not in plain
    assert guarded["initial_kept_pct"]["all"] == pytest.approx(100 * kept.mean(), abs=0.01)
    # add's columns are the trail: the initial pose, then after each step (N = 2 is column 2)
    np.testing.assert_allclose(errors["add"][kept, 2], errors["add"][kept, 0])
    np.testing.assert_allclose(errors["add"][~kept, 2], plain_errors["add"][~kept, 2])
    np.testing.assert_allclose(errors["add"][:, 4], plain_errors["add"][:, 4])  # the guard is on the default N only
    assert guarded["score_kind"] == "p_add_0.1d"
    assert (tmp_path / "guarded" / "reliability.png").stat().st_size > 0
    assert "initial pose kept (never worse, %) all" in (tmp_path / "guarded" / "report.md").read_text()
