"""What a committed result says about the run that produced it: when, from which commit, on which
machine, by which command; and the writer of its two files (JSON for tools, markdown for people).

Used by ``scripts/image_check.py`` (the container image's test) and ``tests/reliability/run.py``
(the long reliability run)."""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

from service.bench_ratio import cpu_name

REPO_ROOT = Path(__file__).resolve().parent.parent


def memory_gib() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return 0.0


def os_name() -> str:
    try:
        return platform.freedesktop_os_release().get("PRETTY_NAME", platform.system())
    except OSError:
        return platform.system()


def machine() -> dict:
    """The hardware and system a figure was measured on (what decides whether it carries over)."""
    return {"cpu": cpu_name(), "cores": os.cpu_count() or 0, "memory_gib": memory_gib(), "os": os_name(),
            "kernel": platform.release(), "python": platform.python_version()}


def commit(root: Path = REPO_ROOT) -> str:
    """HEAD's hash, with ``+changes`` when tracked files differ from it (the figures are then of
    uncommitted code)."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=30)

    head = git("rev-parse", "--short=12", "HEAD")
    if head.returncode != 0:
        return "unknown"
    dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    return head.stdout.strip() + ("+changes" if dirty else "")


def command_line(argv: list[str] | None = None) -> str:
    """The command that ran, as it would be typed (``python -m`` form for a module)."""
    argv = sys.argv if argv is None else argv
    return shlex.join(argv)


def record(command: str) -> dict:
    """The header every committed result carries."""
    return {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "commit": commit(),
            "machine": machine(), "command": command}


def machine_line(info: dict) -> str:
    return (f"{info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB; {info['os']}, "
            f"Linux {info['kernel']}, Python {info['python']}")


def header_markdown(title: str, run: dict) -> list[str]:
    return [f"# {title}", "", f"- **Date:** {run['date']}", f"- **Commit:** `{run['commit']}`",
            f"- **Machine:** {machine_line(run['machine'])}", f"- **Command:** `{run['command']}`", ""]


def write_result(markdown_path: Path, markdown: str, data: dict) -> Path:
    """Write ``markdown`` and, beside it with the suffix ``.json``, ``data``; returns the JSON path."""
    markdown_path.parent.mkdir(parents=True, exist_ok=True)
    markdown_path.write_text(markdown if markdown.endswith("\n") else markdown + "\n")
    json_path = markdown_path.with_suffix(".json")
    json_path.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
    return json_path
