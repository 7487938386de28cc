"""The trainer's shard reader: one or more folders, shards picked up as they are written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model_export.data import ShardDataset, shard_folders
from model_export.synth import SHARD_KEYS, SynthConfig, write_shard


def write_fake_shard(folder: Path, index: int, size: int, first_id: int) -> None:
    """A shard with every key the reader expects; ``shape_seed`` numbers the samples."""
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.zeros((size, 1), np.float32) for k in SHARD_KEYS}
    arrays["target"] = arrays["source"] = np.zeros((size, 4, 4, 3), np.uint8)
    arrays["diameter"] = np.ones(size, np.float32)
    arrays["shape_seed"] = np.arange(first_id, first_id + size, dtype=np.int64)
    np.savez(folder / f"shard_{index:05d}.npz", **arrays)


def test_shard_folders_parses_a_comma_separated_list():
    assert shard_folders("data/a, data/b,") == [Path("data/a"), Path("data/b")]
    assert shard_folders(Path("x,y")) == [Path("x,y")]  # a Path is one folder, commas and all
    with pytest.raises(ValueError, match="no shard folder"):
        shard_folders(" , ")


def test_two_folders_are_read_together_and_refresh_adds_new_shards(tmp_path):
    a, b = tmp_path / "train", tmp_path / "train-occluded"
    write_fake_shard(a, 0, 3, first_id=0)
    write_fake_shard(b, 0, 2, first_id=100)
    data = ShardDataset(f"{a},{b}")
    assert len(data) == 5
    assert sorted(data.column("shape_seed").tolist()) == [0, 1, 2, 100, 101]

    write_fake_shard(b, 1, 2, first_id=200)
    assert data.refresh() == 7
    assert data.refresh() == 7  # a shard is loaded once
    batch = data.batch(np.arange(7))
    assert batch["target"].shape == (7, 3, 4, 4)
    assert sorted(batch["shape_seed"].tolist()) == [0, 1, 2, 100, 101, 200, 201]


def test_same_named_shards_of_two_folders_are_both_loaded(tmp_path):
    """Shards are told apart by path, not file name: every folder starts at shard_00000."""
    write_fake_shard(tmp_path / "a", 0, 1, first_id=1)
    write_fake_shard(tmp_path / "b", 0, 1, first_id=2)
    assert len(ShardDataset(f"{tmp_path / 'a'},{tmp_path / 'b'}")) == 2


def test_max_samples_cuts_inside_a_shard_and_batches_keep_the_order_asked(tmp_path):
    write_fake_shard(tmp_path / "a", 0, 3, first_id=0)
    write_fake_shard(tmp_path / "a", 1, 3, first_id=3)
    data = ShardDataset(tmp_path / "a", max_samples=4)
    assert len(data) == 4
    assert data.column("shape_seed").tolist() == [0, 1, 2, 3]
    assert data.batch(np.array([3, 0, 2, 3]))["shape_seed"].tolist() == [3, 0, 2, 3]


def test_a_half_written_shard_is_skipped_until_it_is_complete(tmp_path):
    folder = tmp_path / "a"
    write_fake_shard(folder, 0, 2, first_id=0)
    write_fake_shard(folder, 1, 2, first_id=2)
    whole = (folder / "shard_00001.npz").read_bytes()
    (folder / "shard_00001.npz").write_bytes(whole[: len(whole) // 2])  # a writer without atomic rename
    data = ShardDataset(folder)
    assert len(data) == 2
    (folder / "shard_00001.npz").write_bytes(whole)
    assert data.refresh() == 4


def test_shards_are_written_atomically(tmp_path):
    """``write_shard`` renames a finished file into place: no ``shard_*.npz`` is ever partial."""
    path = write_shard((SynthConfig(crop_size=32, num_shapes=2), 1, 0, 1, str(tmp_path), False))
    assert Path(path).name == "shard_00000.npz" and len(ShardDataset(tmp_path)) == 1
    assert not list(tmp_path.glob("*.tmp"))
