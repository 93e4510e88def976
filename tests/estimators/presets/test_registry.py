"""The one preset registry: every preset declares stages, needs and a dev-set status; ``predict --help`` and
``info --methods`` print that table; the retired method names fail with the new name."""

import pytest

from partpose.cli.main import main
from partpose.errors import InputError
from partpose.estimators.presets import RETIRED, get_preset, list_presets, methods_table
from partpose.estimators.presets.registry import _PRESETS

BUILTIN = {"rgbd-registration", "rgbd-registration+refine", "rgb-dense", "rgb-dense+refine", "rgb-keypoint",
           "rgb-keypoint+refine", "yolo-keypoints", "yolo-keypoints+refine", "rgb-keypoint-zoom",
           "rgb-keypoint-zoom+refine", "rgb-template+refine", "rgb-template-detector+refine",
           "rgb-template-both+refine"}


def test_every_builtin_preset_declares_stages_needs_and_status():
    assert BUILTIN <= set(list_presets())
    for name in BUILTIN:
        p = get_preset(name)
        assert p.stages and p.status and p.needs, name
        assert name.endswith("+refine") == p.stages.endswith("-> verify"), name
    assert get_preset("rgbd-registration+refine").needs == "depth, no network"
    assert get_preset("rgb-dense").needs == "RGB, keypoint net + dense net"
    assert get_preset("rgb-keypoint-zoom").needs.endswith("(--weights)")  # no zoom weights are shipped
    assert "7/8 right" in get_preset("rgbd-registration+refine").status
    for name in ("rgb-dense+refine", "rgb-keypoint+refine", "rgb-template+refine"):  # trained on 2 cores
        assert get_preset(name).status.startswith("returns nothing confident today"), name


def test_table_lists_every_preset_in_registry_order():
    table = methods_table().splitlines()
    assert table[0].split() == ["method", "needs", "status", "(dev", "set)"]
    rows = [ln.split()[0] for ln in table[1:-1] if not ln.startswith(" ")]
    assert rows == list(_PRESETS)
    assert rows[0] == "rgbd-registration+refine"  # the default with depth comes first
    assert sum(ln.lstrip().startswith("stages: ") for ln in table) == len(rows)


@pytest.mark.parametrize("old", sorted(RETIRED))
def test_retired_names_fail_naming_the_new_one(old, tmp_path, capsys):
    assert RETIRED == {"keypoint": "rgb-keypoint", "dense": "rgb-dense", "registration": "rgbd-registration"}
    with pytest.raises(InputError, match=f"'{old}' is gone: use '{RETIRED[old]}'"):
        get_preset(old)
    assert old not in list_presets()
    rc = main(["predict", "--method", old, "--image", str(tmp_path / "none.png"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and f"use '{RETIRED[old]}'" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_predict_help_and_info_methods_print_the_table(capsys):
    with pytest.raises(SystemExit) as e:
        main(["predict", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "methods (--method):\n" + methods_table() in out
    assert "{" not in out.split("--method")[1].split("\n")[0]  # no argparse choices list, so no alias in it
    assert main(["info", "--methods"]) == 0
    assert capsys.readouterr().out.strip() == methods_table()
    assert main(["info"]) == 2  # neither a models folder nor --methods


def test_readme_method_table_is_the_registry():
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[3] / "README.md").read_text()
    rows = [ln for ln in readme.splitlines() if ln.startswith("| `") and ln.count(" | ") == 2]
    assert rows == [f"| `{p.name}` | {p.needs} | {p.status} |" for p in _PRESETS.values()]


def test_the_shipped_assets_are_found_from_the_stage_folders():
    """The default weights and the verifier calibration are read relative to their modules, one folder deeper now."""
    from pathlib import Path

    import partpose
    from partpose.estimators.coarse.dense import DEFAULT_DENSE_WEIGHTS
    from partpose.estimators.coarse.keypoint import DEFAULT_WEIGHTS
    from partpose.estimators.detect.detector import DEFAULT_DETECTOR_WEIGHTS
    from partpose.estimators.presets.stages import DEFAULT_ZOOM_WEIGHTS
    from partpose.estimators.verify.verifier import DEFAULT_CALIBRATION

    for p in (DEFAULT_DENSE_WEIGHTS, DEFAULT_WEIGHTS, DEFAULT_DETECTOR_WEIGHTS, DEFAULT_CALIBRATION):
        assert p.is_file() and p.relative_to(Path(partpose.__file__).parent).parts[0] == "assets", p
    assert DEFAULT_ZOOM_WEIGHTS.parent == DEFAULT_WEIGHTS.parent and DEFAULT_ZOOM_WEIGHTS.parent.is_dir()
