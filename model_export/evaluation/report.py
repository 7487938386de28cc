"""The evaluation summary from per-sample errors: ADD recall by visibility bin, per object, the
error budget, BOP AR, the score's AUROC, ECE and reliability (overall, per visibility bin and per
appearance class); its markdown, the reliability diagram, the BOP results CSV and the report folder."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
from scipy.stats import rankdata

from model_export.evaluation.calibration import calibration_markdown, calibration_summary, plot_reliability
from model_export.evaluation.config import EvalConfig, pose_readout_of
from model_export.evaluation.loop import SampleErrors, run
from model_export.textures import APPEARANCE_CLASSES  # what a shard's int8 "appearance_class" indexes
from service import metrics

VISIBILITY_BINS = (("visib>=0.7", 0.7, 1.01), ("visib 0.4-0.7", 0.4, 0.7), ("visib<0.4", 0.0, 0.4))
WORSE_MARGIN_D = 0.01  # a refinement ends worse than it started: ADD(-S) above the initial one's by more than this, in d


def visibility_masks(visib_fract: np.ndarray) -> dict[str, np.ndarray]:
    """"all" and then one (n,) bool mask per VISIBILITY_BINS entry, in that order."""
    masks = {"all": np.ones(len(visib_fract), bool)}
    masks.update({name: (visib_fract >= lo) & (visib_fract < hi) for name, lo, hi in VISIBILITY_BINS})
    return masks


def sample_groups(err: SampleErrors) -> dict[str, np.ndarray]:
    """The groups the report breaks recall down by: :func:`visibility_masks`, then (sets that
    store ``appearance_class``) one mask per appearance class, marginal (not crossed with visibility)."""
    groups = visibility_masks(err.visib)
    if err.appearance is not None:
        groups.update({f"appearance {name}": err.appearance == c for c, name in enumerate(APPEARANCE_CLASSES)})
    return groups


def worse_than_initial(err: SampleErrors, columns: dict[str, int], groups: dict[str, np.ndarray]) -> dict:
    """Per group, the share (%) of refinements whose returned pose is worse than the initial one
    (ADD(-S) above it by more than WORSE_MARGIN_D diameters), at every column after the initial pose."""
    worse = err.add > err.add[:, :1] + WORSE_MARGIN_D * err.diameter[:, None]  # (S, 1 + N_max)
    return {name: {col: round(100 * float(worse[sel, k].mean()), 2) if sel.any() else float("nan")
                   for col, k in columns.items() if k > 0} | {"count": int(sel.sum())}
            for name, sel in groups.items()}


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for ``positive`` (Mann-Whitney U / n_pos n_neg)."""
    pos, neg = int(positive.sum()), int((~positive).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - pos * (pos + 1) / 2) / (pos * neg))


