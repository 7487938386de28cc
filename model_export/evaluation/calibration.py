"""How well a score ranks and how well it is calibrated: AUROC, expected calibration error
(ECE, 10 equal-width bins) and the reliability diagram, overall and per group (visibility
bins, appearance classes: marginal groups, not their cross product)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

ECE_BINS = 10
THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.9)  # the thresholds the report tabulates


def bin_edges(bins: int = ECE_BINS) -> np.ndarray:
    return np.linspace(0.0, 1.0, bins + 1)


def bin_index(scores: np.ndarray, bins: int = ECE_BINS) -> np.ndarray:
    """(n,) the equal-width bin of each score in [0, 1] (1.0 falls in the last bin)."""
    return np.clip((np.asarray(scores, dtype=np.float64) * bins).astype(int), 0, bins - 1)


def expected_calibration_error(scores: np.ndarray, positive: np.ndarray, bins: int = ECE_BINS) -> float:
    """sum over equal-width bins of (share of samples in the bin) x |mean score - share positive|."""
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    if not len(scores):
        return float("nan")
    idx = bin_index(scores, bins)
    total = 0.0
    for b in range(bins):
        sel = idx == b
        if sel.any():
            total += sel.mean() * abs(scores[sel].mean() - positive[sel].mean())
    return float(total)


def reliability_table(scores: np.ndarray, positive: np.ndarray, bins: int = ECE_BINS) -> list[dict]:
    """One row per equal-width bin: its range, sample count, mean score and share positive."""
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    idx = bin_index(scores, bins)
    edges = bin_edges(bins)
    rows = []
    for b in range(bins):
        sel = idx == b
        rows.append({"bin": f"{edges[b]:.1f}-{edges[b + 1]:.1f}", "count": int(sel.sum()),
                     "mean_score": round(float(scores[sel].mean()), 4) if sel.any() else None,
                     "share_correct": round(float(positive[sel].mean()), 4) if sel.any() else None})
    return rows


def threshold_table(scores: np.ndarray, positive: np.ndarray, thresholds=THRESHOLDS) -> list[dict]:
    """Per threshold t: the share of results scoring >= t (accepted), the share of those that are
    correct (precision) and the share of the correct ones accepted (recall), in %."""
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    rows = []
    for t in thresholds:
        accepted = scores >= t
        rows.append({"threshold": t, "accepted_pct": round(100 * float(accepted.mean()), 1) if len(scores) else None,
                     "precision_pct": round(100 * float(positive[accepted].mean()), 1) if accepted.any() else None,
                     "recall_pct": round(100 * float(accepted[positive].mean()), 1) if positive.any() else None})
    return rows


def calibration_summary(scores: np.ndarray, positive: np.ndarray, groups: dict[str, np.ndarray],
                        auroc) -> dict[str, dict]:
    """Per group ("all" first): counts, AUROC (``auroc(scores, positive)``), ECE, the
    reliability rows and the threshold table."""
    out = {}
    for name, sel in groups.items():
        s, y = scores[sel], positive[sel]
        out[name] = {"count": int(sel.sum()), "correct": int(y.sum()), "wrong": int((~y).sum()),
                     "auroc": round(auroc(s, y), 4) if sel.any() else float("nan"),
                     "ece": round(expected_calibration_error(s, y), 4) if sel.any() else float("nan"),
                     "reliability": reliability_table(s, y), "thresholds": threshold_table(s, y)}
    return out


def calibration_markdown(summary: dict[str, dict], score_kind: str) -> list[str]:
    """The report's calibration section: AUROC and ECE per group, then the overall reliability table."""
    lines = [f"## Score ({score_kind})", "",
             "| group | samples | correct | wrong | AUROC | ECE (10 bins) |", "|---|---|---|---|---|---|"]
    for name, row in summary.items():
        lines.append(f"| {name} | {row['count']} | {row['correct']} | {row['wrong']} | {row['auroc']} | {row['ece']} |")
    lines += ["", "Reliability (all samples): share correct per score bin", "",
              "| score bin | samples | mean score | share correct |", "|---|---|---|---|"]
    for row in summary["all"]["reliability"]:
        lines.append(f"| {row['bin']} | {row['count']} | {row['mean_score'] if row['count'] else ''} "
                     f"| {row['share_correct'] if row['count'] else ''} |")
    lines += ["", "Thresholds (all samples): results scoring at least t", "",
              "| t | accepted (%) | correct among them (%) | correct ones accepted (%) |", "|---|---|---|---|"]
    for row in summary["all"]["thresholds"]:
        lines.append(f"| {row['threshold']} | {row['accepted_pct']} | {row['precision_pct']} | {row['recall_pct']} |")
    return lines + [""]


def plot_reliability(summary: dict[str, dict], path: Path, title: str) -> None:
    """The reliability diagram (share correct against mean score per bin), one line per group,
    with the sample count per bin of the overall curve as bars."""
    import matplotlib  # noqa: PLC0415 - plotting is optional and slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (ax, counts) = plt.subplots(2, 1, figsize=(5.5, 6.5), gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="calibrated")
    for name, row in summary.items():
        pts = [(r["mean_score"], r["share_correct"]) for r in row["reliability"] if r["count"]]
        if pts:
            ax.plot(*zip(*pts), marker="o", ms=3, lw=2 if name == "all" else 1,
                    label=f"{name} (n={row['count']}, ECE {row['ece']})")
    ax.set_ylabel("share correct (ADD(-S) < 0.1 d)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=9)
    edges = bin_edges()
    counts.bar(edges[:-1], [r["count"] for r in summary["all"]["reliability"]], width=1 / ECE_BINS, align="edge",
               color="tab:blue", alpha=0.6, edgecolor="white")
    counts.set_xlabel("score")
    counts.set_ylabel("samples")
    counts.set_yscale("symlog")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
