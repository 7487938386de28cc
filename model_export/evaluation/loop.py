"""The metric loop: a refiner over a benchmark, batch by batch, and every sample's errors (ADD(-S),
rotation, translation per axis, MSSD, MSPD, VSD) after each of its poses."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from model_export.evaluation.config import EvalConfig
from model_export.evaluation.objects import VsdScorer, object_source
from model_export.evaluation.refiners import make_refiner
from model_export.evaluation.shards import EVAL_KEYS, ShardArrays, has_scene_depth, load_benchmark, shard_symmetries
from model_export.synth import SCENE_DEPTH_KEY, decode_scene_depth
from service import metrics
from service.geometry import rotation_angle_deg


@dataclass
class SampleErrors:
    """Per-sample errors; index 0 of ``add`` is the initial pose, then one per iteration."""

    add: np.ndarray  # (S, 1 + N_max) metres
    rot_deg: np.ndarray  # (S, 1 + N_max)
    mssd: np.ndarray  # (S, 2) metres: initial, default N
    mspd: np.ndarray  # (S, 2) pixels: initial, default N
    score: np.ndarray  # (S,)
    diameter: np.ndarray
    visib: np.ndarray
    object_id: np.ndarray
    seconds: float = 0.0
    poses: np.ndarray = field(default=None)  # (S, 4, 4) at the default N
    vsd: np.ndarray | None = None  # (S, 2, len(BOP_VSD_TAUS)): initial, default N; None = no scene depth
    symmetric: np.ndarray | None = None  # (S,) bool: ADD-S was used
    vsd_note: str = ""  # why VSD is missing, when it is
    translation_err: np.ndarray | None = None  # (S, 1 + N_max, 3) metres: t - t_gt in the camera frame
    add_true_depth: np.ndarray | None = None  # (S, 1 + N_max) metres: ADD(-S) of with_true_depth(pose, gt)
    flagged_symmetric: np.ndarray | None = None  # (S,) bool: the set's own "symmetric" key; None = it has none
    appearance: np.ndarray | None = None  # (S,) int: index into APPEARANCE_CLASSES; None = the set has none
    score_kind: str = ""  # what ``score`` means (service.calibration); "" = the refiner gives none
    initial_kept: np.ndarray | None = None  # (S,) bool: the never-worse guard returned the initial pose (when on)
    passes_run: np.ndarray | None = None  # (S,) int: passes each sample ran (the pass policy's); None = one pass


def with_true_depth(pose: np.ndarray, pose_gt: np.ndarray) -> np.ndarray:
    """``pose`` with its translation slid along its own viewing ray to the ground truth's depth:
    the same image position and rotation, the depth error removed (the error-budget oracle)."""
    out = pose.copy()
    out[:3, 3] *= pose_gt[2, 3] / pose[2, 3]
    return out


def run(cfg: EvalConfig, progress: bool = True) -> SampleErrors:
    data = load_benchmark(cfg.data, cfg.limit)
    n_max = max(cfg.columns().values())  # poses per sample after the initial one
    n = len(data["diameter"])
    objects = object_source(cfg, data)
    refiner = make_refiner(cfg, objects)
    if hasattr(refiner, "attach"):  # the refiners that work on the full images
        refiner.attach(data)
    add = np.zeros((n, 1 + n_max))
    rot = np.zeros((n, 1 + n_max))
    trans = np.zeros((n, 1 + n_max, 3))
    add_true_depth = np.zeros((n, 1 + n_max))
    mssd = np.zeros((n, 2))
    mspd = np.zeros((n, 2))
    scores = np.zeros(n)
    final = np.zeros((n, 4, 4))
    symmetric = np.zeros(n, dtype=bool)
    kept = np.zeros(n, dtype=bool)
    passes_run = np.ones(n, dtype=int)
    # sets that flag symmetric samples themselves (their objects are not in a catalog) get ADD-S there
    flagged = data["symmetric"].astype(bool) if "symmetric" in data else None
    seconds = 0.0
    default_index = cfg.columns()[cfg.default_column]
    vsd_scorer, vsd, vsd_note, scene_depth = None, None, "", ShardArrays("VSD", SCENE_DEPTH_KEY)
    if not has_scene_depth(data):
        vsd_note = "the set stores no scene depth"
    elif objects is None:
        vsd_note = "a BOP set needs --meshes (its models folder) for VSD"
    else:
        scene_depth.attach(data)
        height, width = scene_depth[0].shape
        vsd_scorer = VsdScorer(objects, width, height)
        vsd = np.zeros((n, 2, len(metrics.BOP_VSD_TAUS)))
    for start in tqdm(range(0, n, cfg.batch_size), desc=f"eval {cfg.method}", disable=not progress):
        idx = np.arange(start, min(start + cfg.batch_size, n))
        batch = {k: v[idx] for k, v in data.items() if k in EVAL_KEYS}
        batch["index"] = idx
        sample_symmetries = {}
        for i in idx:
            object_id = int(data["shape_seed"][i])
            if objects is not None:
                sample_symmetries[i] = objects.symmetries(object_id)
            else:
                sample_symmetries[i] = shard_symmetries(data["symmetries"][i]) if "symmetries" in data else [np.eye(4)]
            symmetric[i] = len(sample_symmetries[i]) > 1 or (flagged is not None and flagged[i])
        batch["symmetric"] = symmetric[idx]  # the score's too: those poses count as correct by ADD-S
        t0 = time.perf_counter()
        poses, batch_scores = refiner.refine(batch, n_max)
        seconds += time.perf_counter() - t0
        scores[idx] = batch_scores
        if hasattr(refiner, "passes_run"):  # the full-image refiner: its pass policy may stop objects early
            passes_run[idx] = refiner.passes_run
        for j, i in enumerate(idx):
            gt = batch["pose_gt"][j].astype(np.float64)
            pts = batch["points"][j].astype(np.float64)
            K = batch["K"][j].astype(np.float64)
            object_id = int(data["shape_seed"][i])
            syms = sample_symmetries[i]
            trail = [batch["pose_init"][j].astype(np.float64)] + [p[j] for p in poses]
            for k, pose in enumerate(trail):
                add[i, k] = metrics.add_or_adds(pose, gt, pts, symmetric[i])
                rot[i, k] = rotation_angle_deg(pose[:3, :3], gt[:3, :3])
                trans[i, k] = pose[:3, 3] - gt[:3, 3]
                add_true_depth[i, k] = metrics.add_or_adds(with_true_depth(pose, gt), gt, pts, symmetric[i])
            final[i] = trail[default_index]
            kept[i] = np.array_equal(trail[default_index], trail[0])  # the guard returns the initial pose itself
            ends = [trail[0], trail[default_index]]
            for c, pose in enumerate(ends):
                mssd[i, c] = metrics.mssd(pose, gt, pts, syms)
                mspd[i, c] = metrics.mspd(pose, gt, pts, K, syms)
            if vsd_scorer is not None:
                vsd[i] = vsd_scorer.errors(object_id, ends, gt, K, decode_scene_depth(scene_depth[i]),
                                           float(data["diameter"][i]))
    # the contour templates' builds happened inside refine(), once per shape: not refinement time
    seconds = max(seconds - getattr(refiner, "template_seconds", 0.0), 0.0)
    for owner in (refiner, vsd_scorer):  # the classical baseline and VSD own GL renderers
        if owner is not None and hasattr(owner, "close"):
            owner.close()
    return SampleErrors(add, rot, mssd, mspd, scores, data["diameter"].astype(np.float64),
                        data["visib_fract"].astype(np.float64), data["shape_seed"], seconds / max(n, 1), final,
                        vsd, symmetric, vsd_note, trans, add_true_depth, flagged,
                        data["appearance_class"].astype(int) if "appearance_class" in data else None,
                        # what the scores mean: the service's loops and the PyTorch model say; others give none
                        getattr(refiner, "score_kind", ""), kept if cfg.never_worse else None,
                        passes_run if cfg.full_image_passes else None)
