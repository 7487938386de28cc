"""TLS and mutual TLS with certificates made in the test (openssl CLI): authenticated clients
are served; clients without a valid certificate, and plaintext clients, are refused."""

from __future__ import annotations

import grpc
import pytest
from grpc_health.v1 import health_pb2

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.client import PoseRefinerClient
from tests.support import Pki, ServerProcess, make_pki, make_scenes, refine_request

REFUSED_TIMEOUT_S = 10.0


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def mtls_server(shipped_model_dir, pki):
    """Clients must present a certificate signed by the test CA."""
    with ServerProcess("--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
                       "--tls-client-ca", str(pki.ca_cert), model=shipped_model_dir, workers=1,
                       credentials=pki.channel_credentials()) as proc:
        yield proc


@pytest.fixture(scope="module")
def tls_server(shipped_model_dir, pki):
    """Server-authenticated TLS only (no client certificate asked for)."""
    with ServerProcess("--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
                       model=shipped_model_dir, workers=1,
                       credentials=pki.channel_credentials(client=False)) as proc:
        yield proc


def list_objects(target: str, credentials: grpc.ChannelCredentials | None) -> list:
    channel = grpc.secure_channel(target, credentials) if credentials else grpc.insecure_channel(target)
    with channel:
        stub = pb_grpc.PoseRefinerStub(channel)
        return list(stub.ListObjects(pb.ListObjectsRequest(), timeout=REFUSED_TIMEOUT_S).objects)


def assert_refused(target: str, credentials: grpc.ChannelCredentials | None) -> None:
    with pytest.raises(grpc.RpcError) as err:
        list_objects(target, credentials)
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE, err.value.details()


def test_mtls_client_with_a_certificate_is_served(mtls_server, pki, demo_catalog):
    assert [o.object_id for o in list_objects(mtls_server.target, pki.channel_credentials())] == demo_catalog.ids()
    scene = make_scenes(demo_catalog, 1, seed=3)[0]
    with grpc.secure_channel(mtls_server.target, pki.channel_credentials()) as channel:
        resp = pb_grpc.PoseRefinerStub(channel).RefinePose(refine_request(scene), timeout=30)
    assert resp.iterations_run > 0


def test_service_client_speaks_mtls(mtls_server, pki):
    with PoseRefinerClient(mtls_server.target, tls_ca=str(pki.ca_cert), tls_cert=str(pki.client_cert),
                           tls_key=str(pki.client_key)) as client:
        client.wait_ready(30)
        assert client.server_info().model
        assert client.list_objects()


def test_mtls_refuses_a_tls_client_without_certificate(mtls_server, pki):
    assert_refused(mtls_server.target, pki.channel_credentials(client=False))


def test_mtls_refuses_a_certificate_from_another_ca(mtls_server, pki):
    assert_refused(mtls_server.target, pki.channel_credentials(rogue=True))


def test_mtls_refuses_plaintext(mtls_server):
    assert_refused(mtls_server.target, None)


def test_client_that_does_not_trust_the_server_certificate_is_refused(mtls_server, pki):
    # The system roots do not know the test CA: the client must refuse the server.
    untrusting = grpc.ssl_channel_credentials(private_key=pki.client_key.read_bytes(),
                                              certificate_chain=pki.client_cert.read_bytes())
    assert_refused(mtls_server.target, untrusting)


def test_refused_clients_leave_the_mtls_server_healthy(mtls_server, pki):
    for creds in (None, pki.channel_credentials(client=False), pki.channel_credentials(rogue=True)):
        assert_refused(mtls_server.target, creds)
    assert mtls_server.health() == health_pb2.HealthCheckResponse.SERVING
    assert list_objects(mtls_server.target, pki.channel_credentials())


def test_tls_server_serves_clients_without_certificate_and_refuses_plaintext(tls_server, pki):
    assert list_objects(tls_server.target, pki.channel_credentials(client=False))
    assert_refused(tls_server.target, None)
    with PoseRefinerClient(tls_server.target, tls_ca=str(pki.ca_cert)) as client:
        assert client.server_info().model
