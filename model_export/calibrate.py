"""``python -m model_export.calibrate``: fit a model folder's calibrated score (``score_calibration.json``).

    python -m model_export.calibrate features --model models/gmflow-small --data data/calib-v2,data/calib-v2-occ \\
        --out data/calib-features/fit.npz
    python -m model_export.calibrate fit --model models/gmflow-small --features data/calib-features/fit.npz \\
        --check data/calib-features/check.npz

``features`` runs the service's loop (``service.pipeline.RefinementLoop``) on training-split shards
at the model's default N and records, per sample, the score stage's features
(``service.score_features``), the ADD(-S) of the start and of the returned pose, the diameter,
the visible fraction, the appearance class and the symmetry flag.  ``fit`` fits the three heads
of ``service.calibration`` on one such table (never a benchmark's):

- ``correct``: P(returned pose within 0.1 d), the score;
- ``initial_correct``: P(start pose within 0.1 d), the score when the start pose is returned;
- ``worse``: P(returned pose's ADD(-S) above the start's by more than 0.01 d), the never-worse
  judgment: above ``never_worse_threshold`` the start pose is judged better.

Each head is an L2-regularised logistic regression on the standardised features and hinge
terms at their quartiles (a piecewise-linear response per feature), then an isotonic map
fitted on its out-of-fold predictions (5 folds), so that the probability is calibrated on
samples the logistic part was not fitted on.  The never-worse threshold is the one that keeps
the start pose least often among those that bring the out-of-fold share of worse results below
``--worse-target`` in every visibility bin without lowering the overall ADD-0.1d recall (by more
than ``--max-recall-loss`` points); where none does, the one with the fewest worse results at
no such recall loss.  The fit records the whole trade-off (``record.fitted_on.never_worse``).

``fit`` writes ``<model>/score_calibration.json``, adds it to the manifest (``score_calibration``
and its sha256) and, with ``--check``, reports AUROC and ECE on a held-out table.  Tables of
another readout than the manifest's (``features --pose-readout``) give
``score_calibration-<readout>.json`` instead, listed in ``score_calibrations``: the server serves
it when told ``--pose-readout`` that readout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import isotonic_regression, minimize
from tqdm import tqdm

from model_export.evaluation.calibration import (calibration_markdown, calibration_summary,
                                                 expected_calibration_error, plot_reliability)
from model_export.evaluation.report import VISIBILITY_BINS, WORSE_MARGIN_D, auroc, visibility_masks
from model_export.evaluation.objects import synthetic_objects
from model_export.textures import APPEARANCE_CLASSES
from model_export.evaluation.shards import load_benchmark
from model_export.evaluation.templates import BenchmarkTemplates
from service import metrics
from service.calibration import (CALIBRATED_KIND, CALIBRATION_FILE, CONSISTENCY_KIND, HEADS, Assessment,
                                 CalibratedScorer, LogisticHead, ScoreCalibration, Scorer, basis_columns,
                                 hinge_basis)
from service.model import OnnxRefinerModel
from service.pipeline import RefinementLoop, RefineTarget, prepare_rendered
from service.score_features import FEATURE_NAMES, POSE_FEATURES, ScoreInputs, score_features

FOLDS = 5
KNOT_QUANTILES = (0.25, 0.5, 0.75)
DEFAULT_L2 = 1.0  # on the weights, the log loss summed over samples
ISOTONIC_POINTS = 64  # knots kept of the isotonic map (evenly by rank)
NOISE = -1  # a decoy's target crop: uniform noise instead of a sample's
# the score uses the returned pose's evidence only (service.score_features.START_FEATURES says why);
# the start pose's own head and the worse head compare the two, so they see everything
HEAD_FEATURES = {"correct": POSE_FEATURES, "initial_correct": FEATURE_NAMES, "worse": FEATURE_NAMES}


class RecordingScorer(Scorer):
    """The former score, and every assessment's score features kept (in call order)."""

    kind = CONSISTENCY_KIND

    def __init__(self) -> None:
        self.features: list[np.ndarray] = []

    def assess(self, inputs: ScoreInputs) -> Assessment:
        self.features.append(score_features(inputs))
        return Assessment(inputs.consistency_score, False, inputs.initial_consistency_score, self.features[-1])


