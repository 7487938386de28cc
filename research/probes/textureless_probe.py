"""The readouts on textureless objects: the demo meshes recoloured to one flat colour.

The gated fit and the photometric alignment lean on texture: a cell is confirmed where its
rendered pixels correlate with the image, and the alignment follows colour gradients.  On a
flat-coloured object only shading is left, so few cells are confirmed; the fit then uses every
cell and the alignment has almost nothing to pull on.  This probe measures what that does to
the result, against the pose head's readout on the same scenes (same renders, same network
outputs), and against the textured originals.

    .venv/bin/python -m research.probes.textureless_probe --model models/gmflow-small --scenes 60

Prints ADD-0.1d recall and the median ADD/d per readout, for textured and textureless copies
of the same scenes (same poses, lighting, background and initial poses).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from model_export.synth import flat_coloured
from service.readout import READOUTS

FLAT_RGB = (170, 150, 120)  # one colour for every vertex: a painted, untextured part


def flat_copy(objects: Path, out: Path) -> Path:
    """``objects`` (a BOP models folder) with every mesh's vertex colours set to FLAT_RGB."""
    import trimesh  # noqa: PLC0415

    shutil.copytree(objects, out)
    for ply in out.glob("obj_*.ply"):
        flat_coloured(trimesh.load(ply, force="mesh", process=False), np.array(FLAT_RGB)).export(ply)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/gmflow-small")
    p.add_argument("--objects", type=Path, default=Path("objects/demo"))
    p.add_argument("--scenes", type=int, default=60)
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--readouts", nargs="+", default=["head", "flow_pnp_visible", "flow_pnp_visible_aligned"],
                   choices=READOUTS)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    from service.catalog import ObjectCatalog  # noqa: PLC0415
    from service.metrics import add  # noqa: PLC0415
    from service.model import OnnxRefinerModel  # noqa: PLC0415
    from service.pipeline import RefinementPipeline, RefineOptions, RefineTarget  # noqa: PLC0415
    from service.rendering import Renderer, RendererPool  # noqa: PLC0415
    from service.scenes import HEIGHT, WIDTH, make_scene  # noqa: PLC0415

    model = OnnxRefinerModel(args.model, intra_op_threads=args.threads)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="textureless-") as tmp:
        catalogs = {"textured": ObjectCatalog(args.objects),
                    "flat": ObjectCatalog(flat_copy(args.objects, Path(tmp) / "flat"))}
        renderers = RendererPool(model.spec.input_size, model.spec.input_size)
        for kind, catalog in catalogs.items():
            with Renderer(WIDTH, HEIGHT) as renderer:
                # the same seeds for both catalogs: same objects, poses, lighting, background, starts
                scenes = [make_scene(catalog, renderer, np.random.default_rng(args.seed + i)) for i in range(args.scenes)]
            add_d = lambda pose, s: add(pose, s.poses_gt[0], catalog.get(s.object_ids[0]).points) \
                / catalog.get(s.object_ids[0]).info.diameter
            initial = np.array([add_d(s.poses_init[0], s) for s in scenes])
            for readout in args.readouts:
                pipeline = RefinementPipeline(model, catalog, renderers, pose_readout=readout)
                errors, scores = [], []
                for scene in scenes:
                    results, _, _ = pipeline.refine(scene.image, scene.K, [RefineTarget(scene.object_ids[0],
                                                                                         scene.poses_init[0])],
                                                    RefineOptions(args.iterations))
                    errors.append(add_d(results[0].pose, scene))
                    scores.append(results[0].score)
                errors = np.array(errors)
                rows[f"{kind} {readout}"] = {"add01": float(np.mean(errors < 0.1)), "median_add_d": float(np.median(errors)),
                                             "initial_add01": float(np.mean(initial < 0.1)),
                                             "median_score": float(np.median(scores))}
    print(f"{args.model}, {args.scenes} demo scenes per kind (seeds {args.seed}..), N = {args.iterations}; "
          f"flat = every vertex {FLAT_RGB}")
    print(f"{'objects, readout':44s} {'ADD-0.1d %':>10s} {'median ADD/d':>13s} {'median score':>13s} {'initial %':>10s}")
    for name, r in rows.items():
        print(f"{name:44s} {100 * r['add01']:10.1f} {r['median_add_d']:13.3f} {r['median_score']:13.3f} "
              f"{100 * r['initial_add01']:10.1f}")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
