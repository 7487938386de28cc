"""The opt-in shipped models, ``models/gmflow-small-192`` and ``models/gmflow-small-256`` (the
same network at larger crops), served end to end: a real ``gmflow serve --model ...``
subprocess, real renders of generated scenes, over a real channel.  The default model's suite
runs against ``models/gmflow-small``; this keeps the opt-in ones working too."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from tests.support import REPO_ROOT, ServerProcess, make_scenes, refine_errors

OPT_IN_MODELS = {"gmflow-small-192": 192, "gmflow-small-256": 256}  # name -> crop side
NUM_SCENES = 12
TIMEOUT_S = 30.0
MIN_GAIN_M = 1e-4


@pytest.fixture(scope="module", params=sorted(OPT_IN_MODELS))
def served(request):
    """(model name, stub) of a server running that model."""
    with ServerProcess(model=REPO_ROOT / "models" / request.param, workers=2) as proc, proc.channel() as channel:
        yield request.param, pb_grpc.PoseRefinerStub(channel)


def test_the_model_serves_at_its_own_crop_size(served):
    name, stub = served
    manifest = json.loads((REPO_ROOT / "models" / name / "manifest.json").read_text())
    info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT_S)
    assert manifest["input_size"] == info.input_size == OPT_IN_MODELS[name]
    assert info.model == manifest["name"] == name


def test_the_model_reduces_add_on_most_scenes(served, demo_catalog):
    _, stub = served
    scenes = make_scenes(demo_catalog, NUM_SCENES, seed=300)
    before, after = refine_errors(stub, demo_catalog, scenes, TIMEOUT_S)
    improved = int(np.sum(after < before - MIN_GAIN_M))
    summary = f"ADD(-S) mm before {np.round(1e3 * before, 1)}, after {np.round(1e3 * after, 1)}"
    assert improved >= 0.8 * len(scenes), f"only {improved}/{len(scenes)} improved; {summary}"
    assert np.median(after) < np.median(before), summary
