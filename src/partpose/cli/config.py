"""Typed frozen dataclass configs -> argparse, so every CLI verb is ``main(config)``.

A field's one-line doc comes from ``arg(help=...)``; positional arguments are ``arg(positional=True)``. Field names
map to ``--kebab-case`` flags. Supported field types (each also as ``X | None``, where ``None`` means "not given"):

- ``int``, ``float``, ``str`` (``choices=`` restricts it), ``Path`` (an empty string is refused);
- ``bool``: ``--flag`` / ``--no-flag``;
- ``tuple[int, int]`` (any fixed length, one element type): that many values, ``--crop 160 128``;
  ``tuple[T, ...]`` and ``list[T]``: one or more values.

``--help`` shows every default, ``0``, ``0.0``, ``""`` and ``False`` included (``None`` shows as ``none``), unless
the help text already says what the default is (contains "default").
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from pathlib import Path


def arg(default=dataclasses.MISSING, help: str = "", positional: bool = False, flag: str | None = None, choices=None,
        metavar: str | tuple[str, ...] | None = None):
    """A config field with CLI help. ``flag`` overrides the flag name (e.g. ``"--out"``); ``metavar`` names the
    value(s) in ``--help`` (a tuple for fixed-length tuples, e.g. ``("W", "H")``)."""
    md = {"help": help, "positional": positional, "flag": flag, "choices": choices, "metavar": metavar}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=md)
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda d=default: type(d)(d), metadata=md)
    return dataclasses.field(default=default, metadata=md)


def _base_type(tp):
    """``X | None`` -> (X, True); ``X`` -> (X, False)."""
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X] and X | None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"unsupported config field type {tp} (only X | None unions)")
        return _base_type(args[0])[0], True
    return tp, False


def _path(text: str) -> Path:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a path, got an empty string")
    return Path(text)


def _scalar_parser(tp):
    if tp is Path:
        return _path
    if tp in (int, float, str):
        return tp
    raise TypeError(f"unsupported config field type {tp}")


def _sequence(tp) -> tuple[object, int | str] | None:
    """``tuple[int, int]`` -> (int, 2); ``tuple[int, ...]`` / ``list[int]`` -> (int, "+"); other types -> None."""
    origin = typing.get_origin(tp)
    if origin not in (list, tuple):
        return None
    args = typing.get_args(tp) or (str,)
    if origin is list or (len(args) == 2 and args[1] is Ellipsis):
        return args[0], "+"
    if len(set(args)) != 1:
        raise TypeError(f"unsupported config field type {tp}: tuple elements must share one type")
    return args[0], len(args)


def format_default(value) -> str:
    """How a default reads in ``--help``: as it would be typed (``none`` for None, ``""`` for an empty string)."""
    if value is None:
        return "none"
    if isinstance(value, str) and value == "":
        return '""'
    if isinstance(value, (list, tuple)):
        return " ".join(format_default(v) for v in value) if value else "none"
    return str(value)


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, _optional = _base_type(hints[f.name])
        md = f.metadata
        help_ = md.get("help", "")
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None
        )
        if has_default and "default" not in help_.lower():
            help_ += f" (default: {format_default(default)})"
        kw = {"help": help_.replace("%", "%%")}
        if md.get("choices"):
            kw["choices"] = md["choices"]
        if md.get("metavar"):
            kw["metavar"] = md["metavar"]
        if md.get("positional"):
            names = [f.name]
            if has_default:
                kw["nargs"] = "?"
                kw["default"] = default
        else:
            names = [md.get("flag") or "--" + f.name.replace("_", "-")]
            kw["dest"] = f.name
            if has_default:
                kw["default"] = default
            else:
                kw["required"] = True
        if tp is bool:
            if md.get("positional"):
                raise TypeError("bool fields cannot be positional")
            kw["action"] = argparse.BooleanOptionalAction
            parser.add_argument(*names, **kw)
            continue
        seq = _sequence(tp)
        if seq is not None:
            inner, nargs = seq
            kw["type"] = _scalar_parser(inner)
            if md.get("positional") and has_default:
                raise TypeError(f"{f.name}: a positional sequence field cannot have a default")
            kw["nargs"] = nargs
        else:
            kw["type"] = _scalar_parser(tp)
        parser.add_argument(*names, **kw)


def config_from_namespace(cls, ns: argparse.Namespace):
    vals = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)}
    hints = typing.get_type_hints(cls)
    for k, v in list(vals.items()):
        tp, _ = _base_type(hints[k])
        if v is None:
            continue
        origin = typing.get_origin(tp)
        if origin is tuple:
            vals[k] = tuple(v)
        elif origin is list:
            vals[k] = list(v)
        elif tp is Path:
            vals[k] = Path(v)
    return cls(**vals)


def runner(cls, fn):
    """An argparse ``_run`` callback: the namespace -> ``cls`` config -> ``fn(config)``."""

    def run(ns):
        return fn(config_from_namespace(cls, ns))

    return run


def add_subverbs(parser: argparse.ArgumentParser, subverbs, required: bool = True):
    """Sub-verbs ``(name, Config class, main, help)`` of a verb (``partpose calibrate handeye`` ...), each with its
    dataclass arguments. -> the subparsers action."""
    sub = parser.add_subparsers(dest="subverb", metavar="SUBVERB", required=required)
    for name, cls, fn, help_ in subverbs:
        p = sub.add_parser(name, help=help_, description=help_)
        add_dataclass_arguments(p, cls)
        p.set_defaults(_run=runner(cls, fn))
    return sub
