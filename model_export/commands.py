"""The ``gmflow`` subcommands of the training side, registered as entry points in
``pyproject.toml`` (groups ``gmflow.commands`` and ``gmflow.bench``, see :mod:`service.commands`).

Loading this module imports nothing heavy: each command imports its module (torch, onnx,
shapely, ...) only when it runs, so ``gmflow --help`` and the serving commands stay fast, and a
missing training dependency is reported as such.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from dataclasses import dataclass

from service.commands import TRAINING_EXTRA


def _needs_training_extra(exc: ImportError) -> int:
    print(f"this command needs the training extra ({TRAINING_EXTRA}): {exc}", file=sys.stderr)
    return 2


@dataclass(frozen=True)
class ModuleCommand:
    """A training-side module run as ``gmflow <name>``: its own ``main(argv)`` parses the
    arguments (``--help`` included), as ``python -m <module>`` does."""

    module: str
    help: str

    def add_parser(self, subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
        parser = subparsers.add_parser(name, help=f"{self.help} (training extra)", add_help=False)
        parser.add_argument("rest", nargs=argparse.REMAINDER)
        return parser

    def run(self, args: argparse.Namespace) -> int:
        try:
            module = importlib.import_module(self.module)
        except ImportError as exc:
            return _needs_training_extra(exc)
        module.main(args.rest)
        return 0


class PipelineBenchmark:
    """``gmflow bench pipeline``: ONNX Runtime against PyTorch eager per stage (:mod:`model_export.bench`)."""

    def add_parser(self, subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
        # every gmflow invocation builds this parser: model_export.bench imports torch only when it runs
        from model_export.bench import add_arguments  # noqa: PLC0415

        parser = subparsers.add_parser(name, help="pipeline stages: ONNX Runtime vs PyTorch eager, GFLOP/s (needs torch)")
        add_arguments(parser)
        return parser

    def run(self, args: argparse.Namespace) -> int:
        # find_spec, not import: the benchmark chooses torch's threading before importing it
        if importlib.util.find_spec("torch") is None:
            return _needs_training_extra(ImportError("gmflow bench pipeline compares ONNX Runtime with PyTorch "
                                                     "eager and needs torch"))
        from model_export.bench import run  # noqa: PLC0415 - as in add_parser

        return int(run(args) or 0)


train = ModuleCommand("model_export.train", "train the network on synthetic shards")
export = ModuleCommand("model_export.export", "export a checkpoint to an ONNX model folder")
evaluate = ModuleCommand("model_export.evaluate", "refine a benchmark and report recall")
synth = ModuleCommand("model_export.synth", "write synthetic training and benchmark shards")
bop = ModuleCommand("model_export.bop", "convert a BOP-format dataset (LM-O / YCB-V layout) into shards")
pipeline_benchmark = PipelineBenchmark()
