"""``python -m model_export.compare``: is one refiner really better than another on the same samples?

    python -m model_export.compare models/ablations/gmflow-small-control/eval-synth-v1 \\
        models/ablations/gmflow-small-nogmc/eval-synth-v1 --iterations 4,8

Both inputs are per-sample error files of the *same* set, in the same sample order: an
evaluation folder (``model_export.evaluate`` writes ``errors.npz`` there) or an ``.npz`` of the
same layout (the sweeps' cache files under ``data/sweeps/cache/``).  ``add`` holds one column
per iteration count, column 0 the initial pose and column N the pose after N iterations.

Recall differences of a few points on a few hundred samples are within sampling noise, and
two recalls measured on the same samples are not independent.  So, for all samples and for
each visible-fraction bin, this prints both recalls, the discordant pairs (samples that only A,
or only B, gets below the ADD threshold) and the exact two-sided McNemar p-value: the binomial
probability of a split at least that uneven if A and B were equally good.

With ``--score`` it also compares the two evaluations' scores (each file's ``score``, that of
its default N, judged against ADD below the threshold at the first ``--iterations`` N): AUROC
and ECE (10 equal-width bins) of each, and B's differences from A with 95 % intervals from a
paired bootstrap (samples drawn with replacement, the same draws for both), since an ECE on a
few hundred samples moves by a few hundredths from one draw to the next.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from model_export.evaluation.calibration import expected_calibration_error
from model_export.evaluation.report import auroc, visibility_masks
from model_export.textures import APPEARANCE_CLASSES
from model_export.sweeps import markdown_table


def load_errors(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    if path.is_dir():
        path = path / "errors.npz"
    with np.load(path) as z:
        missing = [k for k in ("add", "diameter", "visib") if k not in z.files]
        if missing:
            raise ValueError(f"{path}: no {', '.join(missing)} (not an evaluation errors file)")
        return {k: z[k] for k in ("add", "diameter", "visib", "score") if k in z.files}


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: under H0 each discordant pair is A's with probability 1/2."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def shard_appearance(folder: str | Path, count: int) -> np.ndarray:
    """The ``appearance_class`` of a benchmark's first ``count`` samples, in shard order (the
    order evaluation reads them in), for the rows by appearance."""
    shards = sorted(Path(folder).glob("shard_*.npz"))
    classes = []
    for path in shards:
        with np.load(path) as z:
            if "appearance_class" not in z.files:
                raise ValueError(f"{path} has no appearance_class (not a generator-v2 set)")
            classes.append(z["appearance_class"])
    classes = np.concatenate(classes) if classes else np.zeros(0, np.int8)
    if len(classes) < count:
        raise ValueError(f"{folder} holds {len(classes)} samples, the error files {count}")
    return classes[:count]


def paired_rows(a: dict[str, np.ndarray], b: dict[str, np.ndarray], iterations: int,
                threshold: float = 0.1, appearance: np.ndarray | None = None) -> list[dict]:
    """One row per subset (all, the visible-fraction bins, then, given each sample's
    ``appearance`` class, the appearance classes) at N = ``iterations``."""
    if a["add"].shape[0] != b["add"].shape[0] or not np.allclose(a["diameter"], b["diameter"]) \
            or not np.allclose(a["visib"], b["visib"]):
        raise ValueError("the two error files are not of the same samples (count, diameters or visibility differ)")
    for name, e in (("A", a), ("B", b)):
        if e["add"].shape[1] <= iterations:
            raise ValueError(f"{name} has no N={iterations} column (evaluated up to N={e['add'].shape[1] - 1})")
    ok_a = a["add"][:, iterations] < threshold * a["diameter"]
    ok_b = b["add"][:, iterations] < threshold * b["diameter"]
    subsets = dict(visibility_masks(a["visib"]))
    if appearance is not None:
        subsets.update({f"appearance {name}": appearance == c for c, name in enumerate(APPEARANCE_CLASSES)})
    subsets = subsets.items()
    rows = []
    for name, sel in subsets:
        only_a, only_b = int(np.sum(ok_a[sel] & ~ok_b[sel])), int(np.sum(~ok_a[sel] & ok_b[sel]))
        n = int(sel.sum())
        rows.append({"subset": name, "samples": n, "N": iterations,
                     "recall_a": 100.0 * float(ok_a[sel].mean()) if n else None,
                     "recall_b": 100.0 * float(ok_b[sel].mean()) if n else None,
                     "only_a": only_a, "only_b": only_b, "p": mcnemar_exact(only_a, only_b)})
    return rows


def score_comparison(a: dict[str, np.ndarray], b: dict[str, np.ndarray], iterations: int, threshold: float = 0.1,
                     resamples: int = 2000, seed: int = 0) -> list[dict]:
    """Rows (AUROC, ECE) of each file's score against ADD < ``threshold`` d at N = ``iterations``,
    with B - A and its 95 % paired-bootstrap interval."""
    for name, e in (("A", a), ("B", b)):
        if "score" not in e:
            raise ValueError(f"{name} has no per-sample score (an errors file written before the score was kept)")
    paired_rows(a, b, iterations, threshold)  # the same samples, the N column present
    ok = [e["add"][:, iterations] < threshold * e["diameter"] for e in (a, b)]
    scores = [e["score"] for e in (a, b)]
    metrics = {"AUROC": auroc, "ECE": expected_calibration_error}
    rng = np.random.default_rng(seed)
    n = len(ok[0])
    draws = [rng.integers(0, n, n) for _ in range(resamples)]
    rows = []
    for name, metric in metrics.items():
        value_a, value_b = (float(metric(s, y)) for s, y in zip(scores, ok))
        diffs = np.array([metric(scores[1][i], ok[1][i]) - metric(scores[0][i], ok[0][i]) for i in draws])
        low, high = np.percentile(diffs, [2.5, 97.5])
        rows.append({"metric": name, "a": value_a, "b": value_b, "diff": value_b - value_a,
                     "low": float(low), "high": float(high)})
    return rows


def score_markdown(rows: list[dict], label_a: str, label_b: str) -> str:
    header = ["score", label_a, label_b, f"{label_b} - {label_a}", "95 % interval (paired bootstrap)"]
    return markdown_table(header, [[r["metric"], f"{r['a']:.4f}", f"{r['b']:.4f}", f"{r['diff']:+.4f}",
                                    f"{r['low']:+.4f} to {r['high']:+.4f}"] for r in rows])


def markdown(rows: list[dict], label_a: str, label_b: str, threshold: float) -> str:
    fmt = lambda x: "n/a" if x is None else f"{x:.1f}"
    fmt_p = lambda p: "< 0.001" if p < 0.001 else f"{p:.3f}"
    header = ["subset", "N", "samples", f"{label_a} ADD-{threshold}d", f"{label_b} ADD-{threshold}d",
              f"only {label_a}", f"only {label_b}", "McNemar p"]
    return markdown_table(header, [[r["subset"], r["N"], r["samples"], fmt(r["recall_a"]), fmt(r["recall_b"]),
                                    r["only_a"], r["only_b"], fmt_p(r["p"])] for r in rows])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", help="evaluation folder or errors .npz of method A")
    parser.add_argument("b", help="the same for method B, on the same samples")
    parser.add_argument("--iterations", default="4", help="comma-separated N to compare at")
    parser.add_argument("--threshold", type=float, default=0.1, help="ADD threshold in diameters")
    parser.add_argument("--labels", default="A,B", help="two comma-separated column labels")
    parser.add_argument("--data", default="", help="the benchmark's shard folder: rows by appearance class too "
                                                   "(generator-v2 sets)")
    parser.add_argument("--score", action="store_true",
                        help="also the scores' AUROC and ECE, with paired-bootstrap intervals of B - A")
    args = parser.parse_args(argv)
    label_a, _, label_b = args.labels.partition(",")
    label_b = label_b or "B"
    a, b = load_errors(args.a), load_errors(args.b)
    appearance = shard_appearance(args.data, len(a["add"])) if args.data else None
    iterations = [int(n) for n in args.iterations.split(",")]
    rows = [r for n in iterations for r in paired_rows(a, b, n, args.threshold, appearance)]
    print(markdown(rows, label_a, label_b, args.threshold))
    if args.score:
        print()
        print(score_markdown(score_comparison(a, b, iterations[0], args.threshold), label_a, label_b))


if __name__ == "__main__":
    main()
