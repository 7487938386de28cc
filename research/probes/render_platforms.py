"""Time pyrender's offscreen platforms on this machine (issue 2): python -m research.probes.render_platforms

Runs one child process per platform (PYOPENGL_PLATFORM must be set before OpenGL is imported)
and prints the median render time of a demo object at 128x128 and 256x256, plus the depth
error of a box against its analytic depth."""

from __future__ import annotations

import json
import os
import subprocess
import sys

CHILD = r"""
import json, time, numpy as np, trimesh
from service.catalog import ObjectCatalog
from service.geometry import make_pose
from service.rendering import Renderer, SceneItem, FIXED_LIGHTING
obj = ObjectCatalog("objects/demo").get("1")
K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
pose = make_pose(np.eye(3), np.array([0, 0, 0.6]))
out = {}
for size in (128, 256):
    Ks = K.copy(); Ks[:2] *= size / 128; Ks[0, 2] = Ks[1, 2] = (size - 1) / 2
    with Renderer(size, size) as r:
        for _ in range(5):
            r.render([SceneItem("1", obj.mesh, pose)], Ks, size, size, lighting=FIXED_LIGHTING)
        t = []
        for _ in range(60):
            t0 = time.perf_counter()
            r.render([SceneItem("1", obj.mesh, pose)], Ks, size, size, lighting=FIXED_LIGHTING)
            t.append(time.perf_counter() - t0)
        out[f"render_{size}_ms_median"] = round(1e3 * float(np.median(t)), 2)
box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
with Renderer(128, 128) as r:
    d = r.render([SceneItem("box", box, make_pose(np.eye(3), np.array([0, 0, 0.55])))], K, 128, 128).depth
inside = d[40:88, 40:88]
out["box_depth_max_err_mm"] = round(1e3 * float(np.abs(inside - 0.45).max()), 3)
print(json.dumps(out))
"""


def main() -> None:
    results = {}
    for platform in ("osmesa", "egl"):
        env = {**os.environ, "PYOPENGL_PLATFORM": platform}
        proc = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True)
        results[platform] = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else {
            "error": proc.stderr.strip().splitlines()[-1:]}
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
