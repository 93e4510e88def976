import argparse
from dataclasses import dataclass
from pathlib import Path

import pytest

from partpose.cli.config import add_dataclass_arguments, arg, config_from_namespace


@dataclass(frozen=True)
class _Cfg:
    data: Path = arg(help="input", positional=True)
    out: Path | None = arg(None, help="output")
    ids: list[int] | None = arg(None, help="ids")
    crop: tuple[int, ...] = arg((160, 128), help="crop")
    fast: bool = arg(False, help="fast")
    lr: float = arg(1e-3, help="lr")


def _parse(argv):
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, _Cfg)
    return config_from_namespace(_Cfg, p.parse_args(argv))


def test_optional_and_list_fields_are_typed():
    c = _parse(["in", "--out", "o", "--ids", "1", "5", "--crop", "64", "32", "--fast", "--lr", "0.5"])
    assert c.data == Path("in") and c.out == Path("o")
    assert c.ids == [1, 5] and c.crop == (64, 32) and c.fast is True and c.lr == 0.5


def test_defaults_and_bad_values():
    c = _parse(["in"])
    assert c.out is None and c.ids is None and c.crop == (160, 128) and c.fast is False
    with pytest.raises(SystemExit):
        _parse(["in", "--ids", "x"])
