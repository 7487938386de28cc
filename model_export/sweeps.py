"""``python -m model_export.sweeps``: the paper's robustness sweeps on sets anyone can regenerate.

    python -m model_export.sweeps --model models/gmflow-small --out docs/results/paper \\
        --methods gmflow,classical,init [--extra-model NAME=DIR ...] [--samples-per-point 100]

Three sweeps, each written as ``<out>/<sweep>.png`` (matplotlib), ``<out>/<sweep>.json`` (the
numbers, the sets and the command) and ``<out>/<sweep>.md`` (the numbers as a table):

- ``occlusion`` (the paper's Fig. 5): ADD-0.1d recall at N = 4 per occlusion-ratio bin
  0.1, 0.2, ..., 0.9 (bins +-0.05; occlusion ratio = 1 - visible fraction, border truncation
  included, as BOP's ``visib_fract``).  The set is made for it: a seeded pool from the
  ``synth-v1`` generator (held-out shapes, another seed) with an occluder in every scene and
  visible fractions down to 0.05, then the first ``--samples-per-point`` pool samples of every
  bin, interleaved bin by bin (so that any prefix, e.g. the classical baseline's smaller share,
  stays balanced);
- ``noise`` (Fig. 6a): ADD-0.1d recall at N = 4 for initial rotation noise sigma = 5..30 deg per
  axis (rejected beyond min(3 sigma, 90 deg)), one seeded set per sigma; every set has the same
  seed, so the scenes are the same and only the initial pose differs between sigmas;
- ``iterations`` (Fig. 6b): ADD-0.1d recall on ``synth-v1`` after N = 1..8 iterations.

The ``iterations`` sweep's full evaluation reports (``model_export.evaluate``'s format) land in
``<out>/reports/synth-v1/``; :func:`fill_results` turns them, the sweeps and the
``gmflow bench pipeline`` JSON into the tables of ``docs/results.md`` (``--fill-results`` does
only that).  Sets are generated once under ``--sets`` (resumable shards) and per-method errors
are cached next to them, keyed by the model's files, the set and the settings, so a rerun
re-plots without re-evaluating.

Methods: ``gmflow`` (the ``--model`` folder, ONNX by default, ``--backend torch`` for its
checkpoint), extra learned variants as ``--extra-model NAME=DIR`` (the paper's ablations: the
variant is read from the model's manifest; a missing folder is reported as not trained),
``classical`` (OpenCV DIS flow + PnP, slow: ``--classical-samples`` caps its share of each set)
and ``init`` (the initial poses).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import shlex
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from model_export.evaluation.config import EvalConfig
from model_export.evaluation.loop import SampleErrors, run
from model_export.evaluation.report import VISIBILITY_BINS, summarize
from model_export.synth import FULL_IMAGE_KEYS, SHARD_KEYS, SynthConfig, generate_shards, synth_v1_config
from service.readout import READOUTS

MAIN_LABEL = "GMFlow"  # the --model folder's label in tables and plots
SET_SHARD_SIZE = 50  # small shards: a pool grows in small steps and a shard's images stay ~50 MB
OCCLUSION_SEED = 3031
NOISE_SEED = 4040
OCCLUSION_CENTRES = tuple(round(0.1 * k, 1) for k in range(1, 10))
OCCLUSION_HALF_WIDTH = 0.05
OCCLUSION_MIN_VISIBLE = 0.05
# With an occluder in every scene about 10 % of the samples fall into each occlusion bin
# (measured on 40 samples); the pool starts with 25 % margin and grows to at most 4x.
OCCLUSION_POOL_MARGIN = 1.25
OCCLUSION_POOL_MAX_FACTOR = 4
NOISE_SIGMAS_DEG = (5, 10, 15, 20, 25, 30)
ITERATION_RANGE = tuple(range(1, 9))
SWEEP_ITERATIONS = 4  # the N of the occlusion and noise sweeps (the model's default)
SWEEPS = ("occlusion", "noise", "iterations")
BENCHMARK_NAME = "synth-v1"


# ----------------------------------------------------------------------------- methods


@dataclass(frozen=True)
class MethodSpec:
    """One curve of the plots: an evaluation method with its model and label."""

    label: str
    method: str  # model_export.evaluate method: gmflow | classical | init
    model: str = ""  # exported model folder (gmflow)
    backend: str = "onnx"  # gmflow: onnx | torch
    limit: int = 0  # at most this many samples of each set (0 = all)
    variant: str = ""  # full | no_gmc | no_shape_constraint | no_gmc_no_shape_constraint | baseline
    pose_readout: str = ""  # gmflow: service.readout name ("" = the model manifest's)

    @property
    def slug(self) -> str:
        return re.sub(r"[^a-z0-9]+", "-", self.label.lower()).strip("-")


def model_variant(model_dir: str | Path) -> str:
    """Which of the paper's ablations an exported model is, from its manifest's model config."""
    config = json.loads((Path(model_dir) / "manifest.json").read_text())["model_config"]
    parts = [name for name, on in (("no_gmc", config.get("use_gmc", True)),
                                   ("no_shape_constraint", config.get("shape_constraint", True))) if not on]
    return "_".join(parts) or "full"


def parse_methods(methods: str, model: str, extra_models: Sequence[str], backend: str = "onnx",
                  classical_samples: int = 0, limit: int = 0,
                  pose_readout: str = "") -> tuple[list[MethodSpec], list[dict]]:
    """The methods to run and the ones that cannot (an extra model folder that does not exist).

    ``extra_models`` are ``NAME=DIR`` strings; ``limit`` caps every method, ``classical_samples``
    the classical baseline (the smaller of the two wins); ``pose_readout`` applies to every
    learned model ("" = each manifest's)."""
    cap = lambda n: min(x for x in (n, limit) if x) if (n or limit) else 0
    specs: list[MethodSpec] = []
    missing: list[dict] = []
    for name in [m.strip() for m in methods.split(",") if m.strip()]:
        if name == "gmflow":
            specs.append(MethodSpec(MAIN_LABEL, "gmflow", model, backend, cap(0), model_variant(model), pose_readout))
        elif name == "classical":
            specs.append(MethodSpec("classical (DIS + PnP)", "classical", limit=cap(classical_samples),
                                    variant="baseline"))
        elif name == "init":
            specs.append(MethodSpec("initial pose", "init", limit=cap(0), variant="baseline"))
        else:
            raise ValueError(f"unknown method {name!r} (gmflow, classical, init)")
    for item in extra_models:
        label, sep, folder = item.partition("=")
        if not sep or not label or not folder:
            raise ValueError(f"--extra-model wants NAME=DIR, got {item!r}")
        if not (Path(folder) / "manifest.json").is_file():
            reason = (f"not exported: python -m model_export.export --checkpoint {folder}/checkpoint.pt --out {folder}"
                      if (Path(folder) / "checkpoint.pt").is_file() else "no exported model (not trained)")
            missing.append({"label": label, "model": folder, "reason": reason})
            continue
        specs.append(MethodSpec(label, "gmflow", folder, backend, cap(0), model_variant(folder), pose_readout))
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"method labels must differ: {labels}")
    return specs, missing


