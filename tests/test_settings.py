"""Settings defined once: the server's flags, bounds and ServerInfo fields, and the training and
evaluation commands' flags, all derived from their config dataclasses by ``service.settings``."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields

import pytest

from gmflow.v1 import refiner_pb2 as pb
from model_export.evaluation.config import EvalConfig
from model_export.train import TrainConfig
from service import settings
from service.config import ServerConfig, add_arguments, config_from
from service.settings import setting


def server_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser


@dataclass
class Example:
    count: int = setting(3, help="how many", minimum=1, maximum=9)
    ratio: float = setting(0.5, help="a share", minimum=0.0, maximum=1.0)
    sizes: tuple[int, ...] = setting((1, 2), help="sizes")
    on: bool = setting(False, help="a switch")
    kind: str = setting("a", help="which", choices=("a", "b"))


def parse_example(*argv: str, environ: dict | None = None, env_prefix: str = "") -> Example:
    parser = argparse.ArgumentParser()
    settings.add_arguments(parser, Example, env_prefix=env_prefix)
    return settings.from_arguments(Example, parser.parse_args(list(argv)), environ or {}, env_prefix)


def test_flags_read_back_every_kind_of_field():
    assert parse_example() == Example()
    got = parse_example("--count", "4", "--ratio", "0.25", "--sizes", "4,8,16", "--on", "--kind", "b")
    assert got == Example(count=4, ratio=0.25, sizes=(4, 8, 16), on=True, kind="b")
    assert parse_example("--on", "false").on is False


def test_the_environment_sits_between_defaults_and_flags():
    env = {"EX_COUNT": "5", "EX_SIZES": "7", "EX_ON": "yes"}
    assert parse_example(environ=env, env_prefix="EX_") == Example(count=5, sizes=(7,), on=True)
    assert parse_example("--count", "6", environ=env, env_prefix="EX_").count == 6


@pytest.mark.parametrize("argv", [("--on", "flase"), ("--sizes", "1,two"), ("--kind", "c"), ("--count", "x")])
def test_a_malformed_flag_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit):
        parse_example(*argv)
    assert argv[0] in capsys.readouterr().err


def test_a_malformed_environment_value_names_the_variable():
    with pytest.raises(ValueError, match="EX_RATIO"):
        parse_example(environ={"EX_RATIO": "half"}, env_prefix="EX_")


@pytest.mark.parametrize(("value", "message"), [({"count": 0}, "--count 0 must be in 1..9"),
                                                ({"ratio": 1.5}, "--ratio 1.5 must be in 0.0..1.0"),
                                                ({"kind": "z"}, "--kind 'z' must be one of 'a', 'b'")])
def test_bounds_are_checked_and_the_error_names_the_flag(value, message):
    settings.check_bounds(Example())
    with pytest.raises(ValueError, match=message):
        settings.check_bounds(Example(**value))


def test_every_server_setting_has_help_a_flag_and_an_environment_variable():
    text = server_parser().format_help()
    for f in fields(ServerConfig):
        assert f.metadata.get("help"), f"{f.name} has no help text"
        assert "--" + f.name.replace("_", "-") in text and "GMFLOW_" + f.name.upper() in text


@pytest.mark.parametrize(("change", "flag"), [({"workers": 0}, "--workers"), ({"queue_size": -1}, "--queue-size"),
                                              ({"track_lost_score": 1.5}, "--track-lost-score"),
                                              ({"max_streams": -1}, "--max-streams"), ({"port": 70000}, "--port"),
                                              ({"log_level": "LOUD"}, "--log-level"),
                                              ({"default_iterations": 20, "max_iterations": 16}, "--default-iterations"),
                                              ({"tls_cert": "cert.pem"}, "--tls-key"),
                                              ({"tls_client_ca": "ca.pem"}, "--tls-client-ca")])
def test_a_server_setting_out_of_bounds_is_refused_naming_its_flag(change, flag):
    ServerConfig().validate()
    with pytest.raises(ValueError, match=flag):
        ServerConfig(**change).validate()


def test_an_environment_value_out_of_bounds_is_refused_too():
    with pytest.raises(ValueError, match="--workers 0 must be >= 1"):
        config_from(server_parser().parse_args([]), environ={"GMFLOW_WORKERS": "0"}).validate()


def test_server_info_reports_the_effective_settings_under_its_own_field_names():
    cfg = ServerConfig(max_iterations=6, track_iterations=0, pose_readout="")
    served = cfg.effective(model_default_iterations=4, model_pose_readout="flow_pnp_visible_aligned")
    info = served.server_info()
    assert set(info) <= set(pb.ServerInfo.DESCRIPTOR.fields_by_name)
    assert info["default_iterations"] == 4 and info["default_track_iterations"] == 4
    assert info["pose_readout"] == "flow_pnp_visible_aligned"
    pb.ServerInfo(**info)  # every value has its field's type
    # a setting's own default wins over the model's; TrackPose's is capped by the maximum
    capped = ServerConfig(default_iterations=2, max_iterations=6, track_iterations=9).effective(4, "head")
    assert capped.server_info()["default_iterations"] == 2 and capped.server_info()["default_track_iterations"] == 6


def test_training_and_evaluation_flags_come_from_their_configs():
    for cls in (TrainConfig, EvalConfig):
        parser = argparse.ArgumentParser()
        settings.add_arguments(parser, cls)
        assert settings.from_arguments(cls, parser.parse_args([])) == cls()
        text = parser.format_help()
        for f in fields(cls):
            if not isinstance(getattr(cls(), f.name), dict):
                assert "--" + f.name.replace("_", "-") in text, f"{cls.__name__}.{f.name} has no flag"
    parser = argparse.ArgumentParser()
    settings.add_arguments(parser, EvalConfig)
    cfg = settings.from_arguments(EvalConfig, parser.parse_args(["--iterations", "1,4", "--never-worse"]))
    assert cfg.iterations == (1, 4) and cfg.never_worse is True
    parser = argparse.ArgumentParser()
    settings.add_arguments(parser, TrainConfig)
    assert settings.from_arguments(TrainConfig, parser.parse_args(["--betas", "0.8,0.99"])).betas == (0.8, 0.99)


def test_training_settings_carry_help_and_refuse_values_outside_their_bounds(capsys):
    from model_export import train  # noqa: PLC0415

    assert all(f.metadata.get("help") for f in fields(TrainConfig)), "every training setting says what it is"
    with pytest.raises(SystemExit) as exc:
        train.main(["--gamma", "1.5", "--data", "nowhere"])
    assert exc.value.code == 2 and "--gamma 1.5 must be in 0.0..1.0" in capsys.readouterr().err
