"""``python -m model_export.evaluate`` / ``gmflow eval``: refine a benchmark and report recall.

Runs a refiner over ``synth-v1`` (shards written by ``model_export.synth --split synth-v1``)
and reports, for the initial poses and for the refined poses at N = 1, 2, 4, 8:

- ADD recall at 0.05 d and 0.1 d, overall, by visible-fraction bin (>= 0.7, 0.4-0.7, < 0.4)
  and averaged over objects (synth-v1's procedural objects have no symmetric appearance, so
  ADD(-S) is ADD for all of them; BOP objects with symmetries would use ADD-S);
- BOP's AR_VSD, AR_MSSD, AR_MSPD and their mean AR (bop_toolkit thresholds), at the default
  N: VSD where the set stores the scene depth (synth-v1 and the sweep sets do, and BOP shards
  converted from a dataset with ``depth/``), from depth renders of the object's mesh (synth
  sets rebuild it from its seed; BOP sets read ``--meshes``, the dataset's models folder);
- for objects with symmetries (BOP shards carry them), ADD-S instead of ADD and symmetric
  MSSD/MSPD;
- the error budget: the median translation error per camera axis (x, y, depth z) in object
  diameters, and the ADD-0.1d recall the same poses would reach with the true depth (each
  translation slid along its viewing ray to the ground truth's z). RGB-only refiners see
  depth only as the object's scale in the crop, so this is where they fail first;
- the score's AUROC for separating correct (ADD(-S) < 0.1 d) from wrong refinements, its
  expected calibration error (ECE, 10 equal-width bins) and reliability table, overall, per
  visibility bin and per appearance class (``reliability.png``: the diagram), at the default N;
- with ``--never-worse``, the service's guard on the default N's pose, and the share of initial
  poses it kept (the ``worse than initial`` rows then show what it leaves);
- the time per refinement.

The refiners:

- ``gmflow`` with ``--backend onnx`` (default): the service's own loop
  (``service.pipeline.RefinementLoop.iterate``) on the exported model folder, fed the
  benchmark's crops and renders (the same crop and render the service computes, see
  ``model_export.synth``), in batches;
- ``gmflow`` with ``--passes P`` (onnx): P render-and-refine passes, each of the default N
  steps; passes after the first crop and render at the last refined pose from the set's full
  images, through the service's ``RefinementPipeline.another_pass``.  The report's columns are
  then the passes (``pass=1`` is the plain single-render result) instead of N;
- ``gmflow`` with ``--polish K`` (onnx): after the passes, K iterations of the service's
  classical polish (``RefinementPipeline.polish``, DIS flow + PnP on the full image), reported
  as one more column, ``polish=K``;
- ``gmflow`` with ``--backend torch``: the PyTorch model of a checkpoint;
- ``classical``: OpenCV render-and-compare (DIS flow + PnP, ``service.classical``), alone;
- ``init``: the initial poses, unchanged.

Writes ``<out>/report.json``, ``<out>/report.md`` and a BOP results CSV.
"""

from __future__ import annotations

import argparse
import sys

from model_export.evaluation.config import EvalConfig
from model_export.evaluation.report import evaluate, markdown
from service import settings


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    settings.add_arguments(parser, EvalConfig)
    args = parser.parse_args(argv)
    cfg = settings.from_arguments(EvalConfig, args)
    try:
        settings.check_bounds(cfg)
    except ValueError as exc:
        parser.error(str(exc))
    report = evaluate(cfg, command="python -m model_export.evaluate " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(markdown(report))
    print(f"wrote {report['out']}")


if __name__ == "__main__":
    main()