# ----------------------------------------------------------------------------- sets


def occlusion_set_config(crop_size: int) -> SynthConfig:
    """``synth-v1``'s generator (held-out shapes, fixed crop scale) with an occluder in every
    scene and visible fractions down to 0.05, so that every occlusion bin fills."""
    return replace(synth_v1_config(), crop_size=crop_size, occluder_prob=1.0, min_visible=OCCLUSION_MIN_VISIBLE)


def noise_set_config(sigma_deg: float, crop_size: int) -> SynthConfig:
    """``synth-v1``'s generator with Euler noise N(0, sigma) per axis, rejected beyond 3 sigma
    (``synth-v1``'s own 15 / 45 deg ratio), capped at 90 deg."""
    return replace(synth_v1_config(), crop_size=crop_size, rot_noise_deg=float(sigma_deg),
                   rot_noise_max_deg=float(min(3 * sigma_deg, 90)))


def _jsonable(value: object) -> object:
    return json.loads(json.dumps(value))


def shard_paths(folder: Path, count: int | None = None) -> list[Path]:
    paths = sorted(folder.glob("shard_*.npz"))
    return paths if count is None else paths[:count]


def ensure_set(folder: Path, cfg: SynthConfig, seed: int, num_samples: int, workers: int,
               shard_size: int = SET_SHARD_SIZE) -> Path:
    """Generate the missing shards of a seeded set (with full images: the classical baseline
    needs them).  A folder made with another generator config, seed or shard size is refused
    rather than mixed; a set can grow (more shards of the same seeds) but never changes."""
    config_path = folder / "config.json"
    if config_path.is_file():
        old = json.loads(config_path.read_text())
        # generator fields added later default to what the older generator did
        old["synth"] = {**_jsonable(asdict(SynthConfig())), **old.get("synth", {})}
        wanted = {"synth": _jsonable(asdict(cfg)), "seed": seed, "shard_size": shard_size, "full_image": True}
        differs = {k: (old.get(k), v) for k, v in wanted.items() if old.get(k) != v}
        if differs:
            raise ValueError(f"{folder} was generated with other settings {differs}: remove it or use another --sets")
    num_shards = math.ceil(num_samples / shard_size)
    if any(not (folder / f"shard_{i:05d}.npz").exists() for i in range(num_shards)):
        generate_shards(folder, cfg, seed, num_samples, shard_size, workers, full_image=True)
    return folder


def read_key(folder: Path, key: str, num_shards: int | None = None) -> np.ndarray:
    """One array of every shard, concatenated in shard order (npz reads only that member)."""
    parts = []
    for path in shard_paths(folder, num_shards):
        with np.load(path) as z:
            parts.append(z[key])
    return np.concatenate(parts)


def occlusion_bin(occlusion: np.ndarray) -> np.ndarray:
    """Index into :data:`OCCLUSION_CENTRES` of each occlusion ratio: bin k holds
    ``[c_k - 0.05, c_k + 0.05)``; ratios outside every bin get -1."""
    edges = np.round(np.append(np.array(OCCLUSION_CENTRES) - OCCLUSION_HALF_WIDTH,
                               OCCLUSION_CENTRES[-1] + OCCLUSION_HALF_WIDTH), 6)
    index = np.digitize(np.asarray(occlusion, dtype=np.float64), edges) - 1
    return np.where((index >= 0) & (index < len(OCCLUSION_CENTRES)), index, -1)


