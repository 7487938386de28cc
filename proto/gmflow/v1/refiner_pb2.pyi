from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class RawImage(_message.Message):
    __slots__ = ("width", "height", "rgb8")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    RGB8_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    rgb8: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., rgb8: _Optional[bytes] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class CameraIntrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("rotation", "translation")
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    rotation: _containers.RepeatedScalarFieldContainer[float]
    translation: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, rotation: _Optional[_Iterable[float]] = ..., translation: _Optional[_Iterable[float]] = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("queue_ms", "decode_ms", "crop_ms", "render_ms", "encode_ms", "step_ms", "project_ms", "score_ms", "total_ms", "polish_ms", "align_ms", "contour_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    CROP_MS_FIELD_NUMBER: _ClassVar[int]
    RENDER_MS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    STEP_MS_FIELD_NUMBER: _ClassVar[int]
    PROJECT_MS_FIELD_NUMBER: _ClassVar[int]
    SCORE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    POLISH_MS_FIELD_NUMBER: _ClassVar[int]
    ALIGN_MS_FIELD_NUMBER: _ClassVar[int]
    CONTOUR_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    decode_ms: float
    crop_ms: float
    render_ms: float
    encode_ms: float
    step_ms: float
    project_ms: float
    score_ms: float
    total_ms: float
    polish_ms: float
    align_ms: float
    contour_ms: float
    def __init__(self, queue_ms: _Optional[float] = ..., decode_ms: _Optional[float] = ..., crop_ms: _Optional[float] = ..., render_ms: _Optional[float] = ..., encode_ms: _Optional[float] = ..., step_ms: _Optional[float] = ..., project_ms: _Optional[float] = ..., score_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., polish_ms: _Optional[float] = ..., align_ms: _Optional[float] = ..., contour_ms: _Optional[float] = ...) -> None: ...

class RefinePoseRequest(_message.Message):
    __slots__ = ("object_id", "image", "camera", "initial_pose", "iterations", "return_trace", "request_id", "passes", "polish_iterations", "never_worse")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    INITIAL_POSE_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    RETURN_TRACE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    PASSES_FIELD_NUMBER: _ClassVar[int]
    POLISH_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    NEVER_WORSE_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    image: Image
    camera: CameraIntrinsics
    initial_pose: Pose
    iterations: int
    return_trace: bool
    request_id: str
    passes: int
    polish_iterations: int
    never_worse: bool
    def __init__(self, object_id: _Optional[str] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., camera: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., initial_pose: _Optional[_Union[Pose, _Mapping]] = ..., iterations: _Optional[int] = ..., return_trace: _Optional[bool] = ..., request_id: _Optional[str] = ..., passes: _Optional[int] = ..., polish_iterations: _Optional[int] = ..., never_worse: _Optional[bool] = ...) -> None: ...

class RefinePoseResponse(_message.Message):
    __slots__ = ("pose", "trace", "timings", "score", "iterations_run", "request_id", "model", "passes_run", "polish_updates", "initial_kept", "initial_better")
    POSE_FIELD_NUMBER: _ClassVar[int]
    TRACE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_RUN_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    PASSES_RUN_FIELD_NUMBER: _ClassVar[int]
    POLISH_UPDATES_FIELD_NUMBER: _ClassVar[int]
    INITIAL_KEPT_FIELD_NUMBER: _ClassVar[int]
    INITIAL_BETTER_FIELD_NUMBER: _ClassVar[int]
    pose: Pose
    trace: _containers.RepeatedCompositeFieldContainer[Pose]
    timings: StageTimings
    score: float
    iterations_run: int
    request_id: str
    model: str
    passes_run: int
    polish_updates: int
    initial_kept: bool
    initial_better: bool
    def __init__(self, pose: _Optional[_Union[Pose, _Mapping]] = ..., trace: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., score: _Optional[float] = ..., iterations_run: _Optional[int] = ..., request_id: _Optional[str] = ..., model: _Optional[str] = ..., passes_run: _Optional[int] = ..., polish_updates: _Optional[int] = ..., initial_kept: _Optional[bool] = ..., initial_better: _Optional[bool] = ...) -> None: ...

class ObjectPose(_message.Message):
    __slots__ = ("object_id", "initial_pose", "never_worse")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    INITIAL_POSE_FIELD_NUMBER: _ClassVar[int]
    NEVER_WORSE_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    initial_pose: Pose
    never_worse: bool
    def __init__(self, object_id: _Optional[str] = ..., initial_pose: _Optional[_Union[Pose, _Mapping]] = ..., never_worse: _Optional[bool] = ...) -> None: ...

class RefinePosesRequest(_message.Message):
    __slots__ = ("image", "camera", "objects", "iterations", "return_trace", "request_id", "passes", "polish_iterations")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    RETURN_TRACE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    PASSES_FIELD_NUMBER: _ClassVar[int]
    POLISH_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    image: Image
    camera: CameraIntrinsics
    objects: _containers.RepeatedCompositeFieldContainer[ObjectPose]
    iterations: int
    return_trace: bool
    request_id: str
    passes: int
    polish_iterations: int
    def __init__(self, image: _Optional[_Union[Image, _Mapping]] = ..., camera: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., objects: _Optional[_Iterable[_Union[ObjectPose, _Mapping]]] = ..., iterations: _Optional[int] = ..., return_trace: _Optional[bool] = ..., request_id: _Optional[str] = ..., passes: _Optional[int] = ..., polish_iterations: _Optional[int] = ...) -> None: ...

class RefinedObject(_message.Message):
    __slots__ = ("object_id", "pose", "trace", "score", "passes_run", "polish_updates", "initial_kept", "initial_better")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    TRACE_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    PASSES_RUN_FIELD_NUMBER: _ClassVar[int]
    POLISH_UPDATES_FIELD_NUMBER: _ClassVar[int]
    INITIAL_KEPT_FIELD_NUMBER: _ClassVar[int]
    INITIAL_BETTER_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    pose: Pose
    trace: _containers.RepeatedCompositeFieldContainer[Pose]
    score: float
    passes_run: int
    polish_updates: int
    initial_kept: bool
    initial_better: bool
    def __init__(self, object_id: _Optional[str] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., trace: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., score: _Optional[float] = ..., passes_run: _Optional[int] = ..., polish_updates: _Optional[int] = ..., initial_kept: _Optional[bool] = ..., initial_better: _Optional[bool] = ...) -> None: ...

class RefinePosesResponse(_message.Message):
    __slots__ = ("results", "timings", "iterations_run", "request_id", "model")
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_RUN_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[RefinedObject]
    timings: StageTimings
    iterations_run: int
    request_id: str
    model: str
    def __init__(self, results: _Optional[_Iterable[_Union[RefinedObject, _Mapping]]] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., iterations_run: _Optional[int] = ..., request_id: _Optional[str] = ..., model: _Optional[str] = ...) -> None: ...

class ListObjectsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ObjectDescription(_message.Message):
    __slots__ = ("object_id", "name", "diameter", "symmetric", "discrete_symmetries", "continuous_symmetries", "vertex_count", "face_count")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    DIAMETER_FIELD_NUMBER: _ClassVar[int]
    SYMMETRIC_FIELD_NUMBER: _ClassVar[int]
    DISCRETE_SYMMETRIES_FIELD_NUMBER: _ClassVar[int]
    CONTINUOUS_SYMMETRIES_FIELD_NUMBER: _ClassVar[int]
    VERTEX_COUNT_FIELD_NUMBER: _ClassVar[int]
    FACE_COUNT_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    name: str
    diameter: float
    symmetric: bool
    discrete_symmetries: int
    continuous_symmetries: int
    vertex_count: int
    face_count: int
    def __init__(self, object_id: _Optional[str] = ..., name: _Optional[str] = ..., diameter: _Optional[float] = ..., symmetric: _Optional[bool] = ..., discrete_symmetries: _Optional[int] = ..., continuous_symmetries: _Optional[int] = ..., vertex_count: _Optional[int] = ..., face_count: _Optional[int] = ...) -> None: ...

class ListObjectsResponse(_message.Message):
    __slots__ = ("objects",)
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    objects: _containers.RepeatedCompositeFieldContainer[ObjectDescription]
    def __init__(self, objects: _Optional[_Iterable[_Union[ObjectDescription, _Mapping]]] = ...) -> None: ...

class TrackStart(_message.Message):
    __slots__ = ("object_id", "camera", "initial_pose", "iterations", "polish_iterations", "never_worse")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    INITIAL_POSE_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    POLISH_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    NEVER_WORSE_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    camera: CameraIntrinsics
    initial_pose: Pose
    iterations: int
    polish_iterations: int
    never_worse: bool
    def __init__(self, object_id: _Optional[str] = ..., camera: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., initial_pose: _Optional[_Union[Pose, _Mapping]] = ..., iterations: _Optional[int] = ..., polish_iterations: _Optional[int] = ..., never_worse: _Optional[bool] = ...) -> None: ...

class TrackFrame(_message.Message):
    __slots__ = ("image", "frame_id", "reset_pose")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    RESET_POSE_FIELD_NUMBER: _ClassVar[int]
    image: Image
    frame_id: int
    reset_pose: Pose
    def __init__(self, image: _Optional[_Union[Image, _Mapping]] = ..., frame_id: _Optional[int] = ..., reset_pose: _Optional[_Union[Pose, _Mapping]] = ...) -> None: ...

class TrackPoseRequest(_message.Message):
    __slots__ = ("start", "frame")
    START_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    start: TrackStart
    frame: TrackFrame
    def __init__(self, start: _Optional[_Union[TrackStart, _Mapping]] = ..., frame: _Optional[_Union[TrackFrame, _Mapping]] = ...) -> None: ...

class TrackPoseResponse(_message.Message):
    __slots__ = ("frame_id", "pose", "score", "timings", "iterations_run", "polish_updates", "lost", "initial_kept")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_RUN_FIELD_NUMBER: _ClassVar[int]
    POLISH_UPDATES_FIELD_NUMBER: _ClassVar[int]
    LOST_FIELD_NUMBER: _ClassVar[int]
    INITIAL_KEPT_FIELD_NUMBER: _ClassVar[int]
    frame_id: int
    pose: Pose
    score: float
    timings: StageTimings
    iterations_run: int
    polish_updates: int
    lost: bool
    initial_kept: bool
    def __init__(self, frame_id: _Optional[int] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., score: _Optional[float] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., iterations_run: _Optional[int] = ..., polish_updates: _Optional[int] = ..., lost: _Optional[bool] = ..., initial_kept: _Optional[bool] = ...) -> None: ...

class GetServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("model", "model_sha256", "input_size", "default_iterations", "max_iterations", "max_image_pixels", "max_objects_per_request", "version", "default_track_iterations", "default_passes", "max_passes", "default_polish_iterations", "max_polish_iterations", "max_streams", "pose_readout", "score_kind", "never_worse", "track_lost_score", "workers", "queue_size", "max_batch", "max_batch_delay_ms", "pass_answer", "pass_stop_score")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    MODEL_SHA256_FIELD_NUMBER: _ClassVar[int]
    INPUT_SIZE_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_OBJECTS_PER_REQUEST_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_TRACK_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_PASSES_FIELD_NUMBER: _ClassVar[int]
    MAX_PASSES_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_POLISH_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_POLISH_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_STREAMS_FIELD_NUMBER: _ClassVar[int]
    POSE_READOUT_FIELD_NUMBER: _ClassVar[int]
    SCORE_KIND_FIELD_NUMBER: _ClassVar[int]
    NEVER_WORSE_FIELD_NUMBER: _ClassVar[int]
    TRACK_LOST_SCORE_FIELD_NUMBER: _ClassVar[int]
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_SIZE_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_DELAY_MS_FIELD_NUMBER: _ClassVar[int]
    PASS_ANSWER_FIELD_NUMBER: _ClassVar[int]
    PASS_STOP_SCORE_FIELD_NUMBER: _ClassVar[int]
    model: str
    model_sha256: str
    input_size: int
    default_iterations: int
    max_iterations: int
    max_image_pixels: int
    max_objects_per_request: int
    version: str
    default_track_iterations: int
    default_passes: int
    max_passes: int
    default_polish_iterations: int
    max_polish_iterations: int
    max_streams: int
    pose_readout: str
    score_kind: str
    never_worse: bool
    track_lost_score: float
    workers: int
    queue_size: int
    max_batch: int
    max_batch_delay_ms: float
    pass_answer: str
    pass_stop_score: float
    def __init__(self, model: _Optional[str] = ..., model_sha256: _Optional[str] = ..., input_size: _Optional[int] = ..., default_iterations: _Optional[int] = ..., max_iterations: _Optional[int] = ..., max_image_pixels: _Optional[int] = ..., max_objects_per_request: _Optional[int] = ..., version: _Optional[str] = ..., default_track_iterations: _Optional[int] = ..., default_passes: _Optional[int] = ..., max_passes: _Optional[int] = ..., default_polish_iterations: _Optional[int] = ..., max_polish_iterations: _Optional[int] = ..., max_streams: _Optional[int] = ..., pose_readout: _Optional[str] = ..., score_kind: _Optional[str] = ..., never_worse: _Optional[bool] = ..., track_lost_score: _Optional[float] = ..., workers: _Optional[int] = ..., queue_size: _Optional[int] = ..., max_batch: _Optional[int] = ..., max_batch_delay_ms: _Optional[float] = ..., pass_answer: _Optional[str] = ..., pass_stop_score: _Optional[float] = ...) -> None: ...
