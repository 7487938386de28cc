"""Offscreen rendering of meshes with pyrender on the CPU (OSMesa by default).

Why OSMesa (see README "Renderer"): its depth is exact at pixel centres and a context can be
made current in any thread, so each worker thread owns one :class:`Renderer`.  EGL with Mesa's
llvmpipe is selectable with ``PYOPENGL_PLATFORM=egl`` but multisamples depth off the pixel
centre and cannot hand a context to another thread.

Ownership: an OpenGL context belongs to the thread that made it current; a :class:`Renderer`
is therefore *not* shared between threads.  :class:`RendererPool` gives each thread its own.
"""

from __future__ import annotations

import ctypes
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Hashable, Sequence

import numpy as np

# OpenGL camera looks down -z with y up; OpenCV's looks down +z with y down.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def import_pyrender() -> Any:
    """Import pyrender with the headless platform chosen (done lazily, not at import time)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    import pyrender  # noqa: PLC0415

    return pyrender


def _stable_context_id() -> int:
    """Integer address of the current GL context.

    pyrender keys its shader cache on ``OpenGL.contextdata.getContext()``; under OSMesa with
    PyOpenGL 3.1.10 that returns a *new* pointer wrapper each call, so the cache never hits and
    every render compiles a fresh shader program (~3-4 MB leaked per render and ~6x slower).
    The wrapper's address is stable, so we key on it instead.
    """
    import OpenGL.contextdata  # noqa: PLC0415

    ctx = OpenGL.contextdata.getContext()
    if isinstance(ctx, int):
        return ctx
    return int(ctypes.cast(ctx, ctypes.c_void_p).value or 0)


def make_program_cache(pyrender: Any) -> Any:
    from pyrender.shader_program import ShaderProgram, ShaderProgramCache  # noqa: PLC0415

    class StableKeyProgramCache(ShaderProgramCache):
        """pyrender's shader cache, keyed on a stable context id (see _stable_context_id)."""

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            defines = defines or {}
            files = [f for f in (vertex_shader, fragment_shader, geometry_shader) if f is not None]
            names = sorted([(os.path.basename(f), 1) for f in files] + list(defines.items()))
            key = (_stable_context_id(), *names)
            if key not in self._program_cache:
                paths = [os.path.join(self.shader_dir, f) for f in files] + [None] * (3 - len(files))
                self._program_cache[key] = ShaderProgram(
                    vertex_shader=paths[0], fragment_shader=paths[1], geometry_shader=paths[2], defines=defines
                )
            return self._program_cache[key]

    return StableKeyProgramCache()


@dataclass(frozen=True)
class Lighting:
    """Scene lighting: an ambient term and one directional light given in the camera frame."""

    ambient: float = 0.55
    directional: float = 2.2
    direction_cam: tuple[float, float, float] = (0.0, 0.0, 1.0)  # OpenCV camera frame
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)


FIXED_LIGHTING = Lighting()  # what the service uses for the render at the initial pose


@dataclass
class RenderResult:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 = background

    @property
    def mask(self) -> np.ndarray:
        return self.depth > 0


@dataclass
class SceneItem:
    """One mesh at an object-to-camera pose.  ``key`` identifies the mesh across calls so that
    each renderer uploads it to its GL context once (``mesh`` is a ``trimesh.Trimesh`` in
    metres, read only; the render-ready copy is per renderer because GL buffers are)."""

    key: Hashable
    mesh: Any
    pose: np.ndarray