def summarize(err: SampleErrors, cfg: EvalConfig) -> dict:
    columns = cfg.columns()
    bins = visibility_masks(err.visib)
    groups = sample_groups(err)
    table: dict[str, dict] = {}
    for thr in (0.05, 0.1):
        for bin_name, sel in groups.items():
            row = {}
            for col, k in columns.items():
                hits = err.add[sel, k] < thr * err.diameter[sel]
                row[col] = round(100 * float(hits.mean()), 2) if sel.any() else float("nan")
            table[f"ADD-{thr}d {bin_name}"] = row | {"count": int(sel.sum())}
    # per object: mean over objects of each object's recall (BOP-style "averaged over objects")
    per_object = {}
    for col, k in columns.items():
        recalls = [float((err.add[err.object_id == o, k] < 0.1 * err.diameter[err.object_id == o]).mean())
                   for o in np.unique(err.object_id)]
        per_object[col] = round(100 * float(np.mean(recalls)), 2)
    n_def = columns[cfg.default_column]
    correct = err.add[:, n_def] < 0.1 * err.diameter
    bop = {}
    for c, label in enumerate(("init", cfg.default_column)):
        ar = {
            "AR_MSSD": 100 * metrics.recall(err.mssd[:, c] / err.diameter, metrics.BOP_MSSD_THRESHOLDS),
            "AR_MSPD": 100 * metrics.recall(err.mspd[:, c], metrics.BOP_MSPD_THRESHOLDS),
        }
        if err.vsd is not None:  # bop_toolkit: the mean recall over every (tau, theta) pair
            ar["AR_VSD"] = 100 * float(np.mean([metrics.recall(err.vsd[:, c, t], metrics.BOP_VSD_THRESHOLDS)
                                                for t in range(err.vsd.shape[2])]))
            ar["AR"] = float(np.mean([ar["AR_VSD"], ar["AR_MSSD"], ar["AR_MSPD"]]))
        bop[label] = {k: round(v, 2) for k, v in ar.items()}
    # sets that flag their symmetric samples say so: every ADD figure is ADD-S on those
    add_metric = {} if err.flagged_symmetric is None else {"add_metric": "ADD(-S)"}
    return {
        "name": cfg.name or f"{cfg.method}" + (f"/{cfg.backend}" if cfg.method == "gmflow" else "")
        + (f" ({readout} readout)" if (readout := pose_readout_of(cfg)) not in ("", "head") else ""),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "samples": int(len(err.diameter)),
        "objects": int(len(np.unique(err.object_id))),
        **add_metric,
        "add_recall_pct": table,
        "add01_recall_per_object_mean_pct": per_object,
        "median_rotation_error_deg": {col: round(float(np.median(err.rot_deg[:, k])), 3) for col, k in columns.items()},
        "median_add_over_diameter": {col: round(float(np.median(err.add[:, k] / err.diameter)), 4)
                                     for col, k in columns.items()},
        "worse_than_initial_pct": worse_than_initial(err, columns, groups),
        "worse_margin_d": WORSE_MARGIN_D,
        "error_budget": error_budget(err, columns, bins),
        "bop": bop,
        "bop_note": "AR = mean(AR_VSD, AR_MSSD, AR_MSPD)" if err.vsd is not None else (err.vsd_note or "no VSD"),
        "symmetric_samples": int(err.symmetric.sum()) if err.symmetric is not None else 0,
        "score_auroc_add01": None if cfg.method != "gmflow" else round(auroc(err.score, correct), 4),
        "score_kind": err.score_kind,
        "default_column": cfg.default_column,
        # AUROC, ECE (10 equal-width bins) and the reliability rows of the score against ADD(-S) < 0.1 d
        "score_calibration": calibration_summary(err.score, correct, groups, auroc) if cfg.method == "gmflow" else None,
        **({} if err.initial_kept is None else {"initial_kept_pct": {
            name: round(100 * float(err.initial_kept[sel].mean()), 2) if sel.any() else float("nan")
            for name, sel in groups.items()}}),
        **({} if err.passes_run is None else {"mean_passes_run": {
            name: round(float(err.passes_run[sel].mean()), 3) if sel.any() else float("nan")
            for name, sel in groups.items()}}),
        "seconds_per_refinement": round(err.seconds, 5),
        "seconds_note": f"wall time of the refiner per sample at batch {cfg.batch_size}, {cfg.threads} threads, "
                        + (f"{cfg.passes} passes of N={cfg.default_iterations}"
                           + (f" and {cfg.polish} polish iterations" if cfg.polish else "")
                           + " (the first pass's crop and render excluded, the others' included)"
                           if cfg.full_image_passes else
                           f"N={max(cfg.iterations)} (crop, render and the contour templates' builds excluded: see gmflow "
                           "bench)"),
    }


def error_budget(err: SampleErrors, columns: dict[str, int], bins: dict[str, np.ndarray]) -> dict:
    """Where the ADD failures come from: per-axis median translation error (in diameters), how
    many failures have a depth error of 0.1 d or more, and the recall with the true depth."""
    if err.translation_err is None or err.add_true_depth is None:
        return {}
    true_depth = {}
    for bin_name, sel in bins.items():
        true_depth[f"ADD-0.1d {bin_name}"] = {
            col: round(100 * float((err.add_true_depth[sel, k] < 0.1 * err.diameter[sel]).mean()), 2)
            if sel.any() else float("nan") for col, k in columns.items()} | {"count": int(sel.sum())}
    axis_err = np.abs(err.translation_err) / err.diameter[:, None, None]  # (S, 1 + N_max, 3) in diameters
    failed = err.add >= 0.1 * err.diameter[:, None]  # (S, 1 + N_max)
    return {
        "median_translation_error_over_diameter": {
            col: dict(zip("xyz", (round(float(v), 4) for v in np.median(axis_err[:, k], axis=0))))
            for col, k in columns.items()},
        "failures": {col: int(failed[:, k].sum()) for col, k in columns.items()},
        "failures_with_depth_error_over_0.1d": {col: int((failed[:, k] & (axis_err[:, k, 2] >= 0.1)).sum())
                                                for col, k in columns.items()},
        "add_recall_with_true_depth_pct": true_depth,
    }