def select_balanced(bins: np.ndarray, num_bins: int, per_bin: int) -> np.ndarray:
    """Indices of the first ``per_bin`` samples of every bin (in sample order), interleaved bin
    by bin: any prefix of the result holds about as many samples of each bin."""
    members = [np.flatnonzero(bins == b)[:per_bin] for b in range(num_bins)]
    order = [m[k] for k in range(per_bin) for m in members if k < len(m)]
    return np.array(order, dtype=np.int64)


def write_subset(pool: Path, indices: np.ndarray, out: Path, num_pool_shards: int,
                 shard_size: int = SET_SHARD_SIZE, provenance: dict | None = None) -> Path:
    """Copy the pool samples ``indices`` (in that order) into shards of their own, images
    included.  Skipped when ``out`` already holds exactly this selection."""
    selection = {"pool": str(pool), "pool_shards": num_pool_shards, "indices": [int(i) for i in indices]}
    config_path = out / "config.json"
    if config_path.is_file() and json.loads(config_path.read_text()).get("selection") == selection:
        return out
    out.mkdir(parents=True, exist_ok=True)
    for stale in shard_paths(out):
        stale.unlink()
    wanted = set(int(i) for i in indices)
    samples: dict[int, dict[str, np.ndarray]] = {}
    offset = 0
    # one pass over the pool, keeping only the selected samples (a few hundred MB of images)
    for path in shard_paths(pool, num_pool_shards):
        with np.load(path) as z:
            count = len(z["diameter"])
            local = [i - offset for i in range(offset, offset + count) if i in wanted]
            if local:
                # the full-image keys the pool has (images; scene depth when it stores it, for VSD)
                arrays = {k: z[k][local] for k in SHARD_KEYS + tuple(k for k in FULL_IMAGE_KEYS if k in z.files)}
                for j, i in enumerate(local):
                    samples[offset + i] = {k: v[j] for k, v in arrays.items()}
        offset += count
    ordered = [samples[int(i)] for i in indices]
    for s, start in enumerate(range(0, len(ordered), shard_size)):
        chunk = ordered[start:start + shard_size]
        np.savez(out / f"shard_{s:05d}.npz", **{k: np.stack([c[k] for c in chunk]) for k in chunk[0]})
    config_path.write_text(json.dumps({**(provenance or {}), "selection": selection}, indent=1))
    return out


def pool_shards_needed(counts: np.ndarray, total: int, per_bin: int, shards: int, max_shards: int,
                       shard_size: int = SET_SHARD_SIZE) -> int:
    """The occlusion pool's next size in shards: unchanged once every bin holds ``per_bin``
    samples or the bound is reached, else grown at the rarest bin's observed rate."""
    if counts.min() >= per_bin or shards >= max_shards:
        return shards
    rate = max(int(counts.min()), 1) / max(total, 1)
    return min(max_shards, shards + max(1, math.ceil((per_bin / rate - total) / shard_size)))


def ensure_occlusion_set(root: Path, crop_size: int, per_bin: int, workers: int) -> Path:
    """The balanced occlusion set ``<root>/occlusion`` drawn from the pool ``<root>/occlusion-pool``.

    The pool grows (whole shards, so every sample keeps its seed) until every bin has
    ``per_bin`` samples or the pool reaches its size bound; bins that stay short are reported
    by their counts in the sweep's JSON."""
    pool = root / "occlusion-pool"
    cfg = occlusion_set_config(crop_size)
    num_bins = len(OCCLUSION_CENTRES)
    shards = math.ceil(per_bin * num_bins * OCCLUSION_POOL_MARGIN / SET_SHARD_SIZE)
    max_shards = OCCLUSION_POOL_MAX_FACTOR * shards
    while True:
        ensure_set(pool, cfg, OCCLUSION_SEED, shards * SET_SHARD_SIZE, workers)
        bins = occlusion_bin(1.0 - read_key(pool, "visib_fract", shards).astype(np.float64))  # as evaluate reads it
        counts = np.bincount(bins[bins >= 0], minlength=num_bins)
        grown = pool_shards_needed(counts, len(bins), per_bin, shards, max_shards)
        if grown == shards:
            break
        shards = grown
    indices = select_balanced(bins, num_bins, per_bin)
    provenance = {"synth": _jsonable(asdict(cfg)), "seed": OCCLUSION_SEED, "per_bin": per_bin,
                  "pool_bin_counts": counts.tolist(), "full_image": True}
    return write_subset(pool, indices, root / "occlusion", shards, provenance=provenance)


def set_description(folder: Path) -> dict:
    config = json.loads((folder / "config.json").read_text())
    info = {"path": str(folder), "samples": int(len(read_key(folder, "diameter")))}
    for key in ("seed", "synth", "per_bin", "pool_bin_counts"):
        if key in config:
            info[key] = config[key]
    if "selection" in config:
        info["pool"] = config["selection"]["pool"]
    return info


# ----------------------------------------------------------------------------- evaluation (cached)


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


