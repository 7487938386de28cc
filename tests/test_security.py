"""Security properties: oversized and decompression-bomb inputs are refused before decoding,
mesh paths cannot leave the objects folder, weights are never unpickled from untrusted files,
and mTLS refuses clients without a valid certificate."""

from __future__ import annotations

import json
import pickle
import shutil
import struct
import zlib
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.catalog import ObjectCatalog
from service.errors import ModelError
from tests.support import DEMO_OBJECTS, ServerProcess, make_pki, make_scenes, refine_request, scrape_metrics

MAX_MESSAGE_MB = 1
TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def server(shipped_model_dir):
    with ServerProcess("--max-message-mb", str(MAX_MESSAGE_MB), model=shipped_model_dir, workers=1) as proc:
        yield proc


@pytest.fixture(scope="module")
def stub(server):
    with server.channel(options=[("grpc.max_send_message_length", 64 * 2**20)]) as channel:
        yield pb_grpc.PoseRefinerStub(channel)


@pytest.fixture(scope="module")
def scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=71)[0]


# ----------------------------------------------------------------------------- oversized input


def _started(server: ServerProcess) -> float:
    return scrape_metrics(server.metrics_url).value("grpc_server_started_total", grpc_method="RefinePose")


def test_oversized_message_is_refused_by_the_transport(server, stub, scene):
    before, rss_before = _started(server), server.rss_bytes()
    huge = pb.Image(raw=pb.RawImage(width=1500, height=1000, rgb8=bytes(1500 * 1000 * 3)))  # 4.5 MB
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePose(refine_request(scene, image=huge), timeout=TIMEOUT_S)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert _started(server) == before  # no handler ran: nothing was parsed or decoded
    assert server.rss_bytes() - rss_before < 32 * 2**20
    assert stub.RefinePose(refine_request(scene), timeout=TIMEOUT_S).iterations_run > 0


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def decompression_bomb_png(width: int, height: int) -> bytes:
    """A tiny PNG whose header declares ``width`` x ``height`` RGB pixels (all black): a
    decoder that trusts it allocates width * height * 3 bytes."""
    row = b"\x00" + bytes(3 * width)  # filter byte + pixels
    data = zlib.compress(row * 64, 9)  # the first rows only; a real bomb streams the rest
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", data) + _png_chunk(b"IEND", b"")


def test_decompression_bomb_is_refused_from_its_header(server, stub, scene):
    bomb = decompression_bomb_png(30000, 30000)  # 2.7 GB if decoded
    assert len(bomb) < MAX_MESSAGE_MB * 2**20
    rss_before = server.rss_bytes()
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePose(refine_request(scene, image=pb.Image(encoded=bomb)), timeout=TIMEOUT_S)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith("image.encoded") and "exceeds the limit" in err.value.details()
    assert server.rss_bytes() - rss_before < 32 * 2**20


# ----------------------------------------------------------------------------- mesh paths


@pytest.fixture()
def objects_with_escaping_mesh(tmp_path) -> Path:
    """A BOP folder whose obj_000001.ply is a symlink to a mesh outside the folder."""
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(DEMO_OBJECTS / "obj_000001.ply", outside / "secret.ply")
    folder = tmp_path / "objects"
    folder.mkdir()
    info = json.loads((DEMO_OBJECTS / "models_info.json").read_text())
    (folder / "models_info.json").write_text(json.dumps({"1": info["1"]}))
    (folder / "obj_000001.ply").symlink_to(outside / "secret.ply")
    return folder


def test_catalog_refuses_a_mesh_symlink_leaving_the_folder(objects_with_escaping_mesh):
    with pytest.raises(ModelError, match="outside"):
        ObjectCatalog(objects_with_escaping_mesh)


@pytest.mark.parametrize("object_id", ["../../etc/passwd", "/etc/passwd", "1/../../x", "..", "1.ply"])
def test_catalog_refuses_object_ids_that_are_not_bop_integers(tmp_path, object_id):
    info = json.loads((DEMO_OBJECTS / "models_info.json").read_text())
    (tmp_path / "models_info.json").write_text(json.dumps({object_id: info["1"]}))
    with pytest.raises(ModelError, match="integers"):
        ObjectCatalog(tmp_path)


