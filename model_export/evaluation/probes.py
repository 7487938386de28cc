"""What the probe scripts under ``research/probes/`` share: their flags and their recall table."""

from __future__ import annotations

import argparse

import numpy as np

from model_export.evaluation.report import visibility_masks


def probe_parser(doc: str) -> argparse.ArgumentParser:
    """The flags every ``research/probes/*_probe.py`` shares (model, benchmark shards, N, first samples
    only, ORT threads); the description is the first line of ``doc``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--limit", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    return parser


def recall_table(correct: dict[str, np.ndarray], visib_fract: np.ndarray, label_width: int) -> list[str]:
    """Lines of a recall table for the probes: one row per ``correct`` entry ((n,) bool per
    variant, in its order), columns all and VISIBILITY_BINS, percent ('-' for an empty bin)."""
    masks = list(visibility_masks(visib_fract).items())
    lines = [f"{'':{label_width}s}" + "".join(f"{name:>14s}" for name, _ in masks),
             f"{'samples':{label_width}s}" + "".join(f"{int(m.sum()):14d}" for _, m in masks)]
    for variant, ok in correct.items():
        lines.append(f"{variant:{label_width}s}"
                     + "".join(f"{100 * ok[m].mean():14.1f}" if m.any() else f"{'-':>14s}" for _, m in masks))
    return lines
