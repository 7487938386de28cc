"""Protobuf messages <-> domain values, with validation.  Every error names its field.

Rotation policy: a rotation within ``ORTHONORMAL_TOLERANCE`` of orthonormal (max |R R^T - I|)
is re-orthonormalised (SVD, nearest rotation) — clients send float32-rounded or slightly
drifted matrices; anything further off, or with det < 0 (a reflection), is refused.
"""

from __future__ import annotations

import numpy as np

from gmflow.v1 import refiner_pb2 as pb
from service import geometry as geo
from service.errors import InvalidArgument
from service.images import decode_encoded, decode_raw
from service.pipeline import RefinementResult, RefineTarget, StageTimes

ORTHONORMAL_TOLERANCE = 1e-2
MAX_DEPTH_M = 100.0


def image_from_proto(msg: pb.Image, max_pixels: int, field: str = "image") -> np.ndarray:
    kind = msg.WhichOneof("data")
    if kind == "encoded":
        return decode_encoded(msg.encoded, max_pixels, f"{field}.encoded")
    if kind == "raw":
        return decode_raw(msg.raw.width, msg.raw.height, msg.raw.rgb8, max_pixels, f"{field}.raw")
    raise InvalidArgument(field, "no image data (set image.encoded or image.raw)")


def camera_from_proto(msg: pb.CameraIntrinsics, image_shape: tuple[int, ...], field: str = "camera") -> np.ndarray:
    values = {"fx": msg.fx, "fy": msg.fy, "cx": msg.cx, "cy": msg.cy}
    for name, v in values.items():
        if not np.isfinite(v):
            raise InvalidArgument(f"{field}.{name}", f"must be finite, got {v}")
    for name in ("fx", "fy"):
        if values[name] <= 0:
            raise InvalidArgument(f"{field}.{name}", f"focal length must be > 0 pixels, got {values[name]}")
        if values[name] > 1e6:
            raise InvalidArgument(f"{field}.{name}", f"focal length {values[name]} px is implausibly large")
    h, w = image_shape[:2]
    if abs(msg.cx) > 10 * w or abs(msg.cy) > 10 * h:
        raise InvalidArgument(field, f"principal point ({msg.cx}, {msg.cy}) is far outside the {w}x{h} image")
    return np.array([[msg.fx, 0.0, msg.cx], [0.0, msg.fy, msg.cy], [0.0, 0.0, 1.0]])


def pose_from_proto(msg: pb.Pose, field: str) -> np.ndarray:
    rot = np.asarray(msg.rotation, dtype=np.float64)
    trans = np.asarray(msg.translation, dtype=np.float64)
    if rot.size != 9:
        raise InvalidArgument(f"{field}.rotation", f"needs 9 values (row-major 3x3), got {rot.size}")
    if trans.size != 3:
        raise InvalidArgument(f"{field}.translation", f"needs 3 values (metres), got {trans.size}")
    if not np.isfinite(rot).all():
        raise InvalidArgument(f"{field}.rotation", "contains NaN or infinity")
    if not np.isfinite(trans).all():
        raise InvalidArgument(f"{field}.translation", "contains NaN or infinity")
    rot = rot.reshape(3, 3)
    err = float(np.abs(rot @ rot.T - np.eye(3)).max())
    if err > ORTHONORMAL_TOLERANCE:
        raise InvalidArgument(f"{field}.rotation",
                              f"is not a rotation matrix (max |R R^T - I| = {err:.3g} > {ORTHONORMAL_TOLERANCE})")
    if np.linalg.det(rot) <= 0:
        raise InvalidArgument(f"{field}.rotation", "has determinant <= 0 (a reflection, not a rotation)")
    if trans[2] <= 0:
        raise InvalidArgument(f"{field}.translation", f"t_z must be > 0 (object in front of the camera), got {trans[2]}")
    if trans[2] > MAX_DEPTH_M or np.abs(trans[:2]).max() > 10 * MAX_DEPTH_M:
        raise InvalidArgument(f"{field}.translation", f"{trans.tolist()} m is beyond the supported range")
    return geo.make_pose(geo.orthonormalize(rot), trans)


def pose_to_proto(pose: np.ndarray) -> pb.Pose:
    return pb.Pose(rotation=pose[:3, :3].reshape(-1).tolist(), translation=pose[:3, 3].tolist())


def count_from(requested: int, default: int, maximum: int, field: str) -> int:
    """A request's ``iterations`` or ``passes``: 0 means the server default, above the maximum is
    refused (proto3 uint32: never negative)."""
    if requested == 0:
        return default
    if requested > maximum:
        raise InvalidArgument(field, f"{requested} exceeds the server maximum of {maximum}")
    return int(requested)


def optional_count_from(message, field: str, default: int, maximum: int, path: str = "") -> int:
    """A proto3 ``optional`` count such as ``polish_iterations``: unset means the server default,
    0 means none, above the maximum is refused (the error names ``path``, default ``field``)."""
    if not message.HasField(field):
        return default
    requested = getattr(message, field)
    if requested > maximum:
        raise InvalidArgument(path or field, f"{requested} exceeds the server maximum of {maximum}")
    return int(requested)


def object_id_from(object_id: str, field: str = "object_id") -> str:
    if not object_id:
        raise InvalidArgument(field, "is empty")
    if len(object_id) > 64:
        raise InvalidArgument(field, "is longer than 64 characters")
    return object_id


def timings_to_proto(times: StageTimes, total_ms: float) -> pb.StageTimings:
    ms = times.ms
    return pb.StageTimings(queue_ms=ms["queue"], decode_ms=ms["decode"], crop_ms=ms["crop"], render_ms=ms["render"],
                           encode_ms=ms["encode"], step_ms=ms["step"], project_ms=ms["project"], score_ms=ms["score"],
                           polish_ms=ms["polish"], align_ms=ms["align"], contour_ms=ms["contour"], total_ms=total_ms)


def target_from(object_id: str, pose: pb.Pose, id_field: str, pose_field: str, never_worse: bool = False) -> RefineTarget:
    return RefineTarget(object_id_from(object_id, id_field), pose_from_proto(pose, pose_field), never_worse)


def optional_bool_from(message, field: str, default: bool) -> bool:
    """A proto3 ``optional bool`` such as ``never_worse``: unset means the server default."""
    return bool(getattr(message, field)) if message.HasField(field) else default


def result_to_object(result: RefinementResult) -> pb.RefinedObject:
    return pb.RefinedObject(object_id=result.object_id, pose=pose_to_proto(result.pose),
                            trace=[pose_to_proto(p) for p in result.trace], score=result.score,
                            passes_run=result.passes, polish_updates=result.polish_updates,
                            initial_kept=result.initial_kept, initial_better=result.initial_better)
