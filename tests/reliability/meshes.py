"""Large image-textured objects in BOP format, for soaking the server with meshes far heavier than
the demo objects: tens of thousands of faces and a 1k-2k texture image each, written the way
BOP datasets ship textured models (``obj_XXXXXX.ply`` with per-vertex ``texture_u``/``texture_v``
and a ``comment TextureFile obj_XXXXXX.png``), plus ``models_info.json`` in millimetres."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh


@dataclass(frozen=True)
class LargeObject:
    object_id: int
    subdivisions: int  # icosphere subdivisions: 5 -> 20 480 faces, 6 -> 81 920
    texture_size: tuple[int, int]  # (width, height) of the texture image, pixels
    radii_mm: tuple[float, float, float]  # the ellipsoid it is bent from


# Tens of thousands of faces and a 1k-2k texture each (the bounds of the long run's soak).
LARGE_OBJECTS = (
    LargeObject(101, 5, (1024, 1024), (60.0, 45.0, 30.0)),
    LargeObject(102, 5, (1536, 1536), (40.0, 40.0, 55.0)),
    LargeObject(103, 6, (2048, 2048), (70.0, 35.0, 35.0)),
    LargeObject(104, 6, (2048, 1024), (50.0, 50.0, 25.0)),
)


def bumpy_ellipsoid(spec: LargeObject, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices mm, faces, unit directions) of an icosphere bent into a lumpy ellipsoid, so that
    its silhouette and shading change with the viewpoint."""
    sphere = trimesh.creation.icosphere(subdivisions=spec.subdivisions, radius=1.0)
    directions = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    frequencies = rng.normal(size=(3, 3)) * 2.0
    phases = rng.uniform(0, 2 * np.pi, size=3)
    bumps = 1.0 + 0.08 * np.sin(directions @ frequencies + phases).sum(axis=1) / 3.0
    vertices = directions * bumps[:, None] * np.asarray(spec.radii_mm)
    return vertices, np.asarray(sphere.faces), directions


def spherical_uv(directions: np.ndarray) -> np.ndarray:
    """Texture coordinates in [0, 1]² from the direction of each vertex (longitude, latitude)."""
    u = np.arctan2(directions[:, 1], directions[:, 0]) / (2 * np.pi) + 0.5
    v = np.arccos(np.clip(directions[:, 2], -1.0, 1.0)) / np.pi
    return np.stack([u, v], axis=1)


def texture_image(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8: coloured blobs at three scales plus fine grain, so the flow has texture to
    lock on at every distance."""
    width, height = size
    image = np.zeros((height, width, 3), np.float32)
    for cells, weight in ((6, 0.6), (24, 0.3), (96, 0.1)):
        coarse = rng.uniform(0, 255, size=(cells, cells, 3)).astype(np.float32)
        image += weight * cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    image += rng.normal(scale=12.0, size=image.shape).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_textured_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, uv: np.ndarray,
                       texture_name: str) -> None:
    """Binary PLY as BOP ships textured models."""
    header = ["ply", "format binary_little_endian 1.0", f"comment TextureFile {texture_name}",
              f"element vertex {len(vertices)}", *[f"property float {p}" for p in ("x", "y", "z", "nx", "ny", "nz")],
              "property float texture_u", "property float texture_v",
              f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    records = np.zeros(len(faces), dtype=[("count", "u1"), ("indices", "<i4", (3,))])
    records["count"] = 3
    records["indices"] = faces
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        f.write(np.hstack([vertices, normals, uv]).astype("<f4").tobytes())
        f.write(records.tobytes())


def diameter_mm(vertices: np.ndarray, rng: np.random.Generator, sample: int = 3000) -> float:
    """The largest distance between two of ``sample`` vertices (BOP's diameter, from a sample)."""
    points = vertices[rng.choice(len(vertices), size=min(sample, len(vertices)), replace=False)]
    return float(np.sqrt(((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)).max())


def models_info_entry(vertices: np.ndarray, diameter: float, name: str) -> dict:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return {"name": name, "diameter": round(diameter, 4),
            **{f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")},
            **{f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")}}


def write_large_object(folder: Path, spec: LargeObject, seed: int) -> dict:
    """Write one object's mesh and texture into ``folder``; its models_info.json entry."""
    rng = np.random.default_rng(seed + spec.object_id)
    vertices, faces, directions = bumpy_ellipsoid(spec, rng)
    stem = f"obj_{spec.object_id:06d}"
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    write_textured_ply(folder / f"{stem}.ply", vertices, faces, normals, spherical_uv(directions), f"{stem}.png")
    cv2.imwrite(str(folder / f"{stem}.png"), cv2.cvtColor(texture_image(spec.texture_size, rng), cv2.COLOR_RGB2BGR))
    return models_info_entry(vertices, diameter_mm(vertices, rng), f"large-{spec.object_id}")


def write_soak_objects(folder: Path, demo_objects: Path, large: tuple[LargeObject, ...] = LARGE_OBJECTS,
                       seed: int = 0) -> list[str]:
    """One BOP folder with the demo objects (copied: the catalog refuses links out of its folder)
    and the large textured ones; returns every object id in it."""
    folder.mkdir(parents=True, exist_ok=True)
    info = json.loads((demo_objects / "models_info.json").read_text())
    for object_id in info:
        for mesh in demo_objects.glob(f"obj_{int(object_id):06d}.*"):
            shutil.copy2(mesh, folder / mesh.name)
    for spec in large:
        info[str(spec.object_id)] = write_large_object(folder, spec, seed)
    (folder / "models_info.json").write_text(json.dumps(info, indent=1))
    return sorted(info, key=int)
