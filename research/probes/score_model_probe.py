"""Probe for the calibrated score (``service.calibration``): is the additive logistic head what
bounds its AUROC, or the features it is given?

On the committed feature tables (``model_export.calibrate features``: the fit tables of the
shipped calibration and its held-out check table, both training-split renders, never a
benchmark), it fits the ``correct`` head's features in several ways on the fit tables and
reports each one's AUROC on the check table:

- the shipped head's form (``model_export.calibrate.fit_logistic``: standardised features and
  hinge terms at their quartiles, L2) at several L2 strengths;
- a ridge regression of log(ADD(-S) / d) on the same basis (the error's size, not only its
  side of 0.1 d), clipped at several errors;
- an ordinal mean of heads at 0.05, 0.1 and 0.2 d;
- gradient-boosted trees (scikit-learn's ``HistGradientBoostingClassifier``, where installed:
  it is not a dependency of the project, ``pip install scikit-learn`` into the venv first).

Then where the shipped head's mistakes are: the check table's AUROC with the rows whose error
lies near the 0.1 d boundary left out, the errors of confident mistakes, and the best single
features.

``.venv/bin/python -m research.probes.score_model_probe --tables models/gmflow-small/score-features``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model_export.calibrate import (Labels, fit_logistic, hinge_design, load_table, logistic_head, merge,
                                   with_derived_features)
from model_export.evaluation.report import auroc
from service.score_features import POSE_FEATURES

FIT_TABLES = ("fit-v2", "fit-v2-occ", "fit-decoys", "fit-noise-decoys")  # the shipped calibration's (docs/api.md)
CHECK_TABLE = "check"


def relative_error(table: dict[str, np.ndarray]) -> np.ndarray:
    """ADD(-S) of the returned pose over the diameter; decoys (no object: inf) count as 1 d."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.nan_to_num(table["add_refined"] / table["diameter"], nan=1.0, posinf=1.0)


def design_matrices(features: tuple[str, ...], x: np.ndarray, x_check: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The shipped head's basis (``model_export.calibrate.hinge_design``, fitted on ``x``) of both
    tables, a constant column appended."""
    mean, scale, knots, basis = hinge_design(x)
    check_basis = logistic_head(features, mean, scale, knots, np.zeros(basis.shape[1]), 0.0).basis(x_check)
    return np.c_[basis, np.ones(len(basis))], np.c_[check_basis, np.ones(len(check_basis))]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tables", type=Path, default=Path("models/gmflow-small/score-features"))
    args = parser.parse_args(argv)
    fit = merge([with_derived_features(load_table(str(args.tables / f"{n}.npz"))) for n in FIT_TABLES])
    check = with_derived_features(load_table(str(args.tables / f"{CHECK_TABLE}.npz")))
    names = list(fit["feature_names"])
    features = tuple(n for n in POSE_FEATURES if n in names)  # the correct head's (model_export.calibrate)
    columns = [names.index(n) for n in features]
    x, x_check = fit["features"][:, columns], check["features"][:, columns]
    y, y_check = Labels.of(fit).correct, Labels.of(check).correct
    error, error_check = relative_error(fit), relative_error(check)
    print(f"fit: {len(y)} rows ({int(y.sum())} correct), check: {len(y_check)} rows ({int(y_check.sum())} correct), "
          f"{len(features)} features\n")

    print("check AUROC by model")
    shipped = logistic_head(features, *fit_logistic(x, y, 3.0)).logistic(x_check)  # the shipped --l2 3
    for l2 in (0.3, 1.0, 3.0, 10.0, 30.0):
        p = logistic_head(features, *fit_logistic(x, y, l2)).logistic(x_check)
        print(f"  {f'additive logistic, l2 {l2}':48s}{auroc(p, y_check):.4f}")
    design, design_check = design_matrices(features, x, x_check)
    for clip in (0.3, 0.5, 1.0):
        target = np.log(np.clip(error, 0.005, clip))
        for ridge in (1.0, 10.0, 100.0):
            weights = np.linalg.solve(design.T @ design + ridge * np.eye(design.shape[1]), design.T @ target)
            print(f"  {f'log-error ridge, clip {clip} d, ridge {ridge}':48s}{auroc(-(design_check @ weights), y_check):.4f}")
    ordinal = np.mean([logistic_head(features, *fit_logistic(x, error < t, 3.0)).logistic(x_check)
                       for t in (0.05, 0.1, 0.2)], 0)
    print(f"  {'ordinal mean of 0.05 / 0.1 / 0.2 d heads':48s}{auroc(ordinal, y_check):.4f}")
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier  # noqa: PLC0415
    except ImportError:
        print("  gradient-boosted trees: scikit-learn is not installed, skipped")
    else:
        for rate, rounds, depth in ((0.05, 200, 2), (0.05, 200, 3), (0.1, 100, 3), (0.05, 300, 4), (0.05, 150, 6)):
            trees = HistGradientBoostingClassifier(learning_rate=rate, max_iter=rounds, max_depth=depth,
                                                   min_samples_leaf=20, l2_regularization=1.0, random_state=0)
            p = trees.fit(x, y).predict_proba(x_check)[:, 1]
            print(f"  {f'boosted trees, rate {rate}, {rounds} rounds, depth {depth}':48s}{auroc(p, y_check):.4f}")

    print("\nthe additive head (l2 3): where its mistakes are")
    for lo, hi in ((0.08, 0.125), (0.07, 0.14), (0.05, 0.2)):
        keep = ~((error_check >= lo) & (error_check < hi))
        print(f"  without the {int((~keep).sum())} rows at {lo}-{hi} d: AUROC {auroc(shipped[keep], y_check[keep]):.4f}")
    for label, rows in (("wrong, p > 0.6", ~y_check & (shipped > 0.6)), ("right, p < 0.2", y_check & (shipped < 0.2))):
        q = np.quantile(error_check[rows], [0.25, 0.5, 0.75]) if rows.any() else [np.nan] * 3
        print(f"  {label}: {int(rows.sum())} rows, error quartiles {q[0]:.3f} / {q[1]:.3f} / {q[2]:.3f} d")
    single = sorted(((auroc(x_check[:, j], y_check), n) for j, n in enumerate(features) if np.std(x_check[:, j]) > 0),
                    key=lambda t: -abs(t[0] - 0.5))
    print("  best single features (check AUROC): " + ", ".join(f"{n} {a:.3f}" for a, n in single[:6]))


if __name__ == "__main__":
    main()
