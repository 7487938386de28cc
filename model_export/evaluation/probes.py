"""What the probe scripts under ``research/probes/`` share: their flags, the loop they probe, the
cache of its outputs and their recall tables."""

from __future__ import annotations

import argparse
import os
from typing import Callable

import numpy as np

from model_export.evaluation.report import visibility_masks
from model_export.textures import APPEARANCE_CLASSES
from service import geometry as geo

FLAT_CHROMA_STD = 0.01  # v1 renders: a flat-coloured object's chromaticity barely varies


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


def add_contour_inputs(parser: argparse.ArgumentParser, subdivisions: int) -> argparse.ArgumentParser:
    """The contour probes' further flags: the network outputs' cache (research.probes.contour_probe
    writes it), the folder of per-shape contour templates and their views' icosphere subdivisions."""
    parser.add_argument("--cache", required=True, help="network outputs (.npz): written if missing, else read")
    parser.add_argument("--templates", required=True, help="folder of per-shape template files")
    parser.add_argument("--subdivisions", type=int, default=subdivisions)
    return parser


def head_driven_steps(model, prepared: list, iterations: int) -> tuple[list[np.ndarray], dict[str, np.ndarray]]:
    """The service's loop over ``prepared`` (service.pipeline.PreparedObject, one batch) with the
    pose head driving it, no readout between steps: the head's poses (4x4 T_co) after the last
    step and that step's outputs (``flow_inter`` (B, 2, h, w), ...)."""
    to_nchw = lambda key: np.stack([getattr(p, key) for p in prepared]).transpose(0, 3, 1, 2).astype(np.float32)
    state = model.encode(to_nchw("target_crop"), to_nchw("render_rgb"),
                         np.stack([p.render_geometry for p in prepared]).astype(np.float32))
    cells = model.spec.input_size // model.spec.flow_stride
    flow = np.zeros((len(prepared), 2, cells, cells), dtype=np.float32)  # (B, 2, h, w): no flow before step 1
    poses = [p.target.initial_pose.copy() for p in prepared]
    for _ in range(iterations):
        step = model.run_step(state, flow)
        state["hidden"] = step["hidden_out"]
        for i, p in enumerate(prepared):
            poses[i] = geo.apply_pose_update(poses[i], step["rot6d"][i], step["trans_update"][i], p.K_crop)
            flow[i] = p.projector.coarse_flow(poses[i]).transpose(2, 0, 1)  # (h, w, 2) -> (2, h, w)
    return poses, step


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


def cached_outputs(path: str, compute: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The arrays in ``path`` (.npz) where it exists, else ``compute()``'s, written there first:
    a probe runs the network once per sample and reruns its variants from the file."""
    if os.path.exists(path):
        return dict(np.load(path))
    out = compute()
    np.savez(path, **out)
    return out


def appearance_groups(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Sample masks by appearance: v2 sets by their ``appearance_class``, v1 sets flat-coloured
    or not from the render's colour spread."""
    if "appearance_class" in data:
        cls = data["appearance_class"].astype(int)
        return {name: cls == c for c, name in enumerate(APPEARANCE_CLASSES)}
    flat = np.zeros(len(data["diameter"]), bool)
    for i, (rgb, depth) in enumerate(zip(data["source"], data["source_depth"])):
        colours = rgb[depth > 0].astype(np.float64) + 1.0
        chroma = colours / colours.sum(axis=1, keepdims=True)
        flat[i] = chroma.std(axis=0).max() < FLAT_CHROMA_STD
    return {"flat": flat, "textured": ~flat}


def appearance_table(correct: dict[str, np.ndarray], groups: dict[str, np.ndarray], label_width: int) -> list[str]:
    """:func:`recall_table`'s lines with ``groups`` (e.g. :func:`appearance_groups`) as columns."""
    lines = [f"{'':{label_width}s}" + "".join(f"{g:>14s}" for g in groups),
             f"{'samples':{label_width}s}" + "".join(f"{int(m.sum()):14d}" for m in groups.values())]
    for variant, ok in correct.items():
        lines.append(f"{variant:{label_width}s}"
                     + "".join(f"{100 * ok[m].mean():14.1f}" if m.any() else f"{'-':>14s}" for m in groups.values()))
    return lines