def test_server_with_an_escaping_mesh_fails_cleanly(shipped_model_dir, objects_with_escaping_mesh):
    proc = ServerProcess(model=shipped_model_dir, objects=objects_with_escaping_mesh, workers=1)
    exit_code, statuses, log = proc.run_until_exit()
    assert exit_code != 0
    assert health_pb2.HealthCheckResponse.SERVING not in statuses
    assert "outside" in log and "secret.ply" in log


@pytest.mark.parametrize("object_id", ["../1", "/etc/passwd", "obj_000001", "1/../1"])
def test_path_like_object_ids_are_unknown_objects(stub, scene, object_id):
    with pytest.raises(grpc.RpcError) as err:
        stub.RefinePose(refine_request(scene, object_id=object_id), timeout=TIMEOUT_S)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


# ----------------------------------------------------------------------------- pickles


class _CreatesFileWhenUnpickled:
    """Unpickling this calls ``open(marker, "w")``: the proof that a loader executed code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


def test_load_checkpoint_refuses_a_malicious_pickle(tmp_path):
    import torch  # noqa: PLC0415 - the training extra, installed with the test tools

    from model_export.train import load_checkpoint  # noqa: PLC0415

    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"model": {"w": torch.zeros(2)}, "payload": _CreatesFileWhenUnpickled(marker)}, evil)
    with pytest.raises(pickle.UnpicklingError):
        load_checkpoint(evil)
    assert not marker.exists()

    honest = tmp_path / "honest.pt"
    torch.save({"model": {"w": torch.ones(2)}, "step": 3, "model_config": {"name": "x"}}, honest)
    ckpt = load_checkpoint(honest)
    assert ckpt["step"] == 3 and float(ckpt["model"]["w"].sum()) == 2.0


def test_server_never_unpickles_files_of_the_model_folder(shipped_model_dir, tmp_path):
    """The server loads only the sha256-checked .onnx files: a malicious checkpoint.pt beside
    them is never opened, and torch is not even loaded into the process."""
    import torch  # noqa: PLC0415

    model = tmp_path / "model"
    shutil.copytree(shipped_model_dir, model)
    marker = tmp_path / "pwned"
    torch.save({"model": _CreatesFileWhenUnpickled(marker)}, model / "checkpoint.pt")
    with ServerProcess(model=model, workers=1) as proc:
        assert proc.health() == health_pb2.HealthCheckResponse.SERVING
        maps = Path(f"/proc/{proc.proc.pid}/maps").read_text()
    assert not marker.exists()
    assert "libtorch" not in maps


# ----------------------------------------------------------------------------- mTLS


@pytest.fixture(scope="module")
def mtls_server(shipped_model_dir, tmp_path_factory):
    pki = make_pki(tmp_path_factory.mktemp("pki"))
    with ServerProcess("--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
                       "--tls-client-ca", str(pki.ca_cert), model=shipped_model_dir, workers=1,
                       credentials=pki.channel_credentials()) as proc:
        yield proc, pki


@pytest.mark.parametrize("client", ["no certificate", "certificate from another CA", "plaintext"])
def test_mtls_refuses_clients_without_a_valid_certificate(mtls_server, client):
    proc, pki = mtls_server
    credentials = {"no certificate": pki.channel_credentials(client=False),
                   "certificate from another CA": pki.channel_credentials(rogue=True),
                   "plaintext": None}[client]
    channel = grpc.secure_channel(proc.target, credentials) if credentials else grpc.insecure_channel(proc.target)
    with channel, pytest.raises(grpc.RpcError) as err:
        pb_grpc.PoseRefinerStub(channel).GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE
    with grpc.secure_channel(proc.target, pki.channel_credentials()) as good:
        assert pb_grpc.PoseRefinerStub(good).GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S).model
