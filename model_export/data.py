"""Sample shards on disk -> torch batches (with photometric augmentation of the target)."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch

from model_export.synth import SHARD_KEYS

# Keys some shard sets carry: BOP and generator-v2 shards hold each object's symmetries (M, 4, 4)
# for the loss.  A dataset mixing sets with and without one fills it in where it is missing.
OPTIONAL_KEYS = ("symmetries",)


def optional_default(key: str, count: int, like: np.ndarray) -> np.ndarray:
    """``count`` samples' value of optional ``key`` for a shard that lacks it, shaped like a
    sample of ``like`` (another shard's column): no symmetry = the identity everywhere."""
    if key == "symmetries":
        return np.broadcast_to(np.eye(4, dtype=like.dtype), (count,) + like.shape[1:]).copy()
    raise KeyError(f"no default for optional shard key {key!r}")


def shard_folders(spec: str | Path) -> list[Path]:
    """``"data/train,data/train-occluded"`` -> the folders, in order (a Path is one folder)."""
    parts = [spec] if isinstance(spec, Path) else [s.strip() for s in str(spec).split(",") if s.strip()]
    if not parts:
        raise ValueError("no shard folder given")
    return [Path(p) for p in parts]


class ShardDataset:
    """All shards of one or more folders held in memory; ``refresh()`` picks up shards written
    since.  Folders are given as a Path or a comma-separated string; samples of all of them are
    drawn uniformly, so a folder's share of the batches is its share of the samples.

    Holding them in RAM is deliberate: a 128^2 sample is ~170 kB, so 50k samples fit in ~8.5 GB,
    and rendering never competes with training for the two cores (shards are pre-generated).
    Each shard stays its own chunk: loading or adding one never copies the others.
    """

    def __init__(self, folder: str | Path, keys: tuple[str, ...] = SHARD_KEYS, max_samples: int | None = None,
                 optional_keys: tuple[str, ...] = OPTIONAL_KEYS) -> None:
        self.folders, self.keys, self.max_samples = shard_folders(folder), keys, max_samples
        self.optional_keys = optional_keys  # loaded when the first shard read has them
        self._loaded: set[str] = set()
        self._chunks: list[dict[str, np.ndarray]] = []
        self._starts = np.zeros(1, dtype=np.int64)  # sample index where each chunk starts, then the total
        self.refresh()

    def refresh(self) -> int:
        new = [p for folder in self.folders for p in sorted(folder.glob("shard_*.npz")) if str(p) not in self._loaded]
        for path in new:
            if self.max_samples is not None and len(self) >= self.max_samples:
                break
            try:
                with np.load(path) as shard:
                    missing = [k for k in self.keys if k not in shard.files and k not in self.optional_keys]
                    if missing:
                        raise KeyError(f"{path} lacks {missing}, which the first shard read has")
                    chunk = {k: shard[k] for k in self.keys if k in shard.files}
                    chunk.update({k: shard[k] for k in self.optional_keys if k in shard.files and k not in chunk})
            except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # half written by a writer that does not rename
                continue
            if self.max_samples is not None:
                chunk = {k: v[: self.max_samples - len(self)] for k, v in chunk.items()}
            self._loaded.add(str(path))
            self._chunks.append(chunk)
            self._fill_optional_keys()
            self._starts = np.append(self._starts, self._starts[-1] + len(chunk["diameter"]))
        return len(self)

    def _fill_optional_keys(self) -> None:
        """Every chunk carries every optional key that any chunk has (the default where absent)."""
        for key in self.optional_keys:
            have = [c for c in self._chunks if key in c]
            if not have:
                continue
            if key not in self.keys:
                self.keys += (key,)
            for chunk in self._chunks:
                if key not in chunk:
                    chunk[key] = optional_default(key, len(chunk["diameter"]), have[0][key])

    def __len__(self) -> int:
        return int(self._starts[-1])

    @property
    def crop_size(self) -> int | None:
        """The side of the samples' crops (None before the first shard is loaded)."""
        return int(self._chunks[0]["target"].shape[1]) if self._chunks else None

    def column(self, key: str) -> np.ndarray:
        """One key of every sample, in load order (a copy)."""
        return np.concatenate([c[key] for c in self._chunks])

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        indices = np.asarray(indices, dtype=np.int64)
        chunk_of = np.searchsorted(self._starts, indices, side="right") - 1
        local = indices - self._starts[chunk_of]
        out = {}
        for k in self.keys:
            a = np.stack([self._chunks[c][k][i] for c, i in zip(chunk_of, local)])
            if k in ("target", "source"):
                out[k] = torch.from_numpy(a).permute(0, 3, 1, 2).float()  # (B, 3, S, S) in [0, 255]
            else:
                out[k] = torch.from_numpy(np.ascontiguousarray(a))
        return out


def augment_target(target: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Photometric jitter of the real crop only (the render is always clean): per-image gain
    and bias, per-channel gain, contrast about the mean, Gaussian noise.  (B, 3, S, S) [0, 255]."""
    b = target.shape[0]
    shape = (b, 1, 1, 1)
    gain = torch.empty(shape).uniform_(0.75, 1.25, generator=generator)
    channel = torch.empty(b, 3, 1, 1).uniform_(0.9, 1.1, generator=generator)
    bias = torch.empty(shape).uniform_(-20, 20, generator=generator)
    contrast = torch.empty(shape).uniform_(0.75, 1.25, generator=generator)
    mean = target.mean(dim=(1, 2, 3), keepdim=True)
    x = (target - mean) * contrast + mean
    x = x * gain * channel + bias
    x = x + torch.randn(target.shape, generator=generator) * torch.empty(shape).uniform_(0, 6, generator=generator)
    return x.clamp(0, 255)
