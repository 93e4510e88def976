"""`partpose eval` end to end: GT on the real LM-O frames scores 1.0; bad inputs give one clear error line."""

import json
import shutil

import pytest
from tiny_bop_data import gt_poses, make_dataset

from partpose.cli.main import main
from partpose.data.bop import BopDataset
from partpose.data.results import PoseResult, write_results_csv

KEYS = ["ar", "ar_vsd", "ar_mssd", "ar_mspd", "recall_add_s_0.1d", "recall_add_s_0.02d", "recall_add_s_0.05d",
        "recall_proj2d_5px", "recall_5cm_5deg", "recall_2cm_2deg", "auc_add_s", "n_targets", "per_object"]


def lmo_gt_results(root):
    ds = BopDataset(root)
    out = []
    for t in ds.targets():
        for g in ds.gt(t.scene_id, t.im_id):
            if g.obj_id == t.obj_id and g.info["visib_fract"] >= 0.1:
                out.append(PoseResult(t.scene_id, t.im_id, t.obj_id, 1.0, g.cam_from_obj))
    return out


def test_lmo_gt_scores_one(lmo_root, tmp_path, capsys):
    csv = tmp_path / "gt.csv"
    write_results_csv(csv, lmo_gt_results(lmo_root))
    out = tmp_path / "out"
    assert main(["eval", str(lmo_root), str(csv), "--out", str(out)]) == 0
    s = json.loads((out / "scores.json").read_text())
    for k in KEYS:
        assert k in s, k
    assert s["n_targets"] == 282
    for k in KEYS[:-2]:
        if k == "ar_vsd" and s[k] is None:
            pytest.fail("VSD was not computed: " + "; ".join(s["notes"]))
        assert s[k] == pytest.approx(1.0, abs=1e-6), k
    for k in KEYS[:-2]:
        if k not in ("auc_add_s",):
            assert s[k] == 1.0, k
    assert s["n_targets_vsd"] == 8  # image 3 is the only one with depth
    assert set(s["per_object"]) == {"1", "5", "6", "8", "9", "10", "11", "12"}
    assert all(d["recall_add_s_0.1d"] == 1.0 for d in s["per_object"].values())
    errs = json.loads((out / "errors.json").read_text())
    assert len(errs) == 285 and sum(e["valid"] for e in errs) == 282
    assert (out / "report.md").read_text().count("| 10 |") == 1
    for p in ("recall_add_s.png", "recall_mssd.png", "recall_mspd.png", "recall_vsd.png"):
        assert (out / p).stat().st_size > 1000
    assert not list(out.glob(".*tmp*"))  # atomic writes leave no temporaries


def _err(capsys):
    return capsys.readouterr().err


def _tiny_csv(tmp_path, rows=None):
    csv = tmp_path / "r.csv"
    write_results_csv(csv, rows if rows is not None else [PoseResult(1, im, o, 1.0, p) for im, ins in gt_poses().items()
                                                          for o, p, v in ins if v >= 0.1])
    return csv


def test_tiny_cli_no_depth(tmp_path, capsys):
    root = make_dataset(tmp_path / "d")
    out = tmp_path / "o"
    assert main(["eval", str(root), str(_tiny_csv(tmp_path)), "--out", str(out)]) == 0
    s = json.loads((out / "scores.json").read_text())
    assert s["ar_vsd"] is None and s["ar"] == 1.0
    assert "depth" in (out / "report.md").read_text()


def test_missing_model(tmp_path, capsys):
    root = make_dataset(tmp_path / "d")
    (root / "models" / "obj_000002.ply").unlink()
    assert main(["eval", str(root), str(_tiny_csv(tmp_path)), "--out", str(tmp_path / "o")]) == 2
    e = _err(capsys)
    assert "obj_id 2" in e and ("missing model" in e or "unknown obj_id" in e)
    assert "Traceback" not in e


def test_unknown_obj_id(tmp_path, capsys):
    root = make_dataset(tmp_path / "d")
    p = gt_poses()[1][0][1]
    csv = _tiny_csv(tmp_path, [PoseResult(1, 1, 99, 1.0, p)])
    assert main(["eval", str(root), str(csv), "--out", str(tmp_path / "o")]) == 2
    assert "unknown obj_id 99" in _err(capsys)


def test_nan_pose(tmp_path, capsys):
    root = make_dataset(tmp_path / "d")
    csv = _tiny_csv(tmp_path)
    lines = csv.read_text().splitlines()
    parts = lines[2].split(",")
    parts[5] = "nan 0 700"
    lines[2] = ",".join(parts)
    csv.write_text("\n".join(lines) + "\n")
    assert main(["eval", str(root), str(csv), "--out", str(tmp_path / "o")]) == 2
    e = _err(capsys)
    assert f"{csv}:3" in e and "NaN" in e


def test_six_column_csv(tmp_path, capsys):
    root = make_dataset(tmp_path / "d")
    csv = _tiny_csv(tmp_path)
    lines = csv.read_text().splitlines()
    lines[1] = ",".join(lines[1].split(",")[:6])
    csv.write_text("\n".join(lines) + "\n")
    assert main(["eval", str(root), str(csv), "--out", str(tmp_path / "o")]) == 2
    e = _err(capsys)
    assert f"{csv}:2" in e and "7 columns" in e


def test_model_in_metres(tmp_path, capsys):
    root = make_dataset(tmp_path / "d", units_scale=0.001)
    assert main(["eval", str(root), str(_tiny_csv(tmp_path)), "--out", str(tmp_path / "o")]) == 2
    assert "metres" in _err(capsys)


def test_results_in_metres(tmp_path, capsys):
    root = make_dataset(tmp_path / "d")
    rows = [PoseResult(1, im, o, 1.0, type(p)(p.R, p.t / 1000.0)) for im, ins in gt_poses().items()
            for o, p, v in ins if v >= 0.1]
    assert main(["eval", str(root), str(_tiny_csv(tmp_path, rows)), "--out", str(tmp_path / "o")]) == 2
    assert "metres" in _err(capsys)


def test_missing_results_and_dataset(tmp_path, capsys):
    root = make_dataset(tmp_path / "d")
    assert main(["eval", str(root), str(tmp_path / "none.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in _err(capsys)
    shutil.rmtree(root / "test")
    assert main(["eval", str(root), str(_tiny_csv(tmp_path)), "--out", str(tmp_path / "o")]) == 2
    assert "split" in _err(capsys)
