"""The gRPC servicer: proto <-> domain conversion around the pipeline, nothing more.

Errors are raised as domain exceptions and mapped to status codes by
:class:`service.interceptor.ErrorMappingInterceptor`.
"""

from __future__ import annotations

import time
from typing import Callable, Iterator

import grpc
import numpy as np

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service import __version__, convert
from service.admission import AdmissionController, StreamSlots
from service.catalog import ObjectCatalog
from service.config import ServerConfig
from service.errors import Cancelled, DeadlineExceeded, InvalidArgument, ShuttingDown
from service.logs import request_id
from service.pipeline import RefinementPipeline, RefineOptions, RefineTarget, StageTimes
from service.telemetry import Telemetry


class PoseRefinerServicer(pb_grpc.PoseRefinerServicer):
    def __init__(self, config: ServerConfig, admission: AdmissionController, telemetry: Telemetry,
                 streams: StreamSlots) -> None:
        # the settings as served (the model's defaults filled in once it is loaded): requests'
        # limits and defaults, and what GetServerInfo reports
        self.limits = config
        self.admission = admission
        self.streams = streams
        self.telemetry = telemetry
        self.pipeline: RefinementPipeline | None = None  # set once the model is loaded
        self.catalog: ObjectCatalog | None = None
        self.model_name = ""
        self.model_sha = ""
        self.input_size = 0
        self.score_kind = ""

    def attach(self, pipeline: RefinementPipeline, catalog: ObjectCatalog) -> None:
        self.pipeline, self.catalog = pipeline, catalog
        self.model_name = pipeline.model.spec.name
        self.model_sha = pipeline.model.spec.sha256
        self.input_size = pipeline.model.spec.input_size
        # the pipeline's readout: the manifest's unless --pose-readout overrides it
        self.limits = self.limits.effective(pipeline.model.spec.default_iterations, pipeline.pose_readout)
        self.score_kind = pipeline.score_kind  # the model folder's calibration where it fits the readout

    # ------------------------------------------------------------ helpers

    def _ready(self) -> tuple[RefinementPipeline, ObjectCatalog]:
        if self.pipeline is None or self.catalog is None:
            raise ShuttingDown("the model is still loading; retry shortly")
        return self.pipeline, self.catalog

    @staticmethod
    def _checker(context: grpc.ServicerContext) -> Callable[[], None]:
        def check() -> None:
            # The deadline first: once it passes gRPC also marks the call inactive, and the
            # call must be reported as DEADLINE_EXCEEDED, not CANCELLED.
            remaining = context.time_remaining()
            if remaining is not None and remaining <= 0:
                raise DeadlineExceeded("deadline exceeded during refinement")
            if not context.is_active():
                raise Cancelled("the client cancelled the call")
        return check

    def _iterations(self, requested: int, default: int) -> int:
        return convert.count_from(requested, default, self.limits.max_iterations, "iterations")

    def _passes(self, requested: int) -> int:
        # ServerConfig.validate checks 1 <= default_passes <= max_passes
        return convert.count_from(requested, self.limits.default_passes, self.limits.max_passes, "passes")

    def _polish_iterations(self, request: pb.RefinePoseRequest | pb.RefinePosesRequest | pb.TrackStart,
                           path: str = "") -> int:
        # ServerConfig.validate checks 0 <= default_polish_iterations <= max_polish_iterations
        return convert.optional_count_from(request, "polish_iterations", self.limits.default_polish_iterations,
                                           self.limits.max_polish_iterations, path)

    def _check_object(self, catalog: ObjectCatalog, object_id: str, field: str) -> str:
        convert.object_id_from(object_id, field)
        catalog.info(object_id)  # NotFound early, before taking a worker
        return object_id

    def _options(self, request: pb.RefinePoseRequest | pb.RefinePosesRequest) -> RefineOptions:
        """The request's iterations, passes and polish (validated, defaults filled in) and whether it wants the trace."""
        return RefineOptions(iterations=self._iterations(request.iterations, self.limits.default_iterations),
                             passes=self._passes(request.passes),
                             polish_iterations=self._polish_iterations(request), return_trace=request.return_trace)

    def _run(self, context, decode: Callable[[], tuple[np.ndarray, np.ndarray]], targets: list[RefineTarget],
             options: RefineOptions, prefixes: list[str]):
        pipeline, _ = self._ready()
        t0 = time.perf_counter()
        check = self._checker(context)
        with self.admission.admit(context.time_remaining()) as waited:
            def work():
                times = StageTimes()
                times.ms["queue"] = waited * 1e3
                check()
                with times.stage("decode"):
                    image, K = decode()
                return pipeline.refine(image, K, targets, options, check, times, prefixes)
            results, times, n = self.admission.run(work)
        self.telemetry.observe_stages(times)
        self.telemetry.refined.inc(len(results))
        self.telemetry.iterations.inc(n * sum(r.passes for r in results))
        for r in results:
            self.telemetry.score.observe(r.score)
        self.telemetry.initial_kept.inc(sum(r.initial_kept for r in results))
        return results, convert.timings_to_proto(times, 1e3 * (time.perf_counter() - t0)), n

    def _decoder(self, image_msg: pb.Image, camera_msg: pb.CameraIntrinsics):
        def decode():
            image = convert.image_from_proto(image_msg, self.limits.max_image_pixels)
            return image, convert.camera_from_proto(camera_msg, image.shape)
        return decode

    # ------------------------------------------------------------ RPCs

    def RefinePose(self, request: pb.RefinePoseRequest, context) -> pb.RefinePoseResponse:
        _, catalog = self._ready()
        self._check_object(catalog, request.object_id, "object_id")
        if not request.HasField("initial_pose"):
            raise InvalidArgument("initial_pose", "is required")
        target = convert.target_from(request.object_id, request.initial_pose, "object_id", "initial_pose",
                                     convert.optional_bool_from(request, "never_worse", self.limits.never_worse))
        options = self._options(request)
        results, timings, n = self._run(context, self._decoder(request.image, request.camera), [target], options,
                                        ["initial_pose"])
        r = results[0]
        return pb.RefinePoseResponse(pose=convert.pose_to_proto(r.pose), trace=[convert.pose_to_proto(p) for p in r.trace],
                                     timings=timings, score=r.score, iterations_run=n, request_id=request_id.get(),
                                     model=self.model_name, passes_run=r.passes, polish_updates=r.polish_updates,
                                     initial_kept=r.initial_kept, initial_better=r.initial_better)

    def RefinePoses(self, request: pb.RefinePosesRequest, context) -> pb.RefinePosesResponse:
        _, catalog = self._ready()
        if not request.objects:
            raise InvalidArgument("objects", "is empty: list at least one {object_id, initial_pose}")
        if len(request.objects) > self.limits.max_objects_per_request:
            raise InvalidArgument("objects", f"{len(request.objects)} objects exceed the limit of "
                                             f"{self.limits.max_objects_per_request}")
        targets, prefixes = [], []
        for i, obj in enumerate(request.objects):
            self._check_object(catalog, obj.object_id, f"objects[{i}].object_id")
            if not obj.HasField("initial_pose"):
                raise InvalidArgument(f"objects[{i}].initial_pose", "is required")
            targets.append(convert.target_from(obj.object_id, obj.initial_pose, f"objects[{i}].object_id",
                                               f"objects[{i}].initial_pose",
                                               convert.optional_bool_from(obj, "never_worse", self.limits.never_worse)))
            prefixes.append(f"objects[{i}].initial_pose")
        options = self._options(request)
        results, timings, n = self._run(context, self._decoder(request.image, request.camera), targets, options,
                                        prefixes)

        return pb.RefinePosesResponse(results=[convert.result_to_object(r) for r in results], timings=timings,
                                      iterations_run=n, request_id=request_id.get(), model=self.model_name)

    def ListObjects(self, request: pb.ListObjectsRequest, context) -> pb.ListObjectsResponse:
        _, catalog = self._ready()
        out = []
        for object_id in catalog.ids():
            info = catalog.info(object_id)
            obj = catalog.get(object_id)
            out.append(pb.ObjectDescription(
                object_id=object_id, name=info.name, diameter=info.diameter, symmetric=info.symmetric,
                discrete_symmetries=len(info.symmetries_discrete), continuous_symmetries=len(info.symmetries_continuous),
                vertex_count=obj.vertex_count, face_count=obj.face_count))
        return pb.ListObjectsResponse(objects=out)

    def GetServerInfo(self, request, context) -> pb.ServerInfo:
        self._ready()
        return pb.ServerInfo(model=self.model_name, model_sha256=self.model_sha, input_size=self.input_size,
                             version=__version__, score_kind=self.score_kind, **self.limits.server_info())

    def TrackPose(self, request_iterator: Iterator[pb.TrackPoseRequest], context) -> Iterator[pb.TrackPoseResponse]:
        """State per stream: object, camera message, refinement options, never-worse and the last
        trusted pose (a frame scoring below --track-lost-score is lost and leaves it as it was)."""
        _, catalog = self._ready()
        release = self.streams.acquire()
        # Released when the generator ends or is closed, and by gRPC's callback when the call
        # terminates without the generator being resumed (client cancelled while idle).
        context.add_callback(release)
        try:
            yield from self._track(request_iterator, context, catalog)
        finally:
            release()

    def _track(self, request_iterator: Iterator[pb.TrackPoseRequest], context,
               catalog: ObjectCatalog) -> Iterator[pb.TrackPoseResponse]:
        state: dict | None = None
        for index, msg in enumerate(request_iterator):
            kind = msg.WhichOneof("message")
            if kind == "start":
                start = msg.start
                self._check_object(catalog, start.object_id, "start.object_id")
                if not start.HasField("initial_pose"):
                    raise InvalidArgument("start.initial_pose", "is required")
                state = {"object_id": start.object_id, "camera": start.camera,
                         "pose": convert.pose_from_proto(start.initial_pose, "start.initial_pose"),
                         "never_worse": convert.optional_bool_from(start, "never_worse", self.limits.never_worse),
                         "options": RefineOptions(
                             iterations=self._iterations(start.iterations, self.limits.track_iterations),
                             polish_iterations=self._polish_iterations(start, "start.polish_iterations"))}
                continue
            if kind != "frame":
                raise InvalidArgument(f"message[{index}]", "is empty: send a start or a frame")
            if state is None:
                raise InvalidArgument(f"message[{index}]", "the first message of a TrackPose stream must be a start")
            frame = msg.frame
            if frame.HasField("reset_pose"):  # the client's seed is trusted until a frame scores above the threshold
                state["pose"] = convert.pose_from_proto(frame.reset_pose, "frame.reset_pose")
            results, timings, n = self._run(context, self._decoder(frame.image, state["camera"]),
                                            [RefineTarget(state["object_id"], state["pose"], state["never_worse"])],
                                            state["options"],
                                            ["frame.reset_pose" if frame.HasField("reset_pose") else "tracked pose"])
            r = results[0]
            # Lost: keep the last trusted pose, so a stream that lost its object does not drift
            # after the clutter; the next frame starts from there (the object may come back).
            lost = r.score < self.limits.track_lost_score
            if not lost:
                state["pose"] = r.pose
            self.telemetry.track_lost.inc(int(lost))
            yield pb.TrackPoseResponse(frame_id=frame.frame_id, pose=convert.pose_to_proto(state["pose"]),
                                       score=r.score, timings=timings, iterations_run=n,
                                       polish_updates=r.polish_updates, lost=lost, initial_kept=r.initial_kept)
