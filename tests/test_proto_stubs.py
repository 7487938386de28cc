"""The checked-in gRPC stubs match proto/gmflow/v1/refiner.proto, and the proto keeps the field
numbers the API contract fixes (changing one would break every deployed client)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest
from google.protobuf.descriptor import FieldDescriptor

from gmflow.v1 import refiner_pb2
from tests.support import REPO_ROOT

PROTO_ROOT = REPO_ROOT / "proto"
STUBS = ("refiner_pb2.py", "refiner_pb2.pyi", "refiner_pb2_grpc.py")

# Lines that name the generator's version rather than the .proto's content: protoc stamps its
# protobuf version into refiner_pb2.py, and grpcio-tools its own version into
# refiner_pb2_grpc.py.  Any grpcio-tools in the pinned range may regenerate the stubs, so
# these are masked; everything else must match byte for byte.
VERSION_STAMPS = (
    re.compile(r"^# Protobuf Python Version: .*$", re.M),
    re.compile(r"_runtime_version\.ValidateProtobufRuntimeVersion\(\n(?:    .*\n)*?\)", re.M),
    re.compile(r"^GRPC_GENERATED_VERSION = .*$", re.M),
)


def without_version_stamps(text: str) -> str:
    for stamp in VERSION_STAMPS:
        text = stamp.sub("<generator version>", text)
    return text


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory) -> Path:
    """The stubs regenerated exactly as scripts/gen_proto.sh does, into a temporary folder."""
    out = tmp_path_factory.mktemp("stubs")
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", "-I", str(PROTO_ROOT), f"--python_out={out}", f"--pyi_out={out}",
         f"--grpc_python_out={out}", str(PROTO_ROOT / "gmflow" / "v1" / "refiner.proto")],
        check=True, capture_output=True, cwd=REPO_ROOT,
    )
    return out / "gmflow" / "v1"


@pytest.mark.parametrize("name", STUBS)
def test_checked_in_stubs_match_the_proto(regenerated: Path, name: str) -> None:
    fresh = (regenerated / name).read_text()
    checked_in = (PROTO_ROOT / "gmflow" / "v1" / name).read_text()
    assert without_version_stamps(fresh) == without_version_stamps(checked_in), (
        f"proto/gmflow/v1/{name} is out of date with refiner.proto: run scripts/gen_proto.sh")


def test_version_masking_only_hides_version_stamps(regenerated: Path) -> None:
    """The masks match exactly one stamp each, so they cannot hide a content change."""
    pb2 = (regenerated / "refiner_pb2.py").read_text()
    grpc_stub = (regenerated / "refiner_pb2_grpc.py").read_text()
    assert len(VERSION_STAMPS[0].findall(pb2)) == 1
    assert len(VERSION_STAMPS[1].findall(pb2)) == 1
    assert len(VERSION_STAMPS[2].findall(grpc_stub)) == 1
    assert "AddSerializedFile" in without_version_stamps(pb2)  # the descriptor itself is compared


def test_the_serialized_descriptor_matches(regenerated: Path) -> None:
    """Version-independent check: the file descriptor embedded in the stubs equals the .proto's."""
    fresh = (regenerated / "refiner_pb2.py").read_text()
    embedded = re.search(r"AddSerializedFile\((b'.*?')\)", fresh, re.S)
    assert embedded is not None
    assert ast.literal_eval(embedded.group(1)) == refiner_pb2.DESCRIPTOR.serialized_pb


# ----------------------------------------------------------------------------- the contract

T = FieldDescriptor


def fields(message: str) -> dict[str, tuple[int, int, bool]]:
    """name -> (number, type, repeated) of a gmflow.v1 message."""
    descriptor = refiner_pb2.DESCRIPTOR.message_types_by_name[message]
    # FieldDescriptor.label is deprecated in newer protobuf; is_repeated replaces it
    repeated = lambda f: f.is_repeated if hasattr(f, "is_repeated") else f.label == T.LABEL_REPEATED
    return {f.name: (f.number, f.type, repeated(f)) for f in descriptor.fields}


def assert_has_fields(message: str, expected: dict[str, tuple[int, int, bool]]) -> None:
    """The contract fixes these fields (number, type, repeated); messages may grow others."""
    got = fields(message)
    assert {name: got.get(name) for name in expected} == expected