def eval_config(spec: MethodSpec, data: Path, iterations: Sequence[int], default_iterations: int,
                threads: int, batch_size: int) -> EvalConfig:
    return EvalConfig(data=str(data), model=spec.model or "models/gmflow-small", method=spec.method,
                      backend=spec.backend, iterations=tuple(iterations), default_iterations=default_iterations,
                      batch_size=batch_size, limit=spec.limit, threads=threads, name=spec.label,
                      pose_readout=spec.pose_readout)


def fingerprint(cfg: EvalConfig, spec: MethodSpec) -> str:
    """What the cached errors depend on: the method, the model's files, the set's config and
    shard count, and the evaluation settings (not threads or batch size)."""
    model = Path(cfg.model)
    weights = ""
    if cfg.method == "gmflow":
        weights = _file_digest(model / "manifest.json") if cfg.backend == "onnx" else \
            _file_digest(Path(cfg.checkpoint or model / "checkpoint.pt"))
    data = Path(cfg.data)
    key = {"method": cfg.method, "backend": cfg.backend if cfg.method == "gmflow" else "", "weights": weights,
           "data": str(data), "data_config": _file_digest(data / "config.json"), "shards": len(shard_paths(data)),
           "iterations": list(cfg.iterations), "default_iterations": cfg.default_iterations, "limit": spec.limit,
           "pose_readout": cfg.pose_readout}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


ERROR_FIELDS = ("add", "rot_deg", "mssd", "mspd", "score", "diameter", "visib", "object_id", "poses")
OPTIONAL_ERROR_FIELDS = ("vsd", "symmetric", "translation_err", "add_true_depth", "flagged_symmetric",
                         "appearance")  # None: no scene depth / symmetries / per-sample flags or appearance
# classes in the set, or a cache written before the error budget existed


def evaluate_cached(spec: MethodSpec, data: Path, iterations: Sequence[int], default_iterations: int,
                    cache_dir: Path, threads: int = 2, batch_size: int = 8,
                    progress: bool = True) -> tuple[SampleErrors, dict]:
    """``model_export.evaluation.loop.run`` + ``report.summarize`` for one method on one set, reusing the
    cached per-sample errors when nothing they depend on changed."""
    cfg = eval_config(spec, data, iterations, default_iterations, threads, batch_size)
    key = fingerprint(cfg, spec)
    cache = cache_dir / f"{data.name}--{spec.slug}--N{max(iterations)}-d{default_iterations}.npz"
    err = None
    if cache.is_file():
        with np.load(cache) as z:
            if str(z["fingerprint"]) == key:
                err = SampleErrors(**{k: z[k] for k in ERROR_FIELDS + OPTIONAL_ERROR_FIELDS if k in z.files},
                                   seconds=float(z["seconds"]))
    if err is None:
        err = run(cfg, progress=progress)
        cache_dir.mkdir(parents=True, exist_ok=True)
        np.savez(cache, fingerprint=np.array(key), seconds=np.array(err.seconds),
                 **{k: getattr(err, k) for k in ERROR_FIELDS + OPTIONAL_ERROR_FIELDS if getattr(err, k) is not None})
    report = summarize(err, cfg)
    report.update(label=spec.label, variant=spec.variant, set=data.name)
    return err, report


def recall_pct(add: np.ndarray, diameter: np.ndarray, threshold: float) -> float | None:
    """ADD recall in percent, ADD < threshold x diameter (None for no samples: JSON null)."""
    return round(100.0 * float(np.mean(add < threshold * diameter)), 2) if len(add) else None


def binned_recall(add: np.ndarray, diameter: np.ndarray, bins: np.ndarray, num_bins: int,
                  threshold: float) -> tuple[list[float | None], list[int]]:
    """Recall and sample count per bin (samples with bin -1 count nowhere; None: empty bin)."""
    recalls, counts = [], []
    for b in range(num_bins):
        sel = bins == b
        recalls.append(recall_pct(add[sel], diameter[sel], threshold))
        counts.append(int(sel.sum()))
    return recalls, counts


# ----------------------------------------------------------------------------- the sweeps


@dataclass
class SweepOptions:
    sets: Path = Path("data/sweeps")
    benchmark: Path = Path("data/synth-v1")
    out: Path = Path("docs/results/paper")
    samples_per_point: int = 100
    crop_size: int = 128
    workers: int = 2
    threads: int = 2
    batch_size: int = 8
    progress: bool = True
    command: str = ""

    @property
    def cache(self) -> Path:
        return self.sets / "cache"


def _series(spec: MethodSpec) -> dict:
    return {"label": spec.label, "method": spec.method, "variant": spec.variant, "model": spec.model,
            "backend": spec.backend if spec.method == "gmflow" else "", "limit": spec.limit}


