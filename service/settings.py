"""Config dataclasses as settings: each setting defined once, flags and checks derived from it.

A field made with :func:`setting` carries its help text, its bounds and (for the server) the
``ServerInfo`` field that reports it in the field's metadata.  :func:`add_arguments` turns any
config dataclass into one flag per field (``foo_bar`` -> ``--foo-bar``, help from the metadata,
the default shown), :func:`from_arguments` reads it back (defaults < environment < flags) and
:func:`check_bounds` refuses a value outside its bounds naming the flag.  The server, training
and evaluation configs all go through here.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import MISSING, Field, field, fields
from typing import Any, Callable, Mapping


def setting(default: Any = MISSING, *, help: str, default_factory: Callable[[], Any] | Any = MISSING,  # noqa: A002
            minimum: float | None = None, maximum: float | None = None, choices: tuple | None = None,
            server_info: str = "") -> Any:
    """A dataclass field with its help text and bounds; ``server_info`` names the ``ServerInfo``
    field that reports its effective value."""
    metadata = {"help": help, "minimum": minimum, "maximum": maximum, "choices": choices, "server_info": server_info}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def parse_bool(s: str) -> bool:
    """A flag or environment value as a boolean; anything but the usual spellings is refused."""
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off", ""):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {s!r}")


def flag_of(name: str) -> str:
    return "--" + name.replace("_", "-")


def _value_parser(default: Any) -> Callable[[str], Any]:
    """How a flag's text becomes a value of the default's type: booleans strictly, tuples as
    comma-separated values of their first element's type."""
    if isinstance(default, bool):
        return parse_bool
    if isinstance(default, tuple):
        element = _value_parser(default[0]) if default else str

        def parse_tuple(s: str) -> tuple:
            try:
                return tuple(element(x.strip()) for x in s.split(",") if x.strip())
            except ValueError as exc:
                raise argparse.ArgumentTypeError(f"not a comma-separated list of {type(default[0]).__name__}: "
                                                 f"{s!r}") from exc
        return parse_tuple
    return type(default)


def _flag_fields(instance: Any) -> list[tuple[Field, Any]]:
    """The fields that are flags (a dict field is not) and their values in ``instance``."""
    return [(f, getattr(instance, f.name)) for f in fields(instance) if not isinstance(getattr(instance, f.name), dict)]


def _shown(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else repr(value)


def add_arguments(parser: argparse.ArgumentParser, cls: type, env_prefix: str = "") -> None:
    """One flag per field of ``cls``.  Flags default to None, so that :func:`from_arguments` can
    tell a flag given from one left out (the environment then decides)."""
    defaults = cls()
    for f, default in _flag_fields(defaults):
        parts = [f.metadata.get("help", "")]
        if env_prefix:
            parts.append(f"env {env_prefix}{f.name.upper()}")
        parts.append(f"default: {_shown(default)}")
        kwargs: dict[str, Any] = {"type": _value_parser(default), "default": None,
                                  "help": "; ".join(p for p in parts if p).replace("%", "%%")}
        if isinstance(default, bool):  # "--flag" alone means true; "--flag false" is accepted too
            kwargs.update(nargs="?", const=True, metavar="BOOL")
        if f.metadata.get("choices"):
            kwargs["choices"] = f.metadata["choices"]
        parser.add_argument(flag_of(f.name), **kwargs)


def from_arguments(cls: type, args: argparse.Namespace | None = None, environ: Mapping[str, str] | None = None,
                   env_prefix: str = "") -> Any:
    """An instance of ``cls``: its defaults, then ``<env_prefix><FIELD>`` variables of
    ``environ`` (when a prefix is given), then the flags given in ``args``."""
    cfg = cls()
    for f, default in _flag_fields(cfg):
        if env_prefix:
            text = (os.environ if environ is None else environ).get(env_prefix + f.name.upper())
            if text is not None:
                try:
                    setattr(cfg, f.name, _value_parser(default)(text))
                except (ValueError, argparse.ArgumentTypeError) as exc:
                    raise ValueError(f"{env_prefix}{f.name.upper()}: {exc}") from None
        if args is not None and getattr(args, f.name, None) is not None:
            setattr(cfg, f.name, getattr(args, f.name))
    return cfg


def check_bounds(instance: Any) -> None:
    """Raise ValueError naming the flag of the first field outside its declared bounds."""
    for f, value in _flag_fields(instance):
        low, high, choices = f.metadata.get("minimum"), f.metadata.get("maximum"), f.metadata.get("choices")
        if choices and value not in choices:
            raise ValueError(f"{flag_of(f.name)} {value!r} must be one of {', '.join(map(repr, choices))}")
        if low is not None and value < low or high is not None and value > high:
            span = f"in {low}..{high}" if low is not None and high is not None else \
                f">= {low}" if low is not None else f"<= {high}"
            raise ValueError(f"{flag_of(f.name)} {value!r} must be {span}")
