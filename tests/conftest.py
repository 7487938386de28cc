"""Session fixtures shared by the suite (helpers live in tests/support.py)."""

from __future__ import annotations

import os

import pytest

from tests.support import DEMO_OBJECTS, ServerProcess, model_dir

# Headless OpenGL for every test process (the service sets the same default lazily).
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@pytest.fixture(scope="session")
def demo_catalog():
    from service.catalog import ObjectCatalog

    return ObjectCatalog(DEMO_OBJECTS)


@pytest.fixture(scope="session")
def shipped_model_dir():
    return model_dir()


@pytest.fixture(scope="module")
def server(shipped_model_dir):
    """One real server subprocess per test module (plaintext, free ports)."""
    with ServerProcess(model=shipped_model_dir) as proc:
        yield proc
