"""Shared test helpers: a real ``gmflow serve`` subprocess on a free port."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gmflow.v1 import refiner_pb2 as pb

T = TypeVar("T")

REPO_ROOT = Path(__file__).resolve().parent.parent
DEMO_OBJECTS = REPO_ROOT / "objects" / "demo"
SHIPPED_MODEL = REPO_ROOT / "models" / "gmflow-small"


_SESSION_TEMPLATES: list[tempfile.TemporaryDirectory] = []


def session_template_cache() -> Path:
    """One contour-template folder for the test process's servers, made on first use: the first
    server builds the demo objects' templates (1.5-3 s each), the others read them back."""
    if not _SESSION_TEMPLATES:
        _SESSION_TEMPLATES.append(tempfile.TemporaryDirectory(prefix="gmflow-test-templates-"))
    return Path(_SESSION_TEMPLATES[0].name)


def model_dir() -> Path:
    """The model the tests run: the shipped one, or ``GMFLOW_TEST_MODEL`` while developing."""
    path = Path(os.environ.get("GMFLOW_TEST_MODEL", SHIPPED_MODEL))
    if not (path / "manifest.json").exists():
        raise FileNotFoundError(f"no exported model at {path} (export one, or set GMFLOW_TEST_MODEL)")
    return path


class ServerProcess:
    """``python -m service.cli serve`` on port 0; the port is read back from ``--port-file``.

    Use as a context manager; ``stop()`` sends SIGTERM and waits for the exit code.
    ``credentials`` are the channel credentials for a TLS server (health checks and
    :meth:`channel` use them); plaintext otherwise.  ``template_cache`` is its
    ``--template-cache`` (default: :func:`session_template_cache`)."""

    def __init__(self, *args: str, model: Path | None = None, objects: Path = DEMO_OBJECTS,
                 env: dict[str, str] | None = None, workers: int = 2, queue_size: int = 8,
                 ort_threads: int = 1, credentials: grpc.ChannelCredentials | None = None,
                 template_cache: Path | None = None) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="gmflow-test-")
        self.port_file = Path(self._tmp.name) / "port"
        self.log_path = Path(self._tmp.name) / "server.log"
        self.cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", "0",
                    "--metrics-port", "0", "--health-port", "0", "--port-file", str(self.port_file),
                    "--model", str(model or model_dir()), "--objects", str(objects),
                    "--workers", str(workers), "--queue-size", str(queue_size),
                    "--ort-threads", str(ort_threads),
                    "--template-cache", str(template_cache or session_template_cache()), *args]
        self.env = {**os.environ, **(env or {})}
        self.credentials = credentials
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.metrics_port = 0
        self.health_port = 0

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    @property
    def metrics_url(self) -> str:
        return f"http://127.0.0.1:{self.metrics_port}/metrics"

    def start(self, wait_serving: bool = True, timeout_s: float = 120.0) -> "ServerProcess":
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=self.env,
                                     cwd=REPO_ROOT)
        deadline = time.monotonic() + timeout_s
        while not (self.port_file.exists() and self.port_file.read_text().endswith("\n")):
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"server did not bind:\n{self.log()}")
            time.sleep(0.05)
        self.port, self.metrics_port, self.health_port = (int(x) for x in self.port_file.read_text().split())
        if wait_serving:
            self.wait_health(health_pb2.HealthCheckResponse.SERVING, deadline - time.monotonic())
        return self

    def channel(self, options: list[tuple[str, object]] | None = None) -> grpc.Channel:
        """A new channel to the server (TLS when the process was given ``credentials``)."""
        if self.credentials is not None:
            return grpc.secure_channel(self.target, self.credentials, options=options)
        return grpc.insecure_channel(self.target, options=options)

    def rss_bytes(self) -> int:
        """Resident memory of the server process (``VmRSS`` of /proc/<pid>/status)."""
        assert self.proc is not None
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024  # reported in kB
        raise RuntimeError("no VmRSS line")

    def health(self, service: str = "", timeout_s: float = 2.0, on_health_port: bool = False) -> int:
        """``Health.Check`` on the main port, or on the plaintext ``--health-port``."""
        with (grpc.insecure_channel(f"127.0.0.1:{self.health_port}") if on_health_port else self.channel()) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout_s).status

    def wait_health(self, status: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self.health() == status:
                    return
            except grpc.RpcError:
                pass
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"health never reached {status}:\n{self.log()}")
            time.sleep(0.1)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def run_until_exit(self, service: str = "", timeout_s: float = 60.0) -> tuple[int, list[int | str], str]:
        """For servers that must fail to start: poll health until the process exits.

        Returns (exit code, every health answer seen — a status or an error code name, the log)."""
        seen: list[int | str] = []
        try:
            self.start(wait_serving=False)
            while self.proc.poll() is None:
                try:
                    seen.append(self.health(service, timeout_s=1))
                except grpc.RpcError as err:
                    seen.append(err.code().name)
                time.sleep(0.05)
            exit_code = self.proc.wait(timeout_s)
            log = self.log()
        finally:
            self.stop()
        return exit_code, seen, log

    def signal(self, signum: int = signal.SIGTERM) -> None:
        assert self.proc is not None
        self.proc.send_signal(signum)

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self._tmp.cleanup()


