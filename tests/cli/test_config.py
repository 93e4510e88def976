import argparse
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

from partpose.cli.config import add_dataclass_arguments, arg, config_from_namespace, format_default


@dataclass(frozen=True)
class _Cfg:
    data: Path = arg(help="input", positional=True)
    out: Path | None = arg(None, help="output")
    ids: list[int] | None = arg(None, help="ids")
    crop: tuple[int, ...] = arg((160, 128), help="crop")
    fast: bool = arg(False, help="fast")
    lr: float = arg(1e-3, help="lr")


@dataclass(frozen=True)
class _Typed:
    """The field types the verbs use, with the defaults that were hidden from --help before."""

    min_score: float = arg(0.0, help="minimum score")
    seed: int = arg(0, help="random seed")
    name: str = arg("", help="a name")
    camera: Path | None = arg(None, help="camera JSON")
    crop: tuple[int, int] = arg((160, 128), help="crop size", metavar=("W", "H"))
    box: tuple[int, int] | None = arg(None, help="box size")
    method: str = arg("keypoint", help="method", choices=["keypoint", "dense"])
    depth: bool = arg(False, help="use depth")
    scale: float | None = arg(None, help="scale factor")
    models: Path | None = arg(None, help="models folder (default: DATA/models)")


def _parser(cls):
    p = argparse.ArgumentParser(prog="t")
    add_dataclass_arguments(p, cls)
    return p


def _parse(argv, cls=_Cfg):
    return config_from_namespace(cls, _parser(cls).parse_args(argv))


def _help(cls) -> str:
    return " ".join(_parser(cls).format_help().split())  # unwrap argparse's line breaks


def _error(argv, capsys, cls=_Typed) -> str:
    with pytest.raises(SystemExit) as e:
        _parse(argv, cls)
    assert e.value.code == 2
    return capsys.readouterr().err


def test_optional_and_list_fields_are_typed():
    c = _parse(["in", "--out", "o", "--ids", "1", "5", "--crop", "64", "32", "--fast", "--lr", "0.5"])
    assert c.data == Path("in") and c.out == Path("o")
    assert c.ids == [1, 5] and c.crop == (64, 32) and c.fast is True and c.lr == 0.5


def test_defaults_and_bad_values():
    c = _parse(["in"])
    assert c.out is None and c.ids is None and c.crop == (160, 128) and c.fast is False
    with pytest.raises(SystemExit):
        _parse(["in", "--ids", "x"])


def test_help_shows_zero_empty_false_and_none_defaults():
    h = _help(_Typed)
    assert "--min-score MIN_SCORE minimum score (default: 0.0)" in h
    assert "--seed SEED random seed (default: 0)" in h
    assert '--name NAME a name (default: "")' in h
    assert "--camera CAMERA camera JSON (default: none)" in h
    assert "--crop W H crop size (default: 160 128)" in h
    assert "--box BOX BOX box size (default: none)" in h
    assert "--depth, --no-depth use depth (default: False)" in h
    assert "(default: keypoint)" in h
    # a help text that states its own default is not given a second one
    assert "models folder (default: DATA/models)" in h and "DATA/models) (default" not in h
    assert format_default(()) == "none" and format_default(Path("a/b")) == "a/b"


def test_typed_fields_parse():
    c = _parse([], _Typed)
    assert (c.min_score, c.seed, c.name, c.camera, c.crop, c.box, c.depth, c.scale) == \
        (0.0, 0, "", None, (160, 128), None, False, None)
    c = _parse(["--camera", "cam.json", "--crop", "96", "64", "--box", "3", "4", "--depth", "--scale", "0.5",
                "--method", "dense", "--min-score", "0.25", "--seed", "7"], _Typed)
    assert isinstance(c.camera, Path) and c.camera == Path("cam.json")
    assert c.crop == (96, 64) and isinstance(c.crop, tuple) and c.box == (3, 4)
    assert c.depth is True and c.scale == 0.5 and c.method == "dense" and c.min_score == 0.25 and c.seed == 7
    assert _parse(["--depth", "--no-depth"], _Typed).depth is False


