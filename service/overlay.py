"""Draw an object's silhouette outline at given poses over an image (OpenCV, no GL)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from service import geometry as geo


def silhouette(shape: tuple[int, int], K: np.ndarray, mesh, pose: np.ndarray) -> np.ndarray:
    """Binary (H, W) mask of the mesh projected at ``pose`` (triangles in front of the camera)."""
    import cv2  # noqa: PLC0415

    h, w = shape
    cam = geo.transform_points(pose, np.asarray(mesh.vertices))
    faces = np.asarray(mesh.faces)
    front = (cam[faces][:, :, 2] > 1e-3).all(axis=1)
    uv = geo.project_points(K, cam)
    tris = np.round(uv[faces[front]] * 4).astype(np.int32)  # 2 bits of sub-pixel precision
    mask = np.zeros((h, w), dtype=np.uint8)
    cv2.fillPoly(mask, list(tris), 255, lineType=cv2.LINE_8, shift=2)
    return mask > 0


def draw_outlines(image: np.ndarray, K: np.ndarray, mesh, poses_colours: Sequence[tuple[np.ndarray, tuple[int, int, int]]],
                  thickness: int = 2) -> np.ndarray:
    import cv2  # noqa: PLC0415

    canvas = np.ascontiguousarray(image.copy())
    for pose, colour in poses_colours:
        mask = silhouette(image.shape[:2], K, mesh, pose).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(canvas, contours, -1, colour, thickness, lineType=cv2.LINE_AA)
    return canvas
