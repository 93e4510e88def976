"""Typed frozen dataclass configs -> argparse, so every CLI verb is ``main(config)``.

A field's one-line doc comes from ``field(metadata={"help": ...})``; positional arguments are fields with
``metadata={"positional": True}``. Field names map to ``--kebab-case`` flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from pathlib import Path


def arg(default=dataclasses.MISSING, help: str = "", positional: bool = False, flag: str | None = None, choices=None):
    """A config field with CLI help. ``flag`` overrides the flag name (e.g. ``"--out"``)."""
    md = {"help": help, "positional": positional, "flag": flag, "choices": choices}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=md)
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda d=default: type(d)(d), metadata=md)
    return dataclasses.field(default=default, metadata=md)


def _base_type(tp):
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X] and X | None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _base_type(args[0])[0], True
    return tp, False


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, optional = _base_type(hints[f.name])
        md = f.metadata
        help_ = md.get("help", "")
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None
        )
        kw = {"help": help_ + (f" (default: {default})" if has_default and default not in (None, False) else "")}
        if md.get("choices"):
            kw["choices"] = md["choices"]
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
        origin = typing.get_origin(tp)
        if origin in (list, tuple):
            inner = typing.get_args(tp)[0] if typing.get_args(tp) else str
            kw["nargs"] = "+"
            kw["type"] = inner
        elif tp in (int, float, str, Path):
            kw["type"] = tp
        parser.add_argument(*names, **kw)


def config_from_namespace(cls, ns: argparse.Namespace):
    vals = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)}
    hints = typing.get_type_hints(cls)
    for k, v in list(vals.items()):
        tp, _ = _base_type(hints[k])
        if typing.get_origin(tp) is tuple and v is not None:
            vals[k] = tuple(v)
        if tp is Path and v is not None:
            vals[k] = Path(v)
    return cls(**vals)