# ----------------------------------------------------------------------------- features


def extract(model_dir: str, data_dirs: list[str], iterations: int = 0, threads: int = 1, batch_size: int = 8,
            limit: int = 0, decoys: int = 0, samples: bool = True, noise_decoys: bool = False,
            progress: bool = True, pose_readout: str = "", templates_dir: str = "") -> dict[str, np.ndarray]:
    """The feature table of ``data_dirs`` (shard folders, concatenated): one row per sample, and
    per folder ``decoys`` rows whose target crop is another sample's, or with ``noise_decoys``
    uniform noise (the object is not where the pose puts it: a detector's false positive, an
    object gone, a covered lens), which are wrong whatever the refinement returns (``decoy``
    set; the ADD(-S) columns are infinite there); without ``samples``, the decoys only.
    ``pose_readout`` (default: the manifest's) is the readout the table is for; one that aligns
    the contour gets each shape's templates built as the evaluation builds them, kept in
    ``templates_dir`` where given so that later tables of the same shapes (the decoys) reuse them."""
    model = OnnxRefinerModel(model_dir, intra_op_threads=threads)
    iterations = iterations or model.spec.default_iterations
    scorer = RecordingScorer()
    loop = RefinementLoop(model, pose_readout or None, scorer=scorer)
    templates = None
    rows: dict[str, list] = {k: [] for k in ("add_initial", "add_refined", "diameter", "visib", "appearance",
                                             "symmetric", "source", "index", "decoy")}
    for source, folder in enumerate(data_dirs):
        data = load_benchmark(folder, limit)
        n = len(data["diameter"])
        symmetric = data["symmetric"].astype(bool) if "symmetric" in data else np.zeros(n, bool)
        appearance = data["appearance_class"].astype(int) if "appearance_class" in data else np.full(n, -1)
        # (sample, the sample whose target crop it sees): itself, then the decoys, half the set away
        pairs = [(i, i) for i in range(n) if samples] + [(i, NOISE if noise_decoys else (i + n // 2) % n)
                                                         for i in range(min(decoys, n))]
        noise = np.random.default_rng(source)
        if loop.readout.needs_contour_templates:
            if templates is not None:
                templates.close()
            templates = BenchmarkTemplates(synthetic_objects(data), templates_dir)
        contour = (lambda i: templates.get(int(data["shape_seed"][i]))) if templates is not None else (lambda i: None)
        for start in tqdm(range(0, len(pairs), batch_size), desc=f"features {Path(folder).name}", disable=not progress):
            batch = pairs[start:start + batch_size]
            prepared = [prepare_rendered(RefineTarget(str(int(data["shape_seed"][i])),
                                                      data["pose_init"][i].astype(np.float64),
                                                      symmetric=bool(symmetric[i])),
                                         data["K_crop"][i].astype(np.float64),
                                         noise.integers(0, 256, data["target"].shape[1:], dtype=np.uint8)
                                         if seen == NOISE else data["target"][seen], data["source"][i],
                                         data["source_depth"][i], contour_templates=contour(i)) for i, seen in batch]
            results, _, _ = loop.iterate(prepared, iterations)
            for (i, seen), r in zip(batch, results):
                gt, pts = data["pose_gt"][i].astype(np.float64), data["points"][i].astype(np.float64)
                decoy = seen != i
                rows["add_initial"].append(np.inf if decoy else metrics.add_or_adds(
                    data["pose_init"][i].astype(np.float64), gt, pts, bool(symmetric[i])))
                rows["add_refined"].append(np.inf if decoy else metrics.add_or_adds(r.pose, gt, pts, bool(symmetric[i])))
                rows["diameter"].append(float(data["diameter"][i]))
                rows["visib"].append(float(data["visib_fract"][i]))
                rows["appearance"].append(int(appearance[i]))
                rows["symmetric"].append(bool(symmetric[i]))
                rows["source"].append(source)
                rows["index"].append(i)
                rows["decoy"].append(decoy)
    if templates is not None:
        templates.close()
    table = {k: np.asarray(v) for k, v in rows.items()}
    table["features"] = np.stack(scorer.features)
    table["feature_names"] = np.array(FEATURE_NAMES)
    table["sources"] = np.array([str(d) for d in data_dirs])
    table["seeds"] = np.array([split_seed(d) for d in data_dirs])
    table["pose_readout"] = np.array(loop.pose_readout)
    table["iterations"] = np.array(iterations)
    return table


def split_seed(folder: str) -> int:
    """The seed a shard folder was rendered from (its config.json; -1 where it records none)."""
    config = Path(folder) / "config.json"
    return int(json.loads(config.read_text()).get("seed", -1)) if config.is_file() else -1


@dataclass(frozen=True)
class Labels:
    """The three events the heads predict, per row of a feature table."""

    correct: np.ndarray
    initial_correct: np.ndarray
    worse: np.ndarray

    @classmethod
    def of(cls, table: dict[str, np.ndarray]) -> "Labels":
        d = table["diameter"]
        with np.errstate(invalid="ignore"):  # decoys: inf > inf is False, as it should be
            worse = table["add_refined"] > table["add_initial"] + WORSE_MARGIN_D * d
        return cls(table["add_refined"] < 0.1 * d, table["add_initial"] < 0.1 * d, worse)

    def head(self, name: str) -> np.ndarray:
        return getattr(self, name)


# ----------------------------------------------------------------------------- fitting


def hinge_design(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, list, np.ndarray]:
    """(mean, scale, knots, basis) of ``x`` (rows, features): the features standardised and their
    hinge terms at the quartiles, built with the serving side's basis so that fit and serve agree."""
    mean = x.mean(axis=0)
    scale = np.maximum(x.std(axis=0), 1e-6)
    z = (x - mean) / scale
    knots = [sorted({round(float(q), 4) for q in np.quantile(z[:, j], KNOT_QUANTILES)}) for j in range(x.shape[1])]
    return mean, scale, knots, hinge_basis(z, basis_columns(knots))


def fit_logistic(x: np.ndarray, y: np.ndarray,
                 l2: float = DEFAULT_L2) -> tuple[np.ndarray, np.ndarray, list, np.ndarray, float]:
    """(mean, scale, knots, weights, bias) of an L2-regularised logistic regression on the
    standardised features and their hinge terms."""
    mean, scale, knots, basis = hinge_design(x)
    target = y.astype(np.float64)

    def loss(params: np.ndarray) -> tuple[float, np.ndarray]:
        w, b = params[:-1], params[-1]
        logit = basis @ w + b
        p = 1.0 / (1.0 + np.exp(-np.clip(logit, -40, 40)))
        nll = float(np.sum(np.logaddexp(0.0, logit) - target * logit)) + 0.5 * l2 * float(w @ w)
        residual = p - target
        return nll, np.concatenate([basis.T @ residual + l2 * w, [residual.sum()]])

    start = np.zeros(basis.shape[1] + 1)
    result = minimize(loss, start, jac=True, method="L-BFGS-B", options={"maxiter": 2000})
    return mean, scale, knots, result.x[:-1], float(result.x[-1])


def logistic_head(features, mean, scale, knots, weights, bias, iso_x=(0.0, 1.0), iso_y=(0.0, 1.0)) -> LogisticHead:
    """The service's head (service.calibration.LogisticHead) from a fit's arrays; the identity
    isotonic map unless one is given."""
    return LogisticHead(tuple(features), mean, scale, tuple(tuple(k) for k in knots), weights, bias,
                        np.asarray(iso_x, float), np.asarray(iso_y, float))


def folds_of(table: dict[str, np.ndarray], folds: int = FOLDS, seed: int = 0) -> np.ndarray:
    """(n,) fold index per row, random but fixed."""
    return np.random.default_rng(seed).permutation(len(table["diameter"])) % folds


def out_of_fold(x: np.ndarray, y: np.ndarray, fold: np.ndarray, l2: float) -> np.ndarray:
    """Each row's logistic probability from a fit on the other folds (``x``: the head's features)."""
    oof = np.zeros(len(y))
    names = tuple(FEATURE_NAMES[: x.shape[1]])  # placeholders: logistic() takes the head's own columns
    for f in np.unique(fold):
        train = fold != f
        oof[~train] = logistic_head(names, *fit_logistic(x[train], y[train], l2)).logistic(x[~train])
    return oof


def isotonic_map(scores: np.ndarray, y: np.ndarray, points: int = ISOTONIC_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) knots of the isotonic regression of ``y`` on ``scores``, thinned to ``points``, spanning [0, 1]."""
    order = np.argsort(scores, kind="stable")
    fitted = isotonic_regression(y[order].astype(np.float64)).x
    xs = scores[order]
    keep = np.unique(np.linspace(0, len(xs) - 1, points).round().astype(int))
    x_knots = np.concatenate([[0.0], xs[keep], [1.0]])
    y_knots = np.concatenate([[fitted[0]], fitted[keep], [fitted[-1]]])
    x_knots, unique = np.unique(x_knots, return_index=True)  # np.interp wants increasing x
    return x_knots, np.maximum.accumulate(y_knots[unique])


def fit_head(table: dict[str, np.ndarray], features: tuple[str, ...], y: np.ndarray, fold: np.ndarray,
             l2: float) -> tuple[LogisticHead, np.ndarray]:
    """The head on ``features`` fitted on every row of ``table``, its isotonic map from the
    out-of-fold predictions, and those calibrated out-of-fold probabilities."""
    x = table["features"][:, [list(table["feature_names"]).index(n) for n in features]]
    oof = out_of_fold(x, y, fold, l2)
    iso_x, iso_y = isotonic_map(oof, y)
    head = logistic_head(features, *fit_logistic(x, y, l2), iso_x, iso_y)
    return head, np.interp(oof, iso_x, iso_y)


def guarded_outcome(table: dict[str, np.ndarray], labels: Labels, keep: np.ndarray) -> dict[str, dict[str, float]]:
    """Per visibility bin: ADD-0.1d recall and worse share (%) of the returned poses when the
    rows in ``keep`` return their start pose."""
    correct = np.where(keep, labels.initial_correct, labels.correct)
    worse = np.where(keep, False, labels.worse)
    out = {}
    for name, lo, hi in (("all", 0.0, 1.01),) + VISIBILITY_BINS:
        sel = (table["visib"] >= lo) & (table["visib"] < hi)
        if sel.any():
            out[name] = {"recall_pct": 100 * float(correct[sel].mean()), "worse_pct": 100 * float(worse[sel].mean()),
                         "kept_pct": 100 * float(keep[sel].mean()), "count": int(sel.sum())}
    return out


def choose_threshold(table: dict[str, np.ndarray], labels: Labels, p_worse: np.ndarray,
                     worse_target_pct: float, max_recall_loss: float = 0.0) -> tuple[float, dict]:
    """The never-worse threshold (module docstring) from out-of-fold probabilities; an overall
    ADD-0.1d recall loss of up to ``max_recall_loss`` points counts as none."""
    base = guarded_outcome(table, labels, np.zeros(len(p_worse), bool))
    candidates = []
    for threshold in np.round(np.arange(0.02, 0.99, 0.01), 2):
        outcome = guarded_outcome(table, labels, p_worse > threshold)
        no_loss = outcome["all"]["recall_pct"] >= base["all"]["recall_pct"] - max_recall_loss - 1e-9
        below = all(o["worse_pct"] < worse_target_pct for o in outcome.values())
        candidates.append((threshold, outcome, no_loss, below))
    meeting = [c for c in candidates if c[2] and c[3]]
    if meeting:  # the highest threshold that meets both: the start pose kept least often
        threshold, outcome, _, _ = max(meeting, key=lambda c: c[0])
    else:
        threshold, outcome, _, _ = min((c for c in candidates if c[2]), default=candidates[-1],
                                       key=lambda c: (c[1]["all"]["worse_pct"], -c[0]))
    curve = [{"threshold": c[0], **{b: {k: round(v, 2) for k, v in o.items()} for b, o in c[1].items()}}
             for c in candidates[::5]]
    return float(threshold), {"without": base, "with": outcome, "trade_off": curve}


def fit(table: dict[str, np.ndarray], l2: float = DEFAULT_L2, worse_target_pct: float = 10.0,
        max_recall_loss: float = 0.0) -> tuple[ScoreCalibration, dict]:
    """The calibration fitted on ``table`` and what the fit measured (out of fold)."""
    labels = Labels.of(table)
    fold = folds_of(table)
    real = real_rows(table)  # the worse head and the guard's threshold: samples with an object to compare
    heads, oof = {}, {}
    for name in HEADS:
        rows = real if name == "worse" else np.ones(len(fold), bool)
        # (a table recorded before a feature existed fits without it)
        features = tuple(n for n in HEAD_FEATURES[name] if n in set(table["feature_names"]))
        heads[name], oof[name] = fit_head(subset(table, rows), features, labels.head(name)[rows], fold[rows], l2)
        labels_of = labels.head(name)[rows]
        oof[name] = (oof[name], labels_of)
    real_table, real_labels = subset(table, real), Labels.of(subset(table, real))
    threshold, guard = choose_threshold(real_table, real_labels, oof["worse"][0], worse_target_pct, max_recall_loss)
    fitted = {name: {"auroc": round(auroc(*oof[name]), 4), "ece": round(expected_calibration_error(*oof[name]), 4),
                     "positives": int(oof[name][1].sum()), "rows": int(len(oof[name][1]))} for name in HEADS}
    record = {"fitted_on": {"sources": [str(s) for s in table["sources"]], "seeds": table["seeds"].tolist(),
                            "samples": int(len(table["diameter"])), "decoys": int(table["decoy"].sum()),
                            "target": "ADD(-S) < 0.1 d at the returned pose (ADD-S for the shards' symmetric samples)",
                            "l2": l2, "folds": FOLDS, "out_of_fold": fitted, "never_worse": guard,
                            "never_worse_rule": {"worse_target_pct": worse_target_pct,
                                                 "max_recall_loss_points": max_recall_loss}},
              "fitted_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    calibration = ScoreCalibration(heads, threshold, str(table["pose_readout"]),
                                   int(table["iterations"]), record)
    return calibration, record


def real_rows(table: dict[str, np.ndarray]) -> np.ndarray:
    """(n,) bool: the rows that are not decoys."""
    return ~table["decoy"] if "decoy" in table else np.ones(len(table["diameter"]), bool)


def subset(table: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, np.ndarray]:
    """The table's per-row arrays restricted to ``rows`` (the per-table entries as they are)."""
    n = len(table["diameter"])
    return {k: v[rows] if v.ndim and len(v) == n and k not in ("sources", "seeds", "feature_names") else v
            for k, v in table.items()}


def check(calibration: ScoreCalibration, table: dict[str, np.ndarray]) -> dict:
    """AUROC, ECE and the never-worse outcome of ``calibration`` on a held-out table."""
    labels = Labels.of(table)
    columns = [list(table["feature_names"]).index(n) for n in FEATURE_NAMES]
    p = CalibratedScorer(calibration).probabilities(table["features"][:, columns])
    groups = table_groups(table)
    keep = p["worse"] > calibration.never_worse_threshold
    score = np.where(keep, p["initial_correct"], p["correct"])
    returned_correct = np.where(keep, labels.initial_correct, labels.correct)
    return {"samples": int(len(score)), "sources": [str(s) for s in table["sources"]], "seeds": table["seeds"].tolist(),
            "score_auroc": round(auroc(p["correct"], labels.correct), 4),
            "score_ece": round(expected_calibration_error(p["correct"], labels.correct), 4),
            "guarded_score_auroc": round(auroc(score, returned_correct), 4),
            "guarded_score_ece": round(expected_calibration_error(score, returned_correct), 4),
            "worse_auroc": round(auroc(p["worse"], labels.worse), 4),
            "by_group": {name: {k: v for k, v in row.items()}
                         for name, row in calibration_summary(p["correct"], labels.correct, groups, auroc).items()},
            "never_worse": {"without": guarded_outcome(table, labels, np.zeros(len(score), bool)),
                            "with": guarded_outcome(table, labels, keep)}}


def table_groups(table: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """"all", the visibility bins and the appearance classes (marginal), as the evaluation reports them."""
    groups = visibility_masks(table["visib"])
    if (table["appearance"] >= 0).any():
        groups.update({f"appearance {name}": table["appearance"] == c for c, name in enumerate(APPEARANCE_CLASSES)})
    return groups


def check_markdown(result: dict, calibration: ScoreCalibration) -> str:
    """The held-out check as a report: AUROC and ECE per group, reliability, the never-worse outcome."""
    when = time.strftime("%Y-%m-%d", time.gmtime())
    fitted = calibration.record["fitted_on"]
    fit_sources = dict.fromkeys(zip(fitted["sources"], fitted["seeds"]))  # in order, once each
    lines = [f"# Score calibration check: {calibration.pose_readout} readout, N = {calibration.iterations}", "",
             f"{result['samples']} held-out training-split samples ({', '.join(result['sources'])}; seeds "
             f"{', '.join(str(s) for s in result['seeds'])}), none of them fitted on (the fit: "
             f"{', '.join(f'{source} (seed {seed})' for source, seed in fit_sources)}, {fitted.get('decoys', 0)} of "
             f"them decoys). Written {when} by "
             "`python -m model_export.calibrate fit ... --check ... --check-out ...`.", "",
             f"Score AUROC {result['score_auroc']}, ECE {result['score_ece']}; with the never-worse guard on, "
             f"the returned poses' score: AUROC {result['guarded_score_auroc']}, ECE {result['guarded_score_ece']}; "
             f"the worse head's AUROC {result['worse_auroc']}.", ""]
    lines += calibration_markdown(result["by_group"], CALIBRATED_KIND)
    lines += ["## Never worse (threshold " + str(calibration.never_worse_threshold) + ")", "",
              "| bin | samples | ADD-0.1d recall without | with | worse than initial without (%) | with "
              "| initial kept (%) |",
              "|---|---|---|---|---|---|---|"]
    for name, off in result["never_worse"]["without"].items():
        on = result["never_worse"]["with"][name]
        lines.append(f"| {name} | {off['count']} | {off['recall_pct']:.1f} | {on['recall_pct']:.1f} "
                     f"| {off['worse_pct']:.1f} | {on['worse_pct']:.1f} | {on['kept_pct']:.1f} |")
    return "\n".join(lines) + "\n"


def write_check(out: Path, result: dict, calibration: ScoreCalibration, table: dict[str, np.ndarray],
                samples: int = 4) -> None:
    """The check's folder: report.md, reliability.png, the held-out table and the stored crops of
    its first ``samples`` rows (a test recomputes their features)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(check_markdown(result, calibration))
    plot_reliability(result["by_group"], out / "reliability.png",
                     f"held-out training-split samples, {calibration.pose_readout}, N = {calibration.iterations}")
    np.savez_compressed(out / "features.npz", **table)
    first = load_benchmark(str(table["sources"][int(table["source"][0])]), samples)
    # the crops and renders, and where the readout aligns contours, what names the shapes' meshes
    keep = ("target", "source", "source_depth", "K_crop", "pose_init") + tuple(k for k in ("shape_seed", "generator")
                                                                            if k in first)
    symmetric = first["symmetric"] if "symmetric" in first else np.zeros(samples, bool)
    np.savez_compressed(out / "samples.npz", **{k: first[k] for k in keep}, symmetric=symmetric,
                        table_source=np.full(samples, int(table["source"][0])), table_index=np.arange(samples))


def write(model_dir: Path, calibration: ScoreCalibration) -> Path:
    """The calibration into the model folder, named in the manifest with its sha256: as
    ``score_calibration.json`` (``score_calibration``) where it is fitted for the manifest's
    readout, else as ``score_calibration-<readout>.json`` among ``score_calibrations``, the
    calibrations a server told ``--pose-readout`` that readout serves (replacing one fitted for
    the same readout)."""
    import hashlib  # noqa: PLC0415

    manifest_path = model_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    readout = calibration.pose_readout
    default = readout == manifest.get("pose_readout", "head")
    name = CALIBRATION_FILE if default else f"{Path(CALIBRATION_FILE).stem}-{readout}.json"
    path = model_dir / name
    path.write_text(json.dumps(calibration.to_dict(), indent=1) + "\n")
    entry = {"file": name, "score_kind": "p_add_0.1d", "pose_readout": readout, "iterations": calibration.iterations}
    if default:
        manifest["score_calibration"] = entry
    else:
        others = [e for e in manifest.get("score_calibrations", []) if e.get("pose_readout") != readout]
        manifest["score_calibrations"] = others + [entry]
    manifest["sha256"][name] = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return path


def load_table(path: str) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        table = {k: z[k] for k in z.files}
    table.setdefault("decoy", np.zeros(len(table["diameter"]), bool))  # tables written without decoys
    return table


def with_derived_features(table: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A table recorded before the ``symmetric`` and ``textured_unconfirmed`` features, completed
    from its own columns (the first is the table's symmetric flag, the second a function of two
    recorded features: nothing to recompute)."""
    names = list(table["feature_names"])
    features = table["features"]
    if "symmetric" not in names:
        features = np.concatenate([features, table["symmetric"][:, None].astype(float)], axis=1)
        names.append("symmetric")
    if "textured_unconfirmed" not in names:
        gap = np.maximum(features[:, names.index("textured_share")] - features[:, names.index("photo_share")], 0.0)
        features = np.concatenate([features, gap[:, None]], axis=1)
        names.append("textured_unconfirmed")
    return table | {"features": features, "feature_names": np.array(names)}


def merge(tables: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Feature tables of the same model and readout, concatenated."""
    first = tables[0]
    for t in tables[1:]:
        if list(t["feature_names"]) != list(first["feature_names"]) or str(t["pose_readout"]) != str(first["pose_readout"]):
            raise ValueError("feature tables of different features or readouts")
    out = {k: np.concatenate([t[k] for t in tables]) for k in first if first[k].ndim and k not in ("feature_names",)}
    out.update({k: first[k] for k in ("feature_names", "pose_readout", "iterations")})
    out["sources"] = np.concatenate([t["sources"] for t in tables])
    out["seeds"] = np.concatenate([t["seeds"] for t in tables])
    # rows keep pointing at their own table's folders
    offsets = np.cumsum([0] + [len(t["sources"]) for t in tables[:-1]])
    out["source"] = np.concatenate([t["source"] + o for t, o in zip(tables, offsets)])
    return out


class TimedScorer(Scorer):
    """A scorer that times each assessment of the scorer it wraps: wall and this thread's CPU time."""

    def __init__(self, scorer: Scorer) -> None:
        self.scorer = scorer
        self.kind = scorer.kind
        self.wall_ms: list[float] = []
        self.cpu_ms: list[float] = []

    def assess(self, inputs: ScoreInputs) -> Assessment:
        wall, cpu = time.perf_counter(), time.thread_time()
        verdict = self.scorer.assess(inputs)
        self.cpu_ms.append(1e3 * (time.thread_time() - cpu))
        self.wall_ms.append(1e3 * (time.perf_counter() - wall))
        return verdict


def score_cost(model_dir: str, data_dir: str, samples: int = 100, threads: int = 1) -> dict:
    """What the model folder's score costs per object beyond what the readout computed: the
    scorer's assessment (its features and heads), timed around each call at batch 1 and the
    model's default N, as wall time and as CPU time of the thread (which a busy machine's other
    processes do not inflate).  The former score's own consistency, computed before any scorer,
    is not part of it."""
    model = OnnxRefinerModel(model_dir, intra_op_threads=threads)
    loop = RefinementLoop(model)
    timed = TimedScorer(loop.scorer)
    loop.scorer = timed
    data = load_benchmark(data_dir, samples)
    for i in range(len(data["diameter"])):
        symmetric = bool(data["symmetric"][i]) if "symmetric" in data else False
        prepared = prepare_rendered(RefineTarget(str(int(data["shape_seed"][i])), data["pose_init"][i].astype(np.float64),
                                                 symmetric=symmetric),
                                    data["K_crop"][i].astype(np.float64), data["target"][i], data["source"][i],
                                    data["source_depth"][i])
        loop.iterate([prepared], model.spec.default_iterations)
    stats = {}
    for name, values in (("cpu", timed.cpu_ms), ("wall", timed.wall_ms)):
        stats[f"{name}_ms_median"] = round(float(np.median(values)), 3)
        stats[f"{name}_ms_p90"] = round(float(np.percentile(values, 90)), 3)
    return {"samples": len(timed.cpu_ms), "score_kind": timed.kind, "threads": threads, **stats}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("features", help="record the score stage's features on training-split shards")
    f.add_argument("--model", default="models/gmflow-small")
    f.add_argument("--data", required=True, help="comma-separated shard folders (training splits only)")
    f.add_argument("--out", required=True, help="the feature table (.npz)")
    f.add_argument("--iterations", type=int, default=0, help="0 = the manifest's default")
    f.add_argument("--threads", type=int, default=1)
    f.add_argument("--batch-size", type=int, default=8)
    f.add_argument("--limit", type=int, default=0, help="first samples of each folder only")
    f.add_argument("--decoys", type=int, default=0,
                   help="per folder, samples also refined against another sample's crop (the object absent)")
    f.add_argument("--decoys-only", action="store_true", help="record the decoys alone")
    f.add_argument("--noise-decoys", action="store_true", help="decoys see uniform noise, not another sample's crop")
    f.add_argument("--pose-readout", default="", help="the readout the table is for (default: the manifest's)")
    f.add_argument("--templates", default="", help="folder keeping the contour readout's per-shape templates")
    g = sub.add_parser("fit", help="fit score_calibration.json from feature tables")
    g.add_argument("--model", default="models/gmflow-small")
    g.add_argument("--features", required=True, help="comma-separated feature tables to fit on")
    g.add_argument("--check", default="", help="comma-separated held-out feature tables to report on")
    g.add_argument("--l2", type=float, default=DEFAULT_L2)
    g.add_argument("--worse-target", type=float, default=10.0, help="per-bin worse share (%%) the guard aims below")
    g.add_argument("--max-recall-loss", type=float, default=0.0,
                   help="overall ADD-0.1d recall points the guard may cost to reach --worse-target")
    g.add_argument("--check-out", default="", help="folder for the check's report, diagram, table and samples")
    g.add_argument("--dry-run", action="store_true", help="report, do not write the model folder")
    c = sub.add_parser("cost", help="time the score (features and heads) per object")
    c.add_argument("--model", default="models/gmflow-small")
    c.add_argument("--data", required=True, help="a shard folder")
    c.add_argument("--samples", type=int, default=100)
    c.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.command == "cost":
        print(json.dumps(score_cost(args.model, args.data, args.samples, args.threads), indent=1))
        return
    if args.command == "features":
        table = extract(args.model, args.data.split(","), args.iterations, args.threads, args.batch_size, args.limit,
                        args.decoys, not args.decoys_only, args.noise_decoys, pose_readout=args.pose_readout,
                        templates_dir=args.templates)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.out, **table)
        print(f"wrote {args.out}: {len(table['diameter'])} samples")
        return
    table = merge([load_table(p) for p in args.features.split(",")])
    calibration, record = fit(table, args.l2, args.worse_target, args.max_recall_loss)
    report = {"fit": record["fitted_on"]}
    if args.check:
        held_out = merge([load_table(p) for p in args.check.split(",")])
        report["check"] = check(calibration, held_out)
        calibration = ScoreCalibration(calibration.heads, calibration.never_worse_threshold,
                                       calibration.pose_readout, calibration.iterations,
                                       calibration.record | {"held_out_check": {
                                           k: v for k, v in report["check"].items() if k != "by_group"}})
        if args.check_out:
            write_check(Path(args.check_out), report["check"], calibration, held_out)
    json.dump(report, sys.stdout, indent=1)
    print()
    if not args.dry_run:
        print(f"wrote {write(Path(args.model), calibration)}")


if __name__ == "__main__":
    main()