def sweep_occlusion(specs: Sequence[MethodSpec], opts: SweepOptions, folder: Path | None = None) -> dict:
    """Recall per occlusion bin at N = 4 on the balanced occlusion set (``folder``: another set)."""
    folder = folder or ensure_occlusion_set(opts.sets, opts.crop_size, opts.samples_per_point, opts.workers)
    n = SWEEP_ITERATIONS
    series = []
    for spec in specs:
        err, _ = evaluate_cached(spec, folder, (n,), n, opts.cache, opts.threads, opts.batch_size, opts.progress)
        bins = occlusion_bin(1.0 - err.visib)
        entry = _series(spec) | {"recall": {}}
        for thr, name in ((0.1, "0.1d"), (0.05, "0.05d")):
            recalls, counts = binned_recall(err.add[:, n], err.diameter, bins, len(OCCLUSION_CENTRES), thr)
            entry["recall"][f"{name}@N={n}"] = recalls
        entry["count"] = counts
        series.append(entry)
    return {"sweep": "occlusion", "title": "ADD-0.1d recall vs occlusion ratio (paper Fig. 5)",
            "x_label": "occlusion ratio (1 - visible fraction, bins of +-0.05)", "x": list(OCCLUSION_CENTRES),
            "plot": f"0.1d@N={n}", "iterations": n, "sets": [set_description(folder)], "series": series}


def sweep_noise(specs: Sequence[MethodSpec], opts: SweepOptions, sigmas: Sequence[int] = NOISE_SIGMAS_DEG,
                folders: Sequence[Path] | None = None) -> dict:
    """Recall at N = 4 (and N = 8, for the ablation table) per rotation-noise sigma; ``folders``
    (one per sigma) replace the generated sets."""
    n = SWEEP_ITERATIONS
    folders = folders or [ensure_set(opts.sets / f"noise-{s}", noise_set_config(s, opts.crop_size), NOISE_SEED,
                                     opts.samples_per_point, opts.workers) for s in sigmas]
    series = []
    for spec in specs:
        entry = _series(spec) | {"recall": {}, "count": []}
        for folder in folders:
            err, _ = evaluate_cached(spec, folder, (n, 8), n, opts.cache, opts.threads, opts.batch_size, opts.progress)
            for k in (n, 8):
                for thr, name in ((0.1, "0.1d"), (0.05, "0.05d")):
                    entry["recall"].setdefault(f"{name}@N={k}", []).append(recall_pct(err.add[:, k], err.diameter, thr))
            entry["count"].append(int(len(err.diameter)))
        series.append(entry)
    return {"sweep": "noise", "title": "ADD-0.1d recall vs initial rotation noise (paper Fig. 6a)",
            "x_label": "rotation noise sigma per Euler axis (deg)", "x": list(sigmas), "plot": f"0.1d@N={n}",
            "iterations": n, "sets": [set_description(f) for f in folders], "series": series}


def sweep_iterations(specs: Sequence[MethodSpec], opts: SweepOptions) -> dict:
    """Recall after N = 1..8 on ``synth-v1``; also writes each method's full evaluation report
    (at the default N = 4, and at N = 8 for learned methods, for the BOP table)."""
    series = []
    reports = opts.out / "reports"
    for spec in specs:
        err, report = evaluate_cached(spec, opts.benchmark, ITERATION_RANGE, SWEEP_ITERATIONS, opts.cache,
                                      opts.threads, opts.batch_size, opts.progress)
        report["command"] = opts.command
        _write_json(reports / BENCHMARK_NAME / f"{spec.slug}.json", report)
        if spec.method == "gmflow":  # BOP metrics at N = 8 too (summarize computes them at the default N)
            _, report8 = evaluate_cached(spec, opts.benchmark, (8,), 8, opts.cache, opts.threads, opts.batch_size,
                                         opts.progress)
            report8["command"] = opts.command
            _write_json(reports / f"{BENCHMARK_NAME}-N8" / f"{spec.slug}.json", report8)
        entry = _series(spec) | {"recall": {}, "count": [int(len(err.diameter))] * len(ITERATION_RANGE)}
        for thr, name in ((0.1, "0.1d"), (0.05, "0.05d")):
            entry["recall"][name] = [recall_pct(err.add[:, k], err.diameter, thr) for k in ITERATION_RANGE]
        series.append(entry)
    return {"sweep": "iterations", "title": "ADD-0.1d recall vs iterations on synth-v1 (paper Fig. 6b)",
            "x_label": "iterations N", "x": list(ITERATION_RANGE), "plot": "0.1d", "iterations": None,
            "sets": [set_description(opts.benchmark)], "series": series}


# ----------------------------------------------------------------------------- writers


def _write_json(path: Path, value: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=1) + "\n")