# ----------------------------------------------------------------------------- polling


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.02) -> T:
    """Poll ``predicate`` until it returns something truthy (returned); TimeoutError naming
    ``what`` otherwise.  Synchronises tests with server state without fixed sleeps."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


# ----------------------------------------------------------------------------- scenes


def make_scenes(catalog, count: int, seed: int = 0, **scene_kwargs) -> list:
    """``count`` generated camera scenes (:func:`service.scenes.make_scene`, 640x480) of the
    catalog's objects, scene ``i`` from seed ``seed + i``; ``scene_kwargs`` go to make_scene."""
    from service.rendering import Renderer  # noqa: PLC0415
    from service.scenes import HEIGHT, WIDTH, make_scene  # noqa: PLC0415

    with Renderer(WIDTH, HEIGHT) as renderer:
        return [make_scene(catalog, renderer, np.random.default_rng(seed + i), **scene_kwargs) for i in range(count)]


def encode_image(image_rgb: np.ndarray, ext: str = ".png", jpeg_quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG or JPEG file bytes."""
    import cv2  # noqa: PLC0415

    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), params)
    assert ok, f"could not encode {ext}"
    return buf.tobytes()


def refine_request(scene, index: int = 0, image: pb.Image | None = None, **fields) -> pb.RefinePoseRequest:
    """A valid RefinePoseRequest for object ``index`` of ``scene`` from its perturbed initial
    pose; the image is sent raw unless ``image`` is given; ``fields`` set other request fields."""
    from service.client import camera_message, image_message, pose_message  # noqa: PLC0415

    values = {"object_id": scene.object_ids[index], "image": image or image_message(scene.image),
              "camera": camera_message(scene.K), "initial_pose": pose_message(scene.poses_init[index]), **fields}
    return pb.RefinePoseRequest(**values)


def pose_error(catalog, object_id: str, pose: np.ndarray, pose_gt: np.ndarray) -> float:
    """ADD(-S) of ``pose`` against ``pose_gt`` (both 4x4 object-to-camera), metres."""
    from service.metrics import add_or_adds  # noqa: PLC0415

    obj = catalog.get(object_id)
    return add_or_adds(pose, pose_gt, obj.points, obj.info.symmetric)


def refine_errors(stub, catalog, scenes, timeout: float) -> tuple[np.ndarray, np.ndarray]:
    """RefinePose on the first object of every scene: ADD(-S) in metres of the initial and of
    the refined poses, one entry per scene."""
    from service.client import pose_array  # noqa: PLC0415

    before, after = [], []
    for scene in scenes:
        resp = stub.RefinePose(refine_request(scene), timeout=timeout)
        object_id, gt = scene.object_ids[0], scene.poses_gt[0]
        before.append(pose_error(catalog, object_id, scene.poses_init[0], gt))
        after.append(pose_error(catalog, object_id, pose_array(resp.pose), gt))
    return np.array(before), np.array(after)


# ----------------------------------------------------------------------------- metrics


class MetricsSnapshot:
    """One scrape of a Prometheus text endpoint: sample values by name and labels."""

    def __init__(self, text: str) -> None:
        from prometheus_client.parser import text_string_to_metric_families  # noqa: PLC0415

        self.text = text
        self.samples = [(s.name, s.labels, s.value) for family in text_string_to_metric_families(text)
                        for s in family.samples]

    def names(self) -> set[str]:
        return {name for name, _, _ in self.samples}

    def value(self, name: str, **labels: str) -> float:
        """Sum of the samples called ``name`` whose labels include ``labels`` (0 if none)."""
        return sum(v for n, lab, v in self.samples if n == name and all(lab.get(k) == x for k, x in labels.items()))

    def label_values(self, name: str, label: str) -> set[str]:
        return {lab[label] for n, lab, _ in self.samples if n == name and label in lab}


def scrape_metrics(url: str, timeout_s: float = 5.0) -> MetricsSnapshot:
    with urllib.request.urlopen(url, timeout=timeout_s) as resp:
        return MetricsSnapshot(resp.read().decode())


# ----------------------------------------------------------------------------- TLS


@dataclass(frozen=True)
class Pki:
    """PEM files of a throw-away PKI: a CA, a server certificate for localhost/127.0.0.1 and a
    client certificate signed by it, and a second, untrusted CA with its own client."""

    ca_cert: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path
    rogue_client_cert: Path
    rogue_client_key: Path

    def channel_credentials(self, client: bool = True, rogue: bool = False) -> grpc.ChannelCredentials:
        """Trust the test CA; present the client (or the rogue client) certificate if asked."""
        cert, key = (self.rogue_client_cert, self.rogue_client_key) if rogue else (self.client_cert, self.client_key)
        return grpc.ssl_channel_credentials(
            root_certificates=self.ca_cert.read_bytes(),
            private_key=key.read_bytes() if client else None,
            certificate_chain=cert.read_bytes() if client else None)


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _make_ca(directory: Path, name: str) -> tuple[Path, Path]:
    key, cert = directory / f"{name}.key", directory / f"{name}.pem"
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", key.name, "-out", cert.name, "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=directory)
    return cert, key


def _make_leaf(directory: Path, name: str, ca: tuple[Path, Path], extensions: str) -> tuple[Path, Path]:
    key, csr, cert, ext = (directory / f"{name}{suffix}" for suffix in (".key", ".csr", ".pem", ".ext"))
    ext.write_text(extensions)
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", key.name,
             "-out", csr.name, "-subj", f"/CN={name}", cwd=directory)
    _openssl("x509", "-req", "-in", csr.name, "-CA", ca[0].name, "-CAkey", ca[1].name, "-CAcreateserial",
             "-out", cert.name, "-days", "2", "-extfile", ext.name, cwd=directory)
    return cert, key


def make_pki(directory: Path) -> Pki:
    """Write a CA, server and client certificates (ECDSA P-256, 2 days) with the openssl CLI."""
    directory.mkdir(parents=True, exist_ok=True)
    ca = _make_ca(directory, "test-ca")
    rogue_ca = _make_ca(directory, "rogue-ca")
    server = _make_leaf(directory, "server", ca,
                        "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n")
    client = _make_leaf(directory, "client", ca, "extendedKeyUsage=clientAuth\n")
    rogue = _make_leaf(directory, "rogue-client", rogue_ca, "extendedKeyUsage=clientAuth\n")
    return Pki(ca_cert=ca[0], server_cert=server[0], server_key=server[1], client_cert=client[0],
               client_key=client[1], rogue_client_cert=rogue[0], rogue_client_key=rogue[1])


def run_healthprobe(*args: str, env: dict[str, str] | None = None,
                    timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """``python -m service.healthprobe ARGS`` as the container runs it; ``env`` is added to
    this process's environment (its default target comes from ``GMFLOW_HEALTH_PORT``)."""
    return subprocess.run([sys.executable, "-m", "service.healthprobe", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=REPO_ROOT, env={**os.environ, **(env or {})})


def closed_port() -> int:
    """A loopback port nothing listens on (bound once by the kernel, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
