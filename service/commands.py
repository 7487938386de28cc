"""Subcommands that other installed packages add to ``gmflow``, through entry points.

The runtime defines the command line's own commands (serve, refine, demo, loadtest, bench
service) and knows nothing of the training side: the training package declares its commands
in its metadata (``pyproject.toml``), under two entry-point groups, and ``gmflow`` discovers
them when it builds its parser:

- ``gmflow.commands``: top-level commands (``gmflow train``, ``gmflow eval``, ...);
- ``gmflow.bench``: benchmarks under ``gmflow bench`` (``gmflow bench pipeline``).

Each entry point names a :class:`Command` object; loading it must stay cheap (it happens for
every ``gmflow`` invocation), so a command imports what it runs only in :meth:`Command.run`.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Protocol

COMMANDS_GROUP = "gmflow.commands"
BENCH_GROUP = "gmflow.bench"
TRAINING_EXTRA = "pip install -e '.[train]'"  # what installs the packages that register commands


class Command(Protocol):
    """What an entry point of either group loads."""

    def add_parser(self, subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
        """Adds the command's parser to ``subparsers`` under ``name`` and returns it.  A parser
        with a ``rest`` argument (``nargs=argparse.REMAINDER``) gets every argument after the
        command's name, flags included: the command then parses them itself."""

    def run(self, args: argparse.Namespace) -> int:
        """Runs the command on the parsed arguments; returns the exit status."""


@dataclass(frozen=True)
class Unavailable:
    """A registered command whose package does not load here (a runtime-only install): it is
    listed, and running it says what to install."""

    error: str

    def add_parser(self, subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
        parser = subparsers.add_parser(name, help=f"not installed ({TRAINING_EXTRA})", add_help=False)
        parser.add_argument("rest", nargs=argparse.REMAINDER)
        return parser

    def run(self, args: argparse.Namespace) -> int:
        print(f"this command needs the training extra ({TRAINING_EXTRA}): {self.error}", file=sys.stderr)
        return 2


def registered(group: str) -> dict[str, Command]:
    """The commands registered under ``group``, by name, in the order the metadata lists them."""
    commands: dict[str, Command] = {}
    for point in entry_points(group=group):
        try:
            commands[point.name] = point.load()
        except ImportError as exc:
            commands[point.name] = Unavailable(str(exc))
    return commands