def test_typed_fields_bad_input_is_a_clear_error(capsys):
    assert "argument --crop: expected 2 arguments" in _error(["--crop", "96"], capsys)
    assert "argument --crop: invalid int value: 'x'" in _error(["--crop", "96", "x"], capsys)
    assert "argument --crop: expected 2 arguments" in _error(["--crop", "96,64"], capsys)  # W H, not W,H
    assert "argument --camera: expected a path, got an empty string" in _error(["--camera", ""], capsys)
    assert "argument --seed: invalid int value: '1.5'" in _error(["--seed", "1.5"], capsys)
    assert "argument --method: invalid choice: 'pnp'" in _error(["--method", "pnp"], capsys)
    assert "argument --scale: invalid float value: 'half'" in _error(["--scale", "half"], capsys)


def test_unsupported_field_types_fail_when_the_parser_is_built():
    @dataclass(frozen=True)
    class Mixed:
        pair: tuple[int, float] = arg((1, 2.0), help="mixed")

    @dataclass(frozen=True)
    class Union:
        x: int | str = arg(0, help="either")

    for cls in (Mixed, Union):
        with pytest.raises(TypeError, match="unsupported config field type"):
            _parser(cls)


# ------------------------------------------------------------------------------------------------ the real verbs
def _verb_help(verb: str, capsys) -> str:
    from partpose.cli.main import main

    with pytest.raises(SystemExit) as e:
        main([verb, "--help"])
    assert e.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_verbs_show_their_zero_defaults(capsys):
    h = _verb_help("train", capsys)
    assert re.search(r"--seed SEED random seed \(default: 0\)", h)
    assert "--limit-images LIMIT_IMAGES train on the first N images only, fixed list (equal- budget comparisons) " \
           "(default: 0)" in h
    assert "--dev-data DEV_DATA BOP dataset whose test split gives the learning curve (never trained on) " \
           "(default: none)" in h
    assert "--crop W H" in h
    h = _verb_help("synth", capsys)
    assert "--stereo-baseline STEREO_BASELINE" in h and "(baseline, mm) (default: 0.0)" in h
    assert "--height HEIGHT image height (0: the camera's) (default: 0)" in h
    assert "--depth-noise, --no-depth-noise" in h and "dropouts (default: False)" in h


def test_train_config_is_typed_and_checks_the_crop(tmp_path, capsys):
    from partpose.cli import train as train_cli
    from partpose.cli.main import main

    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, train_cli.Config)
    c = config_from_namespace(train_cli.Config, p.parse_args(
        ["--data", "d", "--out", "o", "--crop", "96", "64", "--dev-data", "dev", "--input-scale", "0.5"]))
    assert c.data == Path("d") and c.dev_data == Path("dev") and c.models is None
    assert c.crop == (96, 64) and c.input_scale == 0.5
    c = config_from_namespace(train_cli.Config, p.parse_args(["--data", "d", "--out", "o"]))
    assert c.crop is None and c.input_scale is None and c.dev_data is None
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--crop", "100", "64"]) == 2
    assert "--crop needs W H, each a positive multiple of 32; got 100 64" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--config", "dense_lite0",
                 "--crop", "64", "64"]) == 2
    assert "--crop and --input-scale apply to keypoint presets" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run")]) == 2
    assert "data folder not found" in capsys.readouterr().err


_NO_CATALOG_ESTIMATOR = '''
from partpose.estimators.base import PoseEstimates


class NoCatalog:
    def estimate(self, observation, catalog, detections=None):
        return PoseEstimates()
'''


def test_serve_uses_no_path_inside_the_package(tmp_path, monkeypatch, capsys):
    """Without --models and without an estimator catalog, serve looks for ./examples/lmo_mini/models (a checkout)
    and otherwise asks for --models: it never reaches out of the installed package for meshes."""
    from partpose.cli import serve as serve_cli
    from partpose.cli.main import main

    assert not serve_cli.CHECKOUT_MODELS.is_absolute()
    est = tmp_path / "est.py"
    est.write_text(_NO_CATALOG_ESTIMATOR)
    monkeypatch.chdir(tmp_path)
    assert main(["serve", "--no-twin", "--estimator", f"{est}:NoCatalog"]) == 2
    assert "no models folder: pass --models DIR" in capsys.readouterr().err