def _fmt(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:.{digits}f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def sweep_markdown(result: dict) -> str:
    """The sweep as a table: one row per method (ADD-0.1d and -0.05d recall, %), counts below."""
    x = result["x"]
    header = [result["x_label"]] + [str(v) for v in x]
    rows = []
    for s in result["series"]:
        for key, values in s["recall"].items():
            rows.append([f"{s['label']} ADD-{key}"] + [_fmt(v) for v in values])
    for s in result["series"]:
        rows.append([f"samples ({s['label']})"] + [str(c) for c in s["count"]])
    lines = [f"### {result['title']}", "", markdown_table(header, rows), ""]
    for m in result.get("missing", []):
        lines.append(f"Not run: {m['label']} ({m['model']}: {m['reason']}).")
    if result.get("command"):
        lines += ["", f"Command: `{result['command']}`"]
    return "\n".join(lines) + "\n"


def plot_sweep(result: dict, path: Path) -> Path:
    """One line per method of the sweep's plotted recall (%), with the sample count per point
    of the first method under the x ticks when the counts vary."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=150)
    markers = "osD^v<>ph*"
    for i, s in enumerate(result["series"]):
        values = np.array(s["recall"][result["plot"]], dtype=np.float64)
        label = f"{s['label']} (n ≤ {max(s['count'], default=0)} per point)"
        ax.plot(result["x"], values, marker=markers[i % len(markers)], label=label,
                linestyle="--" if s["variant"] == "baseline" else "-")
    counts = result["series"][0]["count"] if result["series"] else []
    if counts and len(set(counts)) > 1:
        ax.set_xticks(result["x"], [f"{x}\n({c})" for x, c in zip(result["x"], counts)], fontsize=7)
        ax.set_xlabel(result["x_label"] + "\n(samples per point)", fontsize=8)
    else:
        ax.set_xticks(result["x"])
        ax.set_xlabel(result["x_label"], fontsize=8)
    metric, _, n = result["plot"].partition("@")
    ax.set_ylabel(f"ADD-{metric} recall (%)" + (f", {n}" if n else ""), fontsize=8)
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.set_title(result["title"], fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_sweep(result: dict, out: Path) -> None:
    name = result["sweep"]
    _write_json(out / f"{name}.json", result)
    (out / f"{name}.md").write_text(sweep_markdown(result))
    plot_sweep(result, out / f"{name}.png")


# ----------------------------------------------------------------------------- docs/results.md tables


ABLATION_ROWS = (("A0", "GMFlow (full)", "full"), ("B0", "A0 → no Global Motion Capture", "no_gmc"),
                 ("C0", "A0 → no shape constraint on the flow", "no_shape_constraint"))


def load_reports(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))] if folder.is_dir() else []


def _method_order(report: dict) -> tuple[int, str]:
    rank = {"init": 0, "classical": 1}.get(report["config"]["method"], 2)
    variant_rank = {"no_gmc": 0, "no_shape_constraint": 1, "no_gmc_no_shape_constraint": 2, "full": 3}
    return rank, f"{variant_rank.get(report.get('variant', ''), 4)}{report.get('label', report['name'])}"


def table_add(reports: Sequence[dict]) -> str:
    """Tab. I: ADD-0.1d recall (%) by visibility bin (rows) and method x N (columns)."""
    columns = []
    for r in sorted(reports, key=_method_order):
        label = r.get("label", r["name"])
        if r["config"]["method"] == "init":
            columns.append((label, r, "init"))
        else:
            columns += [(f"{label} (N=4)", r, "N=4"), (f"{label} (N=8)", r, "N=8")]
    header = ["visible fraction"] + [c[0] for c in columns]
    pretty = {"visib>=0.7": "≥ 0.7", "visib 0.4-0.7": "0.4–0.7", "visib<0.4": "< 0.4"}
    bins = [("all", "all")] + [(pretty.get(name, name), name) for name, _, _ in VISIBILITY_BINS]
    rows = []
    for title, key in bins:
        rows.append([title] + [_fmt(r["add_recall_pct"][f"ADD-0.1d {key}"].get(col)) for _, r, col in columns])
    rows.append(["mean over objects"] + [_fmt(r["add01_recall_per_object_mean_pct"].get(col)) for _, r, col in columns])
    rows.append(["samples"] + [str(r["samples"]) for _, r, _ in columns])
    return markdown_table(header, rows)


def table_bop(reports: Sequence[dict], reports_n8: Sequence[dict]) -> str:
    """Tab. II: BOP average recalls (0-1) at N = 4 (and N = 8 for learned methods). "Avg." is
    BOP's mean of the three; a set without scene depth has no VSD, and then no "Avg."."""
    rows = []

    def add_row(label: str, bop: dict) -> None:
        mssd, mspd, vsd = bop["AR_MSSD"] / 100, bop["AR_MSPD"] / 100, bop.get("AR_VSD")
        if vsd is None:
            rows.append([label, "n/a", f"{mspd:.3f}", "n/a", f"{mssd:.3f}"])
        else:
            rows.append([label, f"{bop['AR'] / 100:.3f}", f"{mspd:.3f}", f"{vsd / 100:.3f}", f"{mssd:.3f}"])

    ordered = sorted(reports, key=_method_order)
    by_label_n8 = {r.get("label"): r for r in reports_n8}
    for r in ordered:
        label = r.get("label", r["name"])
        if r["config"]["method"] == "init":
            add_row(label, r["bop"]["init"])
            continue
        add_row(f"{label} (N={r['config']['default_iterations']})", r["bop"][f"N={r['config']['default_iterations']}"])
        if label in by_label_n8:
            add_row(f"{label} (N=8)", by_label_n8[label]["bop"]["N=8"])
    return markdown_table(["method", "Avg.", "AR_MSPD", "AR_VSD", "AR_MSSD"], rows)


def table_ablation(reports: Sequence[dict], noise: dict | None) -> str:
    """Tab. III: ADD recall (%) at 0.05 d and 0.1 d of the full model and its ablations at
    N = 8, plus the paper's other rows that our data can reproduce.  Every learned model of a
    variant gets a row: the ``--model`` one (labelled "GMFlow") first, then extra ones (e.g. a
    fine-tune control next to fine-tuned ablations) as A0', A0'', ... with their labels."""
    learned = [r for r in reports if r["config"]["method"] == "gmflow"]
    learned.sort(key=lambda r: (r.get("label", r["name"]) != MAIN_LABEL, r.get("label", r["name"])))
    init = next((r for r in reports if r["config"]["method"] == "init"), None)
    rows = []
    cell = lambda r, thr, col: _fmt(r["add_recall_pct"][f"ADD-{thr}d all"].get(col))
    for row_id, title, variant in ABLATION_ROWS:
        matching = [r for r in learned if r.get("variant") == variant]
        if not matching:
            rows.append([row_id, title, "not trained", "not trained"])
        for k, r in enumerate(matching):
            label = r.get("label", r["name"])
            rows.append([row_id + "′" * k, title if label == MAIN_LABEL else f"{title}: {label}",
                         cell(r, 0.05, "N=8"), cell(r, 0.1, "N=8")])
    full = next((r for r in learned if r.get("variant") == "full"), None)
    if init:
        rows.append(["D0", "initial poses, no refinement", cell(init, 0.05, "init"), cell(init, 0.1, "init")])
    full_series = next((s for s in (noise or {}).get("series", []) if s["label"] == MAIN_LABEL), None)
    if full_series and 25 in noise["x"]:
        i = noise["x"].index(25)
        rows.append(["D2", "A0: initial rotation noise sigma 25° (noise sweep set)",
                     _fmt(full_series["recall"]["0.05d@N=8"][i]), _fmt(full_series["recall"]["0.1d@N=8"][i])])
    if full:
        rows.append(["E0", "A0: iterations 8 → 4", cell(full, 0.05, "N=4"), cell(full, 0.1, "N=4")])
    return markdown_table(["row", "method", "ADD-0.05d", "ADD-0.1d"], rows)


def table_runtime(bench: dict | None, reports: Sequence[dict]) -> str:
    """Tab. IV: milliseconds per single-object refinement.  GMFlow from ``gmflow bench
    pipeline`` (end to end: decode, crop, render, encode, N steps, projections; batch 1); the
    classical baseline from its evaluation (its own crops and renders each iteration)."""
    header, cells = ["method"], ["time (ms)"]
    for r in reports:
        if r["config"]["method"] == "classical":
            header.append(f"{r.get('label', r['name'])} (≤ 8 it.)")
            cells.append(_fmt(1e3 * r["seconds_per_refinement"], 0))
    lines = []
    if bench:
        for runtime, name in (("pytorch", "GMFlow eager PyTorch"), ("onnxruntime", "GMFlow ONNX Runtime")):
            for n in (4, 8):
                row = bench["stages"].get(f"end_to_end_N{n}", {}).get(runtime)
                if row:
                    header.append(f"{name} (N={n})")
                    cells.append(_fmt(row["median_ms"]))
        stage_rows = []
        for key, row in bench["stages"].items():
            ort_row, pt_row = row.get("onnxruntime", row.get("shared")), row.get("pytorch", row.get("shared"))
            label = {"decode": "decode (PNG)", "decode_jpeg": "decode (JPEG q95)"}.get(key, key)
            stage_rows.append([label.replace("end_to_end_N", "end to end, N="), _fmt(ort_row["median_ms"], 2),
                               _fmt(ort_row["p90_ms"], 2), _fmt(pt_row["median_ms"], 2), _fmt(pt_row["p90_ms"], 2)])
        lines += ["", f"Per stage ({bench['model']}, {bench['input_size']}x{bench['input_size']} crop, batch 1, "
                      f"{bench['threads']} threads, {bench['cpu']}; medians and p90 of {bench['repeats']} runs):", "",
                  markdown_table(["stage", "ORT median", "ORT p90", "eager median", "eager p90"], stage_rows)]
    else:
        lines += ["", "_GMFlow timings missing: run `gmflow bench pipeline --json docs/results/bench/bench_pipeline.json`._"]
    return markdown_table(header, [cells]) + "\n" + "\n".join(lines)


def replace_block(text: str, name: str, content: str) -> str:
    """Put ``content`` between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``."""
    start, end = f"<!-- table:{name} -->", f"<!-- /table:{name} -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise ValueError(f"no {start} ... {end} block in the results file")
    return pattern.sub(lambda _: f"{start}\n\n{content.strip()}\n\n{end}", text)


def fill_results(out: Path, results_md: Path | None, bench_json: Path | None = None) -> dict[str, str]:
    """Write ``<out>/tab1.md`` .. ``tab4.md`` and ``commands.md`` from the reports and sweeps
    under ``out`` (and the pipeline benchmark JSON), and fill the matching blocks of
    ``results_md``.  Returns the tables by name."""
    reports = load_reports(out / "reports" / BENCHMARK_NAME)
    reports_n8 = load_reports(out / "reports" / f"{BENCHMARK_NAME}-N8")
    sweeps = {name: json.loads((out / f"{name}.json").read_text())
              for name in SWEEPS if (out / f"{name}.json").is_file()}
    bench_path = bench_json or out / "bench_pipeline.json"
    bench = json.loads(bench_path.read_text()) if bench_path.is_file() else None
    pending = "_Not measured yet: run the commands below._"
    tables = {
        "tab1": table_add(reports) if reports else pending,
        "tab2": table_bop(reports, reports_n8) if reports else pending,
        "tab3": table_ablation(reports, sweeps.get("noise")) if reports else pending,
        "tab4": table_runtime(bench, reports),
    }
    for name in SWEEPS:
        tables[name] = sweep_markdown(sweeps[name]) if name in sweeps else pending
    commands = sorted({r.get("command", "") for r in reports} | {s.get("command", "") for s in sweeps.values()} - {""})
    figure = out / "qualitative.json"
    if figure.is_file() and json.loads(figure.read_text()).get("command"):
        commands.append(json.loads(figure.read_text())["command"])
    if bench:
        commands.append(f"gmflow bench pipeline --model {bench['model_dir']} --threads {bench['threads']} "
                        f"--json {bench_path}")
    tables["commands"] = "```sh\n" + "\n".join(commands) + "\n```" if commands else "_Not run yet._"
    for name, content in tables.items():
        (out / f"{name}.md").write_text(content.strip() + "\n")
    if results_md is not None:
        text = results_md.read_text()
        for name, content in tables.items():
            text = replace_block(text, name, content)
        results_md.write_text(text)
    return tables


# ----------------------------------------------------------------------------- CLI


def run_sweeps(specs: Sequence[MethodSpec], missing: Sequence[dict], opts: SweepOptions,
               names: Sequence[str] = SWEEPS) -> dict[str, dict]:
    functions = {"occlusion": sweep_occlusion, "noise": sweep_noise, "iterations": sweep_iterations}
    results = {}
    for name in names:
        result = functions[name](specs, opts)
        result["missing"] = list(missing)
        result["command"] = opts.command
        write_sweep(result, opts.out)
        results[name] = result
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_export.sweeps", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="models/gmflow-small", help="the GMFlow model folder (ONNX export)")
    parser.add_argument("--out", type=Path, default=Path("docs/results/paper"), help="plots, tables and reports")
    parser.add_argument("--methods", default="gmflow,classical,init", help="comma-separated: gmflow, classical, init")
    parser.add_argument("--extra-model", action="append", default=[], metavar="NAME=DIR",
                        help="another learned variant (e.g. 'no GMC (B0)=models/gmflow-small-nogmc'); repeatable")
    parser.add_argument("--backend", choices=["onnx", "torch"], default="onnx", help="for the learned models")
    parser.add_argument("--pose-readout", choices=("",) + READOUTS, default="", metavar="READOUT",
                        help="readout of every learned model (onnx; default: each manifest's): the ablations "
                             "ship the head's, so compare them like for like with 'head'")
    parser.add_argument("--sweeps", default=",".join(SWEEPS), help="comma-separated subset of " + ", ".join(SWEEPS))
    parser.add_argument("--samples-per-point", type=int, default=100,
                        help="occlusion: samples per bin; noise: samples per sigma")
    parser.add_argument("--classical-samples", type=int, default=100,
                        help="the classical baseline runs on at most this many samples of each set (0 = all)")
    parser.add_argument("--limit", type=int, default=0, help="every method on at most this many samples per set")
    parser.add_argument("--data", type=Path, default=Path("data/synth-v1"), help="the synth-v1 benchmark folder")
    parser.add_argument("--sets", type=Path, default=Path("data/sweeps"), help="where the sweep sets are generated")
    parser.add_argument("--workers", type=int, default=2, help="set generation processes")
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime / torch threads")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--results-md", type=Path, default=Path("docs/results.md"),
                        help="the file whose tables are filled")
    parser.add_argument("--bench-json", type=Path, default=None,
                        help="gmflow bench pipeline JSON (default <out>/bench_pipeline.json)")
    parser.add_argument("--fill-results", action="store_true", help="only fill the tables from what --out holds")
    parser.add_argument("--no-fill", action="store_true", help="do not touch --results-md after the sweeps")
    args = parser.parse_args(argv)
    if not args.fill_results:
        specs, missing = parse_methods(args.methods, args.model, args.extra_model, args.backend,
                                       args.classical_samples, args.limit, args.pose_readout)
        crop = int(json.loads((Path(args.model) / "manifest.json").read_text())["input_size"]) \
            if (Path(args.model) / "manifest.json").is_file() else 128
        command = "python -m model_export.sweeps " + shlex.join(argv if argv is not None else sys.argv[1:])
        opts = SweepOptions(sets=args.sets, benchmark=args.data, out=args.out, samples_per_point=args.samples_per_point,
                            crop_size=crop, workers=args.workers, threads=args.threads, batch_size=args.batch_size,
                            command=command)
        names = [n.strip() for n in args.sweeps.split(",") if n.strip()]
        unknown = set(names) - set(SWEEPS)
        if unknown:
            parser.error(f"unknown sweeps {sorted(unknown)}")
        for name, result in run_sweeps(specs, missing, opts, names).items():
            print(sweep_markdown(result))
            print(f"wrote {args.out / name}.png/.json/.md")
    if args.fill_results or not args.no_fill:
        fill_results(args.out, args.results_md if args.results_md.is_file() else None, args.bench_json)
        print(f"filled the tables of {args.results_md} (copies in {args.out}/tab*.md)")


if __name__ == "__main__":
    main()
