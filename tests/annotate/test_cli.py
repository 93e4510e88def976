"""``partpose annotate example`` and the bare ``partpose annotate --sequence ...`` form."""

import json

import pytest

from partpose.cli.main import main


def test_example_writes_a_sequence_with_truth(tmp_path):
    out = tmp_path / "ex"
    rc = main(["annotate", "example", "--out", str(out), "--frames", "3", "--width", "320", "--height", "240",
               "--obj-ids", "1", "--no-depth", "--seed", "2"])
    assert rc == 0
    assert sorted(p.name for p in (out / "rgb").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert not (out / "depth").exists()
    gt = json.loads((out / "truth" / "scene_gt.json").read_text())
    assert sorted(gt) == ["0", "1", "2"] and gt["0"][0]["obj_id"] == 1
    cam = json.loads((out / "camera.json").read_text())
    assert cam["width"] == 320 and cam["cam_K"][0] == pytest.approx(300.0)
    assert json.loads((out / "board.json").read_text())["type"] == "charuco"
    assert (out / "truth" / "results.csv").read_text().startswith("scene_id,im_id,obj_id")
    # the example refuses to overwrite
    assert main(["annotate", "example", "--out", str(out), "--frames", "3"]) == 2


def test_bare_form_needs_its_arguments(capsys):
    assert main(["annotate", "--sequence", "x"]) == 2
    err = capsys.readouterr().err
    assert "missing --models, --obj-ids, --out" in err and "annotate example" in err


def test_bare_form_runs_and_reports_bad_ids(small_dir, models_dir, tmp_path, capsys):
    rc = main(["annotate", "--sequence", str(small_dir), "--models", str(models_dir), "--obj-ids", "1,x",
               "--out", str(tmp_path / "o")])
    assert rc == 2 and "--obj-ids: expected integers" in capsys.readouterr().err
    rc = main(["annotate", "--sequence", str(tmp_path / "nope"), "--models", str(models_dir), "--obj-ids", "1",
               "--out", str(tmp_path / "o")])
    assert rc == 2 and "nope: sequence folder not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
