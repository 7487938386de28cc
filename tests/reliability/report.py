"""The long run's report: every stage's checks (value against bound) and figures, with the run's
date, commit, machine and command (scripts/run_record.py), as markdown and JSON."""

from __future__ import annotations

import json
from pathlib import Path

from scripts import run_record

TITLE = "Reliability at production scale"


def cell(value: object) -> str:
    text = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
    return text.replace("|", "/")


def summary_table(stages: list[dict]) -> list[str]:
    lines = ["| stage | check | value | bound | result |", "| --- | --- | --- | --- | --- |"]
    for stage in stages:
        checks = stage["checks"] or [{"what": "ran", "value": stage.get("error", ""), "bound": "no error",
                                      "passed": False}]
        for c in checks:
            lines.append(f"| {stage['name']} | {cell(c['what'])} | {cell(c['value'])} | {cell(c['bound'])} | "
                         f"{'pass' if c['passed'] else '**FAIL**'} |")
    return lines


def stage_section(stage: dict) -> list[str]:
    lines = [f"## {stage['name']} ({'passed' if stage['passed'] else 'FAILED'}, {stage['seconds']} s)", ""]
    if stage.get("error"):
        lines += [f"Error: `{stage['error']}`", ""]
    lines += [f"- **{key}:** {cell(value)}" for key, value in stage["figures"].items()]
    return lines + [""]


def markdown(run: dict, plan: dict, stages: list[dict], took_s: float, load: dict) -> str:
    passed = sum(s["passed"] for s in stages)
    lines = run_record.header_markdown(TITLE, run)
    lines += [f"- **Scale:** {plan['scale']} (1.0 = 10 000 fuzzed calls, 60 s at 4x admission, 20 000 soak calls)",
              f"- **Took:** {took_s / 60:.1f} min; load average {load['start']} at the start, {load['end']} at the end",
              f"- **Stages:** {passed} of {len(stages)} passed", "",
              "Every stage runs real `gmflow serve` subprocesses with the shipped model and the default admission "
              "(2 workers, queue 8); `tests/reliability/stages.py` says what each does.", ""]
    lines += summary_table(stages) + [""]
    for stage in stages:
        lines += stage_section(stage)
    return "\n".join(lines)


def write(path: Path, run: dict, plan: dict, stages: list[dict], took_s: float, load: dict) -> Path:
    """The markdown at ``path`` and the JSON beside it; returns the JSON path."""
    data = {"run": run, "plan": plan, "took_s": round(took_s, 1), "load_average": load, "stages": stages,
            "passed": all(s["passed"] for s in stages)}
    return run_record.write_result(path, markdown(run, plan, stages, took_s, load), data)
