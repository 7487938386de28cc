"""Object catalog: a BOP-format ``models/`` folder with a bounded mesh cache.

Layout (BOP): ``models_info.json`` maps object ids (strings, e.g. ``"1"``) to ``diameter``
(mm), optional ``symmetries_discrete`` (flattened 4x4, mm) and ``symmetries_continuous``
(``axis``, ``offset`` in mm), and an optional ``name``; meshes are ``obj_{id:06d}.ply`` (or
``.obj`` / ``.glb``) in millimetres with vertex colours or textures.  Everything is converted
to metres once, here, at the edge.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from service.errors import ModelError, NotFound
from service.metrics import symmetry_transforms

MESH_EXTENSIONS = (".ply", ".obj", ".glb")
MM_TO_M = 1e-3


@dataclass(frozen=True)
class ObjectInfo:
    object_id: str
    name: str
    diameter: float  # metres
    symmetries_discrete: tuple[np.ndarray, ...]  # 4x4, metres
    symmetries_continuous: tuple[dict, ...]  # axis, offset (metres)
    mesh_path: Path

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


@dataclass(frozen=True)
class ObjectModel:
    """A loaded object, read only and shared by all threads."""

    info: ObjectInfo
    mesh: object  # trimesh.Trimesh in metres
    points: np.ndarray  # (num_points, 3) surface samples, metres (metrics, crops)
    bbox_corners: np.ndarray  # (8, 3) metres
    symmetries: tuple[np.ndarray, ...]  # all symmetry transforms incl. identity
    nbytes: int

    @property
    def vertex_count(self) -> int:
        return len(self.mesh.vertices)

    @property
    def face_count(self) -> int:
        return len(self.mesh.faces)


class ObjectCatalog:
    """Reads ``models_info.json`` at construction (fail fast) and loads meshes lazily into an
    LRU cache bounded by ``max_cache_bytes``.  Thread-safe."""

    def __init__(self, models_dir: str | Path, max_cache_bytes: int = 512 * 2**20, num_points: int = 1000) -> None:
        self.root = Path(models_dir).resolve()
        self.max_cache_bytes = max_cache_bytes
        self.num_points = num_points
        info_path = self.root / "models_info.json"
        if not info_path.is_file():
            raise ModelError(f"objects folder {self.root} has no models_info.json")
        try:
            raw = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ModelError(f"{info_path}: not valid JSON ({exc})") from exc
        if not isinstance(raw, dict):
            raise ModelError(f"{info_path}: expected an object keyed by object id")
        self._infos = {str(k): self._parse_info(str(k), v, info_path) for k, v in raw.items()}
        self._cache: OrderedDict[str, ObjectModel] = OrderedDict()
        # what callers compute once per loaded object (its contour templates, say), evicted with it
        self._derived: dict[str, dict[str, Any]] = {}
        self._cache_bytes = 0
        self._lock = threading.Lock()
        self._load_locks: dict[str, threading.Lock] = {k: threading.Lock() for k in self._infos}
        self.hits = 0
        self.misses = 0

    # -------------------------------------------------------------- info

    def _parse_info(self, object_id: str, entry: dict, info_path: Path) -> ObjectInfo:
        where = f"{info_path.name} entry {object_id!r}"
        if not (object_id.isascii() and object_id.isdigit()):  # str.isdigit alone accepts "²"
            raise ModelError(f"{where}: object ids must be non-negative integers (BOP)")
        if not isinstance(entry, dict) or "diameter" not in entry:
            raise ModelError(f"{where}: missing 'diameter'")
        try:
            diameter = float(entry["diameter"]) * MM_TO_M
        except (TypeError, ValueError):
            raise ModelError(f"{where}: 'diameter' must be a number (mm)") from None
        if not np.isfinite(diameter) or diameter <= 0:
            raise ModelError(f"{where}: 'diameter' must be positive")
        try:
            discrete, continuous = self._parse_symmetries(entry)
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise ModelError(f"{where}: malformed symmetries ({exc!r}); expected flattened 4x4 "
                             "'symmetries_discrete' and 'symmetries_continuous' with 'axis' and 'offset'") from None
        return ObjectInfo(object_id=object_id, name=str(entry.get("name", f"obj_{int(object_id):06d}")), diameter=diameter,
                          symmetries_discrete=tuple(discrete), symmetries_continuous=continuous,
                          mesh_path=self._mesh_path(object_id, where))

    @staticmethod
    def _parse_symmetries(entry: dict) -> tuple[list[np.ndarray], tuple[dict, ...]]:
        """BOP symmetries in metres: discrete 4x4 transforms and continuous axis/offset dicts."""
        discrete = []
        for sym in entry.get("symmetries_discrete", []):
            m = np.asarray(sym, dtype=np.float64).reshape(4, 4).copy()
            m[:3, 3] *= MM_TO_M
            discrete.append(m)
        continuous = []
        for sym in entry.get("symmetries_continuous", []):
            axis = np.asarray(sym["axis"], dtype=np.float64).reshape(3)
            offset = np.asarray(sym.get("offset", (0, 0, 0)), dtype=np.float64).reshape(3) * MM_TO_M
            if not (np.isfinite(axis).all() and np.linalg.norm(axis) > 0 and np.isfinite(offset).all()):
                raise ValueError("a continuous symmetry needs a finite, non-zero axis")
            continuous.append({"axis": axis, "offset": offset})
        if not all(np.isfinite(m).all() for m in discrete):
            raise ValueError("discrete symmetries must be finite")
        return discrete, tuple(continuous)

    def _mesh_path(self, object_id: str, where: str) -> Path:
        stem = f"obj_{int(object_id):06d}"
        for ext in MESH_EXTENSIONS:
            candidate = (self.root / (stem + ext)).resolve()
            # resolve() follows symlinks: a link pointing outside the folder is refused
            if candidate.is_file():
                if not candidate.is_relative_to(self.root):
                    raise ModelError(f"{where}: mesh {candidate} lies outside {self.root}")
                return candidate
        raise ModelError(f"{where}: no mesh file {stem}{{{','.join(MESH_EXTENSIONS)}}} in {self.root}")

    def ids(self) -> list[str]:
        return sorted(self._infos, key=int)

    def info(self, object_id: str) -> ObjectInfo:
        try:
            return self._infos[object_id]
        except KeyError:
            raise NotFound(f"object_id {object_id!r} is not in the catalog (known: {', '.join(self.ids()[:20])})") from None

    def __contains__(self, object_id: str) -> bool:
        return object_id in self._infos

    # -------------------------------------------------------------- meshes

    def get(self, object_id: str, counted: bool = True) -> ObjectModel:
        """The object's loaded model; ``counted`` False leaves the hit and miss counters alone
        (a lookup on behalf of :meth:`derived`, whose request already looked the mesh up)."""
        info = self.info(object_id)
        with self._lock:
            model = self._cache.get(object_id)
            if model is not None:
                self._cache.move_to_end(object_id)
                self.hits += counted
                return model
        with self._load_locks[object_id]:  # one loader per object; others wait for it
            with self._lock:
                model = self._cache.get(object_id)
                if model is not None:
                    self.hits += counted
                    return model
                self.misses += counted
            model = self._load(info)
            with self._lock:
                self._cache[object_id] = model
                self._cache_bytes += model.nbytes
                self._evict()
        return model

    def derived(self, object_id: str, name: str, build: Callable[[ObjectModel], Any]) -> Any:
        """``build(model)`` for the object, computed once while its mesh stays cached (the contour
        templates of ``service.contour_templates``, say): its ``nbytes`` count against the cache
        bound, and it is dropped with the mesh.  Thread-safe; one builder per object."""
        model = self.get(object_id, counted=False)
        with self._lock:
            value = self._derived.get(object_id, {}).get(name)
        if value is not None:
            return value
        with self._load_locks[object_id]:
            with self._lock:
                value = self._derived.get(object_id, {}).get(name)
            if value is not None:
                return value
            value = build(model)
            with self._lock:
                if object_id in self._cache:  # (evicted while building: hand it out, keep nothing)
                    self._derived.setdefault(object_id, {})[name] = value
                    self._cache_bytes += int(value.nbytes)
                    self._evict()
        return value

    def _evict(self) -> None:
        """Drop least recently used objects (and what was derived from them) beyond the bound (lock held)."""
        while self._cache_bytes > self.max_cache_bytes and len(self._cache) > 1:
            object_id, evicted = self._cache.popitem(last=False)
            self._cache_bytes -= evicted.nbytes + sum(int(v.nbytes) for v in self._derived.pop(object_id, {}).values())

    @property
    def cached_bytes(self) -> int:
        with self._lock:
            return self._cache_bytes

    def _load(self, info: ObjectInfo) -> ObjectModel:
        import trimesh  # noqa: PLC0415

        try:
            mesh = trimesh.load(info.mesh_path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types for broken files
            raise ModelError(f"mesh file {info.mesh_path.name} could not be read: {exc}") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ModelError(f"mesh file {info.mesh_path.name} holds no triangles")
        if not np.isfinite(mesh.vertices).all():
            raise ModelError(f"mesh file {info.mesh_path.name} has non-finite vertices")
        mesh.apply_scale(MM_TO_M)
        points, _ = trimesh.sample.sample_surface(mesh, self.num_points, seed=int(info.object_id))
        lo, hi = mesh.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        symmetries = tuple(symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous, info.diameter))
        nbytes = mesh_nbytes(mesh, points)
        return ObjectModel(info=info, mesh=mesh, points=np.asarray(points, dtype=np.float64), bbox_corners=corners,
                           symmetries=symmetries, nbytes=nbytes)


TEXTURE_ATTRIBUTES = ("image", "baseColorTexture", "metallicRoughnessTexture", "normalTexture", "occlusionTexture",
                      "emissiveTexture")


def mesh_nbytes(mesh, points: np.ndarray) -> int:
    """What a cached mesh costs in memory: its geometry and per-vertex attributes (UVs, colours)
    and its texture image's pixels, each about three times (trimesh's arrays, pyrender's copies
    and the GL buffers or textures of the renderers that drew it)."""
    arrays = [mesh.vertices, mesh.faces, points]
    visual = mesh.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None:
        arrays.append(np.asarray(visual.uv))
    elif visual.kind == "vertex":
        arrays.append(np.asarray(visual.vertex_colors))
    material = getattr(visual, "material", None)
    texture_bytes = 0
    for name in TEXTURE_ATTRIBUTES:  # a simple material's image, or a PBR material's textures
        image = getattr(material, name, None)
        if image is not None and hasattr(image, "getbands"):  # PIL: width x height x its bands
            texture_bytes += image.size[0] * image.size[1] * len(image.getbands())
    return 3 * (sum(int(a.nbytes) for a in arrays) + texture_bytes)