class Renderer:
    """One offscreen GL context with a persistent scene.  Not thread-safe: use it from one
    thread at a time (see :class:`RendererPool`).

    Meshes stay uploaded in an LRU of ``max_meshes`` scene nodes; a render makes only the
    requested nodes visible, moves them, and sets camera and lights, so a request does not
    rebuild a scene or re-upload vertex buffers.
    """

    def __init__(self, width: int, height: int, max_meshes: int = 64) -> None:
        self._pyrender = import_pyrender()
        pr = self._pyrender
        self.width, self.height = width, height
        self.max_meshes = max_meshes
        self._renderer = pr.OffscreenRenderer(width, height)
        self._renderer._renderer._program_cache = make_program_cache(pr)
        self._scene = pr.Scene(bg_color=(0.0, 0.0, 0.0, 0.0))
        self._camera = pr.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=0.01, zfar=20.0)
        self._scene.add(self._camera, pose=np.eye(4))
        self._light = pr.DirectionalLight(color=(1.0, 1.0, 1.0), intensity=1.0)
        self._light_node = self._scene.add(self._light, pose=np.eye(4))
        self._meshes: OrderedDict[Hashable, Any] = OrderedDict()  # key -> pyrender.Mesh
        self._nodes: dict[tuple[Hashable, int], Any] = {}  # (key, instance) -> node
        self.renders = 0

    @property
    def cached_meshes(self) -> int:
        return len(self._meshes)

    def _node(self, item: SceneItem, instance: int, in_use: set[Hashable]) -> Any:
        pr = self._pyrender
        if item.key in self._meshes:
            self._meshes.move_to_end(item.key)
        else:
            self._meshes[item.key] = pr.Mesh.from_trimesh(item.mesh, smooth=False)
            self._evict(keep=in_use)
        node_key = (item.key, instance)
        if node_key not in self._nodes:
            self._nodes[node_key] = self._scene.add(self._meshes[item.key], pose=np.eye(4))
        return self._nodes[node_key]

    def _evict(self, keep: set[Hashable]) -> None:
        """Drop least recently used meshes beyond ``max_meshes``, never one that the current
        render draws (a request with more distinct meshes than the bound exceeds it until the
        next render rather than silently losing objects)."""
        for old_key in list(self._meshes):
            if len(self._meshes) <= self.max_meshes:
                break
            if old_key in keep:
                continue
            del self._meshes[old_key]
            for node_key in [k for k in self._nodes if k[0] == old_key]:
                self._scene.remove_node(self._nodes.pop(node_key))

    def render(
        self,
        items: Sequence[SceneItem],
        K: np.ndarray,
        width: int | None = None,
        height: int | None = None,
        lighting: Lighting = FIXED_LIGHTING,
        depth_only: bool = False,
        znear: float = 0.01,
        zfar: float = 20.0,
    ) -> RenderResult:
        """Render ``items`` with OpenCV intrinsics ``K`` (pixel centres at integers)."""
        pr = self._pyrender
        width, height = width or self.width, height or self.height
        if width > self._renderer.viewport_width or height > self._renderer.viewport_height:
            # Resizing recreates the OSMesa context (slow): only ever grow the viewport.
            self._renderer.viewport_width = max(width, self._renderer.viewport_width)
            self._renderer.viewport_height = max(height, self._renderer.viewport_height)
        counts: dict[Hashable, int] = {}
        visible = set()
        in_use = {item.key for item in items}
        for item in items:
            instance = counts.get(item.key, 0)
            counts[item.key] = instance + 1
            node = self._node(item, instance, in_use)
            self._scene.set_pose(node, _CV_TO_GL @ item.pose)
            visible.add(id(node))
        for node in self._nodes.values():
            node.mesh.is_visible = False
        for node in self._nodes.values():
            if id(node) in visible:
                node.mesh.is_visible = True
        # A shared mesh with one visible instance must draw only that one: nodes that share a
        # mesh and are not requested are parked behind the camera.
        for node in self._nodes.values():
            if id(node) not in visible and node.mesh.is_visible:
                self._scene.set_pose(node, _BEHIND_CAMERA)
        # pyrender's window coordinates put pixel centres at +0.5: shift the principal point.
        cam = self._camera
        cam.fx, cam.fy, cam.cx, cam.cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
        cam.znear, cam.zfar = znear, zfar
        self._scene.ambient_light = np.array((lighting.ambient,) * 3)
        self._light.intensity = 0.0 if depth_only else lighting.directional
        self._light.color = np.asarray(lighting.colour)
        self._scene.set_pose(self._light_node, _light_pose(np.asarray(lighting.direction_cam, dtype=np.float64)))
        flags = pr.RenderFlags.DEPTH_ONLY if depth_only else pr.RenderFlags.NONE
        # pyrender renders at its viewport size; a smaller request uses the top-left corner
        # (the intrinsics are unchanged by that), so one context serves every size.
        out = self._renderer.render(self._scene, flags=flags)
        self.renders += 1
        if depth_only:
            depth = out[:height, :width]
            rgb = np.zeros((height, width, 3), dtype=np.uint8)
        else:
            rgb, depth = out
            rgb = np.ascontiguousarray(rgb[:height, :width, :3])
            depth = depth[:height, :width]
        return RenderResult(rgb=rgb, depth=np.ascontiguousarray(depth, dtype=np.float32))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_BEHIND_CAMERA = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 1e3], [0, 0, 0, 1.0]])  # GL: +z is behind


def _light_pose(direction_cam: np.ndarray) -> np.ndarray:
    """GL node pose whose -z axis points along ``direction_cam`` (OpenCV camera frame)."""
    d = _CV_TO_GL[:3, :3] @ (direction_cam / np.linalg.norm(direction_cam))
    z = -d
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    return pose


class RendererPool:
    """Hands every calling thread its own :class:`Renderer` (GL contexts are per thread)."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self._local = threading.local()
        self._lock = threading.Lock()
        self._all: list[Renderer] = []

    def get(self) -> Renderer:
        renderer = getattr(self._local, "renderer", None)
        if renderer is None:
            renderer = Renderer(self.width, self.height)
            self._local.renderer = renderer
            with self._lock:
                self._all.append(renderer)
        return renderer

    @property
    def count(self) -> int:
        with self._lock:
            return len(self._all)

    def close(self) -> None:
        # Contexts are deleted at shutdown from the closing thread; OSMesa allows that.
        with self._lock:
            for renderer in self._all:
                renderer.close()
            self._all.clear()