def test_package_and_service() -> None:
    assert refiner_pb2.DESCRIPTOR.package == "gmflow.v1"
    service = refiner_pb2.DESCRIPTOR.services_by_name["PoseRefiner"]
    methods = {m.name: (m.input_type.name, m.output_type.name, m.client_streaming, m.server_streaming)
               for m in service.methods}
    assert methods["RefinePose"] == ("RefinePoseRequest", "RefinePoseResponse", False, False)
    assert methods["RefinePoses"] == ("RefinePosesRequest", "RefinePosesResponse", False, False)
    assert methods["ListObjects"] == ("ListObjectsRequest", "ListObjectsResponse", False, False)
    assert methods["TrackPose"] == ("TrackPoseRequest", "TrackPoseResponse", True, True)


def test_refine_pose_request_fields() -> None:
    assert_has_fields("RefinePoseRequest", {
        "object_id": (1, T.TYPE_STRING, False),
        "image": (2, T.TYPE_MESSAGE, False),
        "camera": (3, T.TYPE_MESSAGE, False),
        "initial_pose": (4, T.TYPE_MESSAGE, False),
        "iterations": (5, T.TYPE_UINT32, False),
        "return_trace": (6, T.TYPE_BOOL, False),
    })
    descriptor = refiner_pb2.RefinePoseRequest.DESCRIPTOR
    assert descriptor.fields_by_name["image"].message_type.name == "Image"
    assert descriptor.fields_by_name["camera"].message_type.name == "CameraIntrinsics"
    assert descriptor.fields_by_name["initial_pose"].message_type.name == "Pose"


def test_image_is_a_oneof_of_encoded_or_raw() -> None:
    assert_has_fields("Image", {"encoded": (1, T.TYPE_BYTES, False), "raw": (2, T.TYPE_MESSAGE, False)})
    descriptor = refiner_pb2.Image.DESCRIPTOR
    assert [f.name for f in descriptor.oneofs_by_name["data"].fields][:2] == ["encoded", "raw"]
    assert descriptor.fields_by_name["raw"].message_type.name == "RawImage"
    image = refiner_pb2.Image(encoded=b"png")
    image.raw.width = 2  # setting one member clears the other
    assert image.WhichOneof("data") == "raw" and image.encoded == b""


def test_raw_image_camera_and_pose_fields() -> None:
    assert_has_fields("RawImage", {"width": (1, T.TYPE_UINT32, False), "height": (2, T.TYPE_UINT32, False),
                                   "rgb8": (3, T.TYPE_BYTES, False)})
    assert_has_fields("CameraIntrinsics", {name: (i, T.TYPE_DOUBLE, False)
                                           for i, name in enumerate(("fx", "fy", "cx", "cy"), start=1)})
    assert_has_fields("Pose", {"rotation": (1, T.TYPE_DOUBLE, True), "translation": (2, T.TYPE_DOUBLE, True)})


def test_refine_pose_response_fields() -> None:
    assert_has_fields("RefinePoseResponse", {"pose": (1, T.TYPE_MESSAGE, False), "trace": (2, T.TYPE_MESSAGE, True)})
    got = fields("RefinePoseResponse")
    assert refiner_pb2.RefinePoseResponse.DESCRIPTOR.fields_by_name["timings"].message_type.name == "StageTimings"
    assert "score" in got


def test_a_request_round_trips_on_the_wire() -> None:
    request = refiner_pb2.RefinePoseRequest(
        object_id="1", image=refiner_pb2.Image(raw=refiner_pb2.RawImage(width=1, height=1, rgb8=b"\x01\x02\x03")),
        camera=refiner_pb2.CameraIntrinsics(fx=572.4, fy=573.6, cx=325.3, cy=242.0),
        initial_pose=refiner_pb2.Pose(rotation=[1, 0, 0, 0, 1, 0, 0, 0, 1], translation=[0.0, 0.1, 0.6]),
        iterations=4, return_trace=True)
    wire = request.SerializeToString()
    assert wire[:3] == b"\x0a\x011"  # field 1, length-delimited, "1"
    assert refiner_pb2.RefinePoseRequest.FromString(wire) == request
