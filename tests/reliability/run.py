"""``make reliability``: the test suite's fault tests at production scale, with a report.

    python -m tests.reliability.run [--scale 1.0] [--stages fuzz,overload,...] [--report PATH]

At ``--scale 1`` (about an hour of both cores on a 2-core machine): 10 000 fuzzed malformed
calls; 60 s of 40 closed-loop callers, 4x the default admission (2 workers + queue 8); SIGTERM
under that load, 3 times; a soak of 20 000 mixed calls over the demo objects and large
image-textured BOP meshes; 2 000 calls through Envoy to 3 replicas with one SIGKILLed.  Other
scales multiply the counts and durations (with small floors, so every stage still means
something).  The report goes to docs/results/reliability/long_run.md (+ .json) at scale 1,
under runs/reliability/ otherwise.  Exit 1 if any check fails."""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

from scripts import run_record
from tests.reliability import report, stages

STAGES = ("fuzz", "overload", "sigterm", "soak", "envoy_kill")
COMMITTED_REPORT = run_record.REPO_ROOT / "docs" / "results" / "reliability" / "long_run.md"
SCRATCH_REPORTS = run_record.REPO_ROOT / "runs" / "reliability"


@dataclass(frozen=True)
class Plan:
    """What one run does, from ``--scale``."""

    scale: float
    fuzz_calls: int
    overload_s: float
    overload_callers: int
    sigterm_rounds: int
    soak_calls: int
    soak_warmup_calls: int
    envoy_calls: int
    envoy_replicas: int


def plan_for(scale: float) -> Plan:
    capacity = stages.DEFAULTS.workers + stages.DEFAULTS.queue_size
    return Plan(scale=scale, fuzz_calls=max(round(10_000 * scale), 40), overload_s=max(60.0 * scale, 5.0),
                overload_callers=4 * capacity, sigterm_rounds=max(1, round(3 * scale)),
                soak_calls=max(round(20_000 * scale), 400), soak_warmup_calls=200,
                envoy_calls=max(round(2_000 * scale), 100), envoy_replicas=3)


def default_report(scale: float) -> Path:
    """The committed report for the full run; a scratch one (git-ignored) for any other scale."""
    return COMMITTED_REPORT if scale == 1.0 else SCRATCH_REPORTS / f"scale-{scale:g}.md"


def run_stage(name: str, plan: Plan) -> dict:
    """One stage, timed; a stage that raises is reported as failed with its error."""
    print(f"[reliability] {name} ...", flush=True)
    t0 = time.monotonic()
    try:
        result = {
            "fuzz": lambda: stages.fuzz_stage(plan.fuzz_calls),
            "overload": lambda: stages.overload_stage(plan.overload_s, plan.overload_callers),
            "sigterm": lambda: stages.sigterm_stage(plan.sigterm_rounds, plan.overload_callers),
            "soak": lambda: stages.soak_stage(plan.soak_calls, plan.soak_warmup_calls),
            "envoy_kill": lambda: stages.envoy_kill_stage(plan.envoy_calls, plan.envoy_replicas),
        }[name]()
        outcome = result.as_dict()
    except Exception as exc:  # any: the report must say which stage broke, and how
        traceback.print_exc()
        outcome = {"name": name, "passed": False, "figures": {}, "checks": [], "error": repr(exc)[:500]}
    outcome["seconds"] = round(time.monotonic() - t0, 1)
    print(f"[reliability] {name}: {'passed' if outcome['passed'] else 'FAILED'} in {outcome['seconds']} s", flush=True)
    return outcome


def load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def parse_stages(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = sorted(set(names) - set(STAGES))
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"stages are {', '.join(STAGES)}; got {text!r}")
    return names


def positive_scale(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError("--scale must be positive")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tests.reliability.run", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=positive_scale, default=1.0,
                        help="1.0 = the production figures (about an hour on 2 cores); 0.02 = a few minutes' check")
    parser.add_argument("--stages", type=parse_stages, default=list(STAGES),
                        help=f"comma-separated subset of {','.join(STAGES)} (default: all)")
    parser.add_argument("--report", type=Path, default=None,
                        help="markdown report, JSON beside it (default: docs/results/reliability/long_run.md at "
                             "scale 1, runs/reliability/scale-<s>.md otherwise)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    plan = plan_for(args.scale)
    path = args.report or default_report(args.scale)
    argv_text = sys.argv[1:] if argv is None else argv
    run = run_record.record(run_record.command_line(["python", "-m", "tests.reliability.run", *argv_text]))
    load = {"start": load_average()}
    t0 = time.monotonic()
    results = [run_stage(name, plan) for name in args.stages]
    load["end"] = load_average()
    json_path = report.write(path, run, asdict(plan), results, time.monotonic() - t0, load)
    failed = [r["name"] for r in results if not r["passed"]]
    print(f"[reliability] report: {path} and {json_path.name}; {len(results) - len(failed)} of {len(results)} "
          f"stages passed{': failed ' + ', '.join(failed) if failed else ''}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
