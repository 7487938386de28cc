"""The tracked tree stays small enough to clone quickly and to send as a build context: at most
64 MiB, measured as `git ls-files -z | du -bc --files0-from=- | tail -1` does (the sizes of the
tracked files in the working tree)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
LIMIT_BYTES = 64 * 1024 * 1024


def tracked_sizes() -> dict[str, int]:
    if not (REPO_ROOT / ".git").exists():
        pytest.skip(f"{REPO_ROOT} is not a git checkout (no .git): the tracked tree cannot be listed")
    listing = subprocess.run(["git", "ls-files", "-z"], cwd=REPO_ROOT, capture_output=True, check=True).stdout
    paths = [p for p in listing.decode().split("\0") if p]
    return {p: (REPO_ROOT / p).lstat().st_size for p in paths if (REPO_ROOT / p).is_file()}


def test_tracked_tree_is_at_most_64_mib() -> None:
    sizes = tracked_sizes()
    total = sum(sizes.values())
    largest = sorted(sizes.items(), key=lambda item: -item[1])[:8]
    assert total <= LIMIT_BYTES, (
        f"the tracked tree is {total} bytes, over {LIMIT_BYTES} (64 MiB); largest files: {largest}. "
        "Keep big artefacts out of git or compact (models/ablations/README.md: fp16 checkpoints, graphs exported on demand)")
