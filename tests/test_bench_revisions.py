"""scripts/bench_revisions.sh for real, shrunk: two revisions (here the checkout's commit under
two names) checked out in worktrees, each served by its own `gmflow serve`, both measured by this
checkout's `gmflow bench service`; the JSON per revision and round, the table, and no worktree
left behind."""

from __future__ import annotations

import json
import os
import subprocess

from tests.support import REPO_ROOT

SCRIPT = REPO_ROOT / "scripts" / "bench_revisions.sh"
HANG_GUARD_S = 300


def git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, check=True).stdout


def test_two_revisions_are_served_and_measured_alternately(tmp_path):
    head = git("rev-parse", "HEAD").strip()
    worktrees_before = git("worktree", "list", "--porcelain")
    out = tmp_path / "revisions"
    result = subprocess.run(["bash", str(SCRIPT), "HEAD", head, str(out), "1"], capture_output=True, text=True,
                            timeout=HANG_GUARD_S, cwd=REPO_ROOT,
                            env={**os.environ, "LEVELS": "1 2", "SWEEP_DURATION": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    for rev in ("HEAD", head):
        report = json.loads((out / f"{rev}-round1.json").read_text())
        assert [row["concurrency"] for row in report["sweep"]] == [1, 2]
        assert all(row["errors"] == 0 and row["ok"] > 0 for row in report["sweep"])
        assert report["saturation"]["rps"] > 0
        assert f"| 1 | {rev} |" in result.stdout
    assert git("worktree", "list", "--porcelain") == worktrees_before
