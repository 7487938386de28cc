"""Write the demo objects: a small BOP-format folder of procedural textured meshes.

    python -m model_export.make_demo_objects --out objects/demo

Shape seeds come from ``DEMO_SHAPE_OFFSET``, disjoint from the training seeds, so the demo
objects are unseen by the shipped model, like a user's own meshes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model_export.shapes import make_shape, mesh_diameter

DEMO_SHAPE_OFFSET = 2_000_000
DEMO_NAMES = ("bracket", "canister", "gear-blank", "housing", "knob", "valve")


def write_demo_objects(out: Path, count: int = len(DEMO_NAMES)) -> None:
    out.mkdir(parents=True, exist_ok=True)
    info = {}
    for i in range(count):
        mesh = make_shape(DEMO_SHAPE_OFFSET + i, diameter_range=(0.08, 0.2), max_faces=5000)
        mesh.apply_scale(1000.0)  # BOP meshes are in millimetres
        object_id = str(i + 1)
        mesh.export(out / f"obj_{i + 1:06d}.ply", encoding="binary")
        lo, hi = mesh.bounds
        info[object_id] = {
            "name": DEMO_NAMES[i],
            "diameter": round(mesh_diameter(np.asarray(mesh.vertices)), 4),
            "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2]),
        }
    (out / "models_info.json").write_text(json.dumps(info, indent=2))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("objects/demo"))
    parser.add_argument("--count", type=int, default=len(DEMO_NAMES))
    args = parser.parse_args(argv)
    write_demo_objects(args.out, args.count)
    print(f"wrote {args.count} objects to {args.out}")


if __name__ == "__main__":
    main()
