"""The paired comparison of two refiners: exact McNemar p-values and discordant counts by bin."""

from __future__ import annotations

import numpy as np
import pytest

from model_export import compare


def test_mcnemar_exact_matches_hand_computed_binomial_tails() -> None:
    assert compare.mcnemar_exact(0, 6) == pytest.approx(2 / 64)
    assert compare.mcnemar_exact(8, 2) == pytest.approx(2 * (1 + 10 + 45) / 1024)
    assert compare.mcnemar_exact(2, 8) == compare.mcnemar_exact(8, 2)
    assert compare.mcnemar_exact(3, 3) == 1.0 and compare.mcnemar_exact(0, 0) == 1.0


def _errors(ok: list[bool], visib: list[float]) -> dict[str, np.ndarray]:
    """ADD (in diameters) 0.05 where ``ok``, 0.5 elsewhere, at N = 1..4; the initial pose is always wrong."""
    n = len(ok)
    add = np.full((n, 5), 0.5)
    add[:, 1:] = np.where(np.array(ok), 0.05, 0.5)[:, None]
    return {"add": add, "diameter": np.ones(n), "visib": np.array(visib)}


def test_paired_rows_count_discordant_samples_per_visibility_bin() -> None:
    visib = [0.9, 0.9, 0.9, 0.5, 0.5, 0.2, 0.2, 0.2]
    a = _errors([True, True, False, True, False, True, True, False], visib)
    b = _errors([True, False, False, False, True, False, False, False], visib)
    rows = {r["subset"]: r for r in compare.paired_rows(a, b, iterations=4)}
    assert rows["all"]["samples"] == 8 and (rows["all"]["only_a"], rows["all"]["only_b"]) == (4, 1)
    assert rows["all"]["recall_a"] == pytest.approx(62.5) and rows["all"]["recall_b"] == pytest.approx(25.0)
    assert (rows["visib>=0.7"]["only_a"], rows["visib>=0.7"]["only_b"]) == (1, 0)
    assert (rows["visib 0.4-0.7"]["only_a"], rows["visib 0.4-0.7"]["only_b"]) == (1, 1)
    assert (rows["visib<0.4"]["only_a"], rows["visib<0.4"]["only_b"]) == (2, 0)
    assert rows["all"]["p"] == pytest.approx(compare.mcnemar_exact(4, 1))
    assert all(r["recall_a"] == pytest.approx(0.0) for r in compare.paired_rows(a, b, iterations=0))  # the initial pose


def test_error_files_of_different_samples_or_too_few_iterations_are_refused() -> None:
    a = _errors([True, False], [0.9, 0.5])
    with pytest.raises(ValueError, match="not of the same samples"):
        compare.paired_rows(a, _errors([True, False], [0.9, 0.6]), iterations=4)
    with pytest.raises(ValueError, match="no N=8 column"):
        compare.paired_rows(a, a, iterations=8)


def test_cli_reads_evaluation_folders_and_prints_the_table(tmp_path, capsys) -> None:
    visib = [0.9, 0.8, 0.3]
    for name, ok in (("a", [True, True, True]), ("b", [False, True, False])):
        (tmp_path / name).mkdir()
        np.savez(tmp_path / name / "errors.npz", **_errors(ok, visib))
    compare.main([str(tmp_path / "a"), str(tmp_path / "b"), "--iterations", "2,4", "--labels", "full,B0"])
    out = capsys.readouterr().out
    assert "| full ADD-0.1d | B0 ADD-0.1d |" in out
    assert "| all | 4 | 3 | 100.0 | 33.3 | 2 | 0 | 0.500 |" in out
    np.savez(tmp_path / "bad.npz", add=np.zeros((3, 5)))
    with pytest.raises(ValueError, match="not an evaluation errors file"):
        compare.load_errors(tmp_path / "bad.npz")


def test_paired_rows_by_appearance_class_from_the_shards(tmp_path) -> None:
    visib = [0.9] * 6
    a = _errors([True, True, False, True, False, True], visib)
    b = _errors([False, True, False, True, True, True], visib)
    np.savez(tmp_path / "shard_00000.npz", appearance_class=np.array([0, 0, 1, 1], np.int8))
    np.savez(tmp_path / "shard_00001.npz", appearance_class=np.array([2, 2, 0], np.int8))
    classes = compare.shard_appearance(tmp_path, 6)  # the first 6 of 7, in shard order
    assert classes.tolist() == [0, 0, 1, 1, 2, 2]
    rows = {r["subset"]: r for r in compare.paired_rows(a, b, iterations=4, appearance=classes)}
    assert rows["appearance textured"]["samples"] == 2 and rows["appearance textured"]["only_a"] == 1
    assert rows["appearance flat"]["only_b"] == 1 and rows["appearance weak"]["only_a"] == 0
    with pytest.raises(ValueError, match="holds 7 samples"):
        compare.shard_appearance(tmp_path, 8)


def test_score_comparison_bounds_the_difference_by_a_paired_bootstrap(tmp_path, capsys) -> None:
    """A score that separates right from wrong against one that is noise: B's AUROC gain is
    positive with an interval above 0; a file against itself differs by exactly 0."""
    rng = np.random.default_rng(1)
    ok = list(rng.random(200) < 0.4)
    a, b = _errors(ok, [0.9] * 200), _errors(ok, [0.9] * 200)
    a["score"] = rng.random(200)
    b["score"] = np.where(ok, 0.7, 0.3) + 0.1 * rng.random(200)
    rows = {r["metric"]: r for r in compare.score_comparison(a, b, iterations=4, resamples=300)}
    assert rows["AUROC"]["b"] == pytest.approx(1.0) and rows["AUROC"]["low"] > 0.2
    assert rows["AUROC"]["low"] <= rows["AUROC"]["diff"] <= rows["AUROC"]["high"]
    same = compare.score_comparison(a, a, iterations=4, resamples=50)
    assert all(r["diff"] == 0.0 and r["low"] == 0.0 == r["high"] for r in same)
    with pytest.raises(ValueError, match="no per-sample score"):
        compare.score_comparison(_errors(ok, [0.9] * 200), b, iterations=4)
    for name, e in (("a", a), ("b", b)):
        (tmp_path / name).mkdir()
        np.savez(tmp_path / name / "errors.npz", **e)
    compare.main([str(tmp_path / "a"), str(tmp_path / "b"), "--score", "--labels", "noise,sharp"])
    assert "| score | noise | sharp | sharp - noise | 95 % interval (paired bootstrap) |" in capsys.readouterr().out