def markdown(report: dict) -> str:
    cols = list(next(iter(report["add_recall_pct"].values())).keys())
    add = report.get("add_metric", "ADD")
    lines = [f"# Evaluation: {report['name']} on {Path(report['config']['data']).name}", "",
             f"{report['samples']} samples, {report['objects']} objects. Command: `{report.get('command', '')}`", "",
             "| metric | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for metric, row in report["add_recall_pct"].items():
        lines.append(f"| {metric.replace('ADD', add, 1)} | " + " | ".join(str(row[c]) for c in cols) + " |")
    po = report["add01_recall_per_object_mean_pct"]
    lines.append(f"| {add}-0.1d mean over objects | " + " | ".join(str(po.get(c, "")) for c in cols) + " |")
    rot = report["median_rotation_error_deg"]
    lines.append("| median rotation error (deg) | " + " | ".join(str(rot.get(c, "")) for c in cols) + " |")
    margin = report.get("worse_margin_d", WORSE_MARGIN_D)
    for group, row in report.get("worse_than_initial_pct", {}).items():
        lines.append(f"| worse than initial ({add} > +{margin} d, %) {group} | "
                     + " | ".join(str(row.get(c, "")) for c in cols) + " |")
    default = report.get("default_column", "")
    for group, share in report.get("initial_kept_pct", {}).items():
        lines.append(f"| initial pose kept (never worse, %) {group} | "
                     + " | ".join(str(share) if c == default else "" for c in cols) + " |")
    for group, mean in report.get("mean_passes_run", {}).items():
        lines.append(f"| passes run (mean, the pass policy's) {group} | "
                     + " | ".join(str(mean) if c == default else "" for c in cols) + " |")
    budget = report.get("error_budget") or {}
    if budget:
        trans = budget["median_translation_error_over_diameter"]
        lines.append("| median \\|Δx\\| / \\|Δy\\| / \\|Δz\\| (d) | " + " | ".join(
            " / ".join(f"{trans[c][a]:.3f}" for a in "xyz") if c in trans else "" for c in cols) + " |")
        fails, deep = budget["failures"], budget["failures_with_depth_error_over_0.1d"]
        lines.append(f"| {add}-0.1d failures (\\|Δz\\| ≥ 0.1 d among them) | " + " | ".join(
            f"{fails[c]} ({deep[c]})" if c in fails else "" for c in cols) + " |")
        for metric, row in budget["add_recall_with_true_depth_pct"].items():
            lines.append(f"| {metric.replace('ADD', add, 1)}, true depth | " + " | ".join(str(row[c]) for c in cols) + " |")
    bop = "; ".join(f"{k}: " + ", ".join(f"{m} {v}" for m, v in row.items()) for k, row in report["bop"].items())
    lines += ["", f"BOP ({report['bop_note']}; {report['symmetric_samples']} samples of symmetric objects "
              f"scored with ADD-S): {bop}",
        f"Score AUROC (correct = ADD < 0.1 d at the default N): {report['score_auroc_add01']}",
        f"Time: {1e3 * report['seconds_per_refinement']:.1f} ms per refinement ({report['seconds_note']})", ""]
    if report.get("score_calibration"):
        lines += calibration_markdown(report["score_calibration"], report.get("score_kind") or "score")
    return "\n".join(lines)


def write_bop_csv(path: Path, err: SampleErrors, scene_id: int = 0) -> None:
    """BOP19 results format: scene_id,im_id,obj_id,score,R,t,time (R row-major, t in mm)."""
    with open(path, "w") as f:
        f.write("scene_id,im_id,obj_id,score,R,t,time\n")
        for i, pose in enumerate(err.poses):
            r = " ".join(f"{v:.8f}" for v in pose[:3, :3].reshape(-1))
            t = " ".join(f"{1000 * v:.4f}" for v in pose[:3, 3])
            f.write(f"{scene_id},{i},{int(err.object_id[i])},{err.score[i]:.5f},{r},{t},{err.seconds:.5f}\n")


def evaluate(cfg: EvalConfig, progress: bool = True, command: str = "") -> dict:
    if cfg.default_iterations not in cfg.iterations:
        raise ValueError(f"--default-iterations {cfg.default_iterations} must be one of --iterations")
    err = run(cfg, progress)
    report = summarize(err, cfg)
    report["command"] = command
    suffix = "" if cfg.method == "gmflow" and cfg.backend == "onnx" else "-" + cfg.method + (
        f"-{cfg.backend}" if cfg.method == "gmflow" else "")
    suffix += f"-passes{cfg.passes}" if cfg.passes > 1 else ""
    suffix += f"-polish{cfg.polish}" if cfg.polish else ""
    suffix += f"-{cfg.pose_readout.replace('_', '-')}" if cfg.pose_readout else ""
    suffix += "-never-worse" if cfg.never_worse else ""
    out = Path(cfg.out or Path(cfg.model) / f"eval-{Path(cfg.data).name}{suffix}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(markdown(report))
    write_bop_csv(out / "bop_results.csv", err)
    if report.get("score_calibration"):
        plot_reliability(report["score_calibration"], out / "reliability.png",
                         f"{report['name']} on {Path(cfg.data).name}, score {err.score_kind}, {cfg.default_column}")
    extra = {} if err.vsd is None else {"vsd": err.vsd}
    if err.initial_kept is not None:
        extra["initial_kept"] = err.initial_kept
    if err.passes_run is not None:
        extra["passes_run"] = err.passes_run
    np.savez_compressed(out / "errors.npz", add=err.add, rot_deg=err.rot_deg, score=err.score,
                        diameter=err.diameter, visib=err.visib, object_id=err.object_id,
                        translation_err=err.translation_err, add_true_depth=err.add_true_depth, **extra)
    report["out"] = str(out)
    return report
