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


def test_bare_form_drops_a_frame_without_board_and_reports_it(small_dir, models_dir, tmp_path, capsys):
    import shutil

    import cv2
    import numpy as np

    from partpose.data.bop import BopDataset

    seq = tmp_path / "seq"
    shutil.copytree(small_dir, seq)
    cv2.imwrite(str(seq / "rgb" / "000005.png"), np.full((240, 320, 3), 90, np.uint8))
    out = tmp_path / "bop"
    rc = main(["annotate", "--sequence", str(seq), "--models", str(models_dir), "--obj-ids", "1", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "dropped 000005: only 0 board corners found (needs 6)" in printed and "7 of 8 frames kept" in printed
    assert BopDataset(out).image_ids(1) == [0, 1, 2, 3, 4, 6, 7]
    meta = json.loads((out / "annotate.json").read_text())
    assert meta["frames"][5]["dropped"].startswith("only 0 board corners") and not meta["frames"][4]["dropped"]
    report = (out / "report" / "report.md").read_text()
    assert "| 000005 | 5 | 0 | - | - |  | only 0 board corners found (needs 6) |" in report
    assert report.count("| 0000") == 8
