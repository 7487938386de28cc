"""Contour templates kept on disk between server starts.

Why: an object's templates (``service.contour_templates``) take 1.5-3 s of renders on two CPU
cores, once per mesh.  In memory they last as long as the mesh stays in the catalog's cache; on
disk they outlast a restart, a redeploy or a scaled-out replica sharing the folder, so only the
first server to meet a mesh pays for it.

Files are named by what the templates depend on: the mesh's geometry (vertices in metres and
faces, hashed; not its file name or object id, so an edited mesh never meets stale templates)
and the template parameters.  Writes go to a temporary file renamed into place, so concurrent
writers (workers, replicas) leave one whole file; a file that cannot be read back is rebuilt
and replaced, with a warning.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import threading
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from service.contour_templates import (POINTS_PER_VIEW, TEMPLATE_DISTANCE_DIAMETERS, TEMPLATE_IMAGE_PX, TILES,
                                       VIEW_SUBDIVISIONS, ContourTemplates)

log = logging.getLogger(__name__)

# bumped when the templates' construction changes in a way the parameters below do not show
FORMAT_VERSION = 1
_FIELDS = ("directions", "points", "normals", "centre", "diameter")


def write_templates(path: Path, templates: ContourTemplates) -> None:
    """``templates`` as an .npz at ``path``, written whole or not at all (temporary file, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, directions=templates.directions, points=templates.points, normals=templates.normals,
                     centre=templates.centre, diameter=np.float64(templates.diameter))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_templates(path: Path) -> ContourTemplates:
    """The :class:`ContourTemplates` that :func:`write_templates` wrote (ValueError, OSError when
    the file is not such a file)."""
    with np.load(path) as z:
        missing = [name for name in _FIELDS if name not in z.files]
        if missing:
            raise ValueError(f"{path.name} lacks {', '.join(missing)}")
        templates = ContourTemplates(z["directions"], z["points"], z["normals"], z["centre"], float(z["diameter"]))
    v = len(templates.directions)
    if templates.directions.shape != (v, 3) or templates.points.shape[0] != v or \
            templates.points.shape != templates.normals.shape or templates.points.shape[-1] != 3:
        raise ValueError(f"{path.name} holds templates of inconsistent shapes")
    return templates


def geometry_key(vertices: np.ndarray, faces: np.ndarray, subdivisions: int = VIEW_SUBDIVISIONS) -> str:
    """A hex digest of the mesh's geometry (vertices (P, 3) metres, faces (F, 3)) and the template
    parameters: equal keys, equal templates."""
    h = hashlib.sha256()
    params = (FORMAT_VERSION, subdivisions, POINTS_PER_VIEW, TEMPLATE_IMAGE_PX, TILES, TEMPLATE_DISTANCE_DIAMETERS)
    h.update(repr(params).encode())
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return h.hexdigest()


class TemplateCache:
    """A folder of templates, one file per mesh geometry and ``subdivisions`` (see the module's
    docstring); without a folder, it only builds.  ``hits`` and ``builds`` count the objects whose
    templates were read and rendered (the server's metrics)."""

    def __init__(self, folder: str | Path | None, subdivisions: int = VIEW_SUBDIVISIONS) -> None:
        self.folder = Path(folder) if folder else None
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
            if not os.access(self.folder, os.W_OK):
                raise ValueError(f"template folder {self.folder} is not writable")
        self.subdivisions = subdivisions
        self.hits = 0
        self.builds = 0
        self._count_lock = threading.Lock()  # warm-up builds on several threads

    def path(self, mesh: object) -> Path:
        """The file of a ``trimesh.Trimesh``'s (metres) templates (a cache with a folder)."""
        assert self.folder is not None
        return self.folder / f"{geometry_key(np.asarray(mesh.vertices), np.asarray(mesh.faces), self.subdivisions)}.npz"

    def get(self, mesh: object, build: Callable[[], ContourTemplates]) -> ContourTemplates:
        """The mesh's templates from the folder, else ``build()`` (written there, with a folder)."""
        path = self.path(mesh) if self.folder is not None else None
        if path is not None and path.exists():
            try:
                templates = read_templates(path)
                self._count(hit=True)
                return templates
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # a truncated or foreign file: build it again
                log.warning("contour templates %s unreadable (%s); building them again", path.name, exc)
        templates = build()
        self._count(hit=False)
        if path is not None:
            try:
                write_templates(path, templates)
            except OSError as exc:  # a full or read-only disk costs the next start a build, not this request
                log.warning("contour templates %s not written: %s", path.name, exc)
        return templates

    def _count(self, hit: bool) -> None:
        with self._count_lock:
            if hit:
                self.hits += 1
            else:
                self.builds += 1
