"""Server configuration precedence: defaults < ``GMFLOW_*`` environment < command-line flags."""

from __future__ import annotations

import argparse
import pytest

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.config import REPO_ROOT, ServerConfig, add_arguments, config_from
from service.server import create_server
from tests.support import ServerProcess


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_defaults_run_the_shipped_model_on_the_demo_objects(monkeypatch):
    monkeypatch.delenv("GMFLOW_HOME", raising=False)  # the container's install root
    cfg = config_from(parse(), environ={})
    assert cfg == ServerConfig()
    assert cfg.port == 50051 and cfg.metrics_port == 9090
    assert cfg.workers >= 1 and cfg.queue_size >= 0
    assert cfg.model == str(REPO_ROOT / "models" / "gmflow-small")
    assert cfg.objects == str(REPO_ROOT / "objects" / "demo")
    assert cfg.tls_cert == cfg.tls_key == cfg.tls_client_ca == ""
    assert cfg.providers == ["CPUExecutionProvider"]


def test_environment_overrides_defaults():
    env = {"GMFLOW_PORT": "6000", "GMFLOW_WORKERS": "5", "GMFLOW_GRACE_S": "2.5", "GMFLOW_LOG_JSON": "true",
           "GMFLOW_MODEL": "/srv/model", "GMFLOW_ORT_PROVIDERS": "CUDAExecutionProvider, CPUExecutionProvider",
           "GMFLOW_WARMUP": "0"}
    cfg = config_from(parse(), environ=env)
    assert (cfg.port, cfg.workers, cfg.grace_s, cfg.log_json, cfg.model, cfg.warmup) == \
        (6000, 5, 2.5, True, "/srv/model", False)
    assert cfg.providers == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert cfg.queue_size == ServerConfig().queue_size  # untouched fields keep their default


def test_flags_override_environment():
    env = {"GMFLOW_PORT": "6000", "GMFLOW_WORKERS": "5", "GMFLOW_LOG_JSON": "true", "GMFLOW_QUEUE_SIZE": "3"}
    cfg = config_from(parse("--port", "7000", "--workers", "1", "--log-json", "false"), environ=env)
    assert (cfg.port, cfg.workers, cfg.log_json) == (7000, 1, False)
    assert cfg.queue_size == 3  # from the environment: no flag given


def test_gmflow_home_moves_the_default_model_and_objects(monkeypatch, tmp_path):
    monkeypatch.setenv("GMFLOW_HOME", str(tmp_path))
    cfg = config_from(parse(), environ={})
    assert (cfg.model, cfg.objects) == (str(tmp_path / "models" / "gmflow-small"), str(tmp_path / "objects" / "demo"))


def test_the_environment_defaults_to_os_environ(monkeypatch):
    monkeypatch.setenv("GMFLOW_MAX_ITERATIONS", "33")
    assert config_from(parse()).max_iterations == 33
    assert config_from(None).max_iterations == 33


@pytest.mark.parametrize(("env", "message"), [({"GMFLOW_WORKERS": "two"}, "invalid literal"),
                                              ({"GMFLOW_LOG_JSON": "maybe"}, "not a boolean")])
def test_malformed_environment_values_are_errors(env, message):
    with pytest.raises((ValueError, argparse.ArgumentTypeError), match=message):
        config_from(parse(), environ=env)


def test_malformed_flags_are_usage_errors():
    with pytest.raises(SystemExit):
        parse("--workers", "two")


@pytest.mark.parametrize("default_passes, max_passes", [(0, 4), (5, 4), (1, 0)])
def test_passes_outside_one_to_the_maximum_are_refused_at_startup(default_passes, max_passes):
    cfg = ServerConfig(port=0, metrics_port=-1, default_passes=default_passes, max_passes=max_passes)
    with pytest.raises(ValueError, match="--default-passes|--max-passes"):
        create_server(cfg)


@pytest.mark.parametrize("default_polish, max_polish", [(4, 3), (1, 0)])
def test_a_polish_default_above_the_maximum_is_refused_at_startup(default_polish, max_polish):
    cfg = ServerConfig(port=0, metrics_port=-1, default_polish_iterations=default_polish,
                       max_polish_iterations=max_polish)
    with pytest.raises(ValueError, match="--default-polish-iterations"):
        create_server(cfg)


@pytest.mark.parametrize("field, value, flag", [("pass_answer", "first", "--pass-answer"),
                                               ("pass_stop_score", 1.5, "--pass-stop-score")])
def test_a_pass_policy_out_of_its_range_is_refused_at_startup(field, value, flag):
    with pytest.raises(ValueError, match=flag):
        create_server(ServerConfig(port=0, metrics_port=-1, **{field: value}))


def test_an_unknown_pose_readout_is_refused_at_startup():
    with pytest.raises(ValueError, match="--pose-readout: pose readout 'ouija'"):
        create_server(ServerConfig(port=0, metrics_port=-1, pose_readout="ouija"))


def test_gmflow_serve_applies_the_same_precedence(shipped_model_dir):
    """The real server: an environment value is used, and a flag beats the environment."""
    env = {"GMFLOW_MAX_ITERATIONS": "7", "GMFLOW_MAX_OBJECTS_PER_REQUEST": "5", "GMFLOW_MAX_BATCH": "3",
           "GMFLOW_PASS_ANSWER": "last"}
    with ServerProcess("--max-iterations", "9", model=shipped_model_dir, workers=1, env=env) as proc:
        with proc.channel() as channel:
            info = pb_grpc.PoseRefinerStub(channel).GetServerInfo(pb.GetServerInfoRequest(), timeout=10)
    assert info.max_iterations == 9
    assert info.max_objects_per_request == 5
    assert (info.workers, info.queue_size) == (1, ServerConfig().queue_size)  # what admission runs with
    assert (info.max_batch, info.max_batch_delay_ms) == (3, pytest.approx(ServerConfig().max_batch_delay_ms))
    assert (info.pass_answer, info.pass_stop_score) == ("last", pytest.approx(ServerConfig().pass_stop_score))
