"""A benchmark's shards (``shard_*.npz``, written by ``gmflow synth`` or ``gmflow bop``): the keys
evaluation reads, the concatenated per-sample arrays, and the large ones read one shard at a time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model_export.synth import SCENE_DEPTH_KEY

EVAL_KEYS = ("target", "source", "source_depth", "K_crop", "K", "pose_init", "pose_gt", "points", "diameter",
             "visib_fract", "shape_seed")
OPTIONAL_EVAL_KEYS = ("symmetries", "bop_obj_id", "symmetric", "appearance_class", "generator")  # loaded when the first
# shard has them; the scene depth and the full images are read one shard at a time (ShardArrays)


def load_benchmark(folder: str | Path, limit: int = 0) -> dict[str, np.ndarray]:
    """Every shard of the folder, concatenated in shard order (only the keys evaluation needs)."""
    shards = sorted(Path(folder).glob("shard_*.npz"))
    if not shards:
        raise FileNotFoundError(f"no shard_*.npz in {folder} (python -m model_export.synth --split synth-v1 --out {folder})")
    with np.load(shards[0]) as z:
        keys = EVAL_KEYS + tuple(k for k in OPTIONAL_EVAL_KEYS if k in z.files)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for path in shards:
        with np.load(path) as z:
            for k in keys:
                parts[k].append(z[k])
    data = {k: np.concatenate(v) for k, v in parts.items()}
    if limit:
        data = {k: v[:limit] for k, v in data.items()}
    # the full images and the scene depth are large: ShardArrays reads them one shard at a time
    data["_shards"] = np.array([str(p) for p in shards])
    return data


class ShardArrays:
    """One per-sample array of a benchmark's shards that is too large to keep for every sample
    (the full camera ``image``, ~550 MB for synth-v1; the ``scene_depth``, ~370 MB), by global
    sample index, one shard in memory at a time."""

    def __init__(self, user: str, key: str = "image") -> None:
        self.user = user  # who needs them, for the error message
        self.key = key
        self._locations: list[tuple[str, int]] = []  # global sample index -> (shard path, index in shard)
        self._loaded: tuple[str, np.ndarray] | None = None

    def attach(self, data: dict[str, np.ndarray]) -> None:
        self._locations = []
        for path in data["_shards"]:
            with np.load(str(path)) as shard:
                if self.key not in shard.files:
                    raise ValueError(f"{path} has no full-image data {self.key!r}: {self.user} needs shards written "
                                     "with full images (python -m model_export.synth --split synth-v1)")
                count = len(shard["diameter"])
            self._locations += [(str(path), i) for i in range(count)]

    def __getitem__(self, index: int) -> np.ndarray:
        if not self._locations:
            raise RuntimeError("call attach(data) first")
        path, local = self._locations[index]
        if self._loaded is None or self._loaded[0] != path:
            with np.load(path) as shard:
                self._loaded = (path, shard[self.key])
        return self._loaded[1][local]


def has_scene_depth(data: dict[str, np.ndarray]) -> bool:
    """Whether the benchmark's shards store the scene depth (VSD needs it), from the first one."""
    with np.load(str(data["_shards"][0])) as shard:
        return SCENE_DEPTH_KEY in shard.files


def shard_symmetries(padded: np.ndarray) -> list[np.ndarray]:
    """A BOP shard's (M, 4, 4) training symmetries, identity padding removed (identity first)."""
    unique = np.unique(np.round(padded.astype(np.float64), 6), axis=0)
    rest = [t for t in unique if not np.allclose(t, np.eye(4))]
    return [np.eye(4)] + rest
