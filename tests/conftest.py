"""Session fixtures shared by the suite (helpers live in tests/support.py)."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.catalog import ObjectCatalog
from tests.support import DEMO_OBJECTS, ServerProcess, model_dir

# Reproducible property tests in CI: the same examples every run (a found failure is fixed,
# not re-rolled); HYPOTHESIS_PROFILE=explore draws fresh ones.
settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("explore", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# Headless OpenGL for every test process (the service sets the same default lazily).
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@pytest.fixture(scope="session")
def demo_catalog():
    return ObjectCatalog(DEMO_OBJECTS)


@pytest.fixture(scope="session")
def shipped_model_dir():
    return model_dir()


@pytest.fixture(scope="module")
def server(request, shipped_model_dir):
    """One real server subprocess per test module (plaintext, free ports); a module sets
    ``SERVER_WORKERS`` for another worker count (modules needing other flags define their own)."""
    with ServerProcess(model=shipped_model_dir, workers=getattr(request.module, "SERVER_WORKERS", 2)) as proc:
        yield proc


@pytest.fixture(scope="module")
def stub(server):
    """A PoseRefiner stub on the module's server (a module may define its own, e.g. with other channel options)."""
    with server.channel() as channel:
        yield pb_grpc.PoseRefinerStub(channel)
