"""``partpose detect``: BOP 2D-detection JSON with the right box convention, scores against the GT, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from partpose.cli.main import main as cli

LMO_MINI = Path(__file__).resolve().parents[2] / "examples" / "lmo_mini"


class OracleDetector:
    """Returns each GT instance's visible box in Detection2D's continuous-edge convention (as deveval does), for
    the images in the order the CLI visits them (sorted targets)."""

    def __init__(self, root):
        from partpose.data.bop import BopDataset

        self.ds = BopDataset(root, "test")
        self.calls = []

    def detect(self, observation, catalog=None):
        from partpose.train.deveval import gt_detections

        sid, im = self.calls_key()
        return gt_detections(self.ds, sid, im)

    def calls_key(self):
        keys = sorted({(t.scene_id, t.im_id) for t in self.ds.targets()})  # the order ``_dataset`` visits
        k = keys[len(self.calls) % len(keys)]
        self.calls.append(k)
        return k


def test_dataset_detections_use_bop_boxes_and_score_one_for_the_truth(tmp_path, capsys):
    from partpose.cli.detect import Config, _dataset
    from partpose.data.bop import BopDataset

    out = tmp_path / "dets.json"
    assert _dataset(Config(out=out, dataset=LMO_MINI), OracleDetector(LMO_MINI)) == 0
    recs = json.loads(out.read_text())
    ds = BopDataset(LMO_MINI, "test")
    truth = {(s, i, g.obj_id): info["bbox_visib"] for s in ds.scene_ids() for i in ds.image_ids(s)
             for g, info in zip(ds.gt(s, i), ds.gt_info(s, i), strict=True) if info["visib_fract"] >= 0.1}
    assert len(recs) == len(truth) > 0
    for r in recs:
        assert set(r) == {"scene_id", "image_id", "category_id", "bbox", "score", "time"}
        np.testing.assert_allclose(r["bbox"], truth[(r["scene_id"], r["image_id"], r["category_id"])], atol=1e-6)
    printed = capsys.readouterr().out
    assert f"1.000 of {len(truth)}; AP50 1.000" in printed


def test_image_mode_writes_json_and_overlay(tmp_path):
    import torch

    from partpose.models.detector import DetectorConfig, KeypointDetector, save_detector_weights

    torch.manual_seed(0)
    model = KeypointDetector(DetectorConfig(pretrained=False), [1, 5])
    weights = tmp_path / "det.pt"
    save_detector_weights(weights, model)
    img = LMO_MINI / "test" / "000002" / "rgb" / "000003.png"
    rc = cli(["detect", "--image", str(img), "--out", str(tmp_path / "o"), "--weights", str(weights),
              "--min-score", "0"])
    assert rc == 0
    recs = json.loads((tmp_path / "o" / "detections.json").read_text())
    assert len(recs) == 2 and {r["category_id"] for r in recs} == {1, 5}  # top-1 per part, every part at score 0
    assert all(len(r["keypoints_2d"]) == 9 for r in recs)
    assert (tmp_path / "o" / "overlay.png").stat().st_size > 1000


@pytest.mark.parametrize("args, msg", [
    (["--out", "x"], "exactly one of --dataset"),
    (["--dataset", "nowhere", "--out", "x"], "split folder not found"),
    (["--image", "{img}", "--out", "{tmp}/o", "--weights", "{tmp}/missing.pt"], "detector weights not found"),
])
def test_bad_input_is_one_clear_line(args, msg, tmp_path, capsys):
    img = str(LMO_MINI / "test" / "000002" / "rgb" / "000003.png")
    args = [a.format(img=img, tmp=tmp_path) for a in args]
    assert cli(["detect", *args]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err


def test_shipped_detector_loads_and_finds_parts_on_the_bundled_frame(tmp_path):
    """The default weights (no --weights) load, know the 8 LM-O parts and report boxes inside the image."""
    rc = cli(["detect", "--image", str(LMO_MINI / "test" / "000002" / "rgb" / "000003.png"), "--out",
              str(tmp_path / "o"), "--models", str(LMO_MINI / "models")])
    assert rc == 0
    recs = json.loads((tmp_path / "o" / "detections.json").read_text())
    assert len(recs) >= 4 and {r["category_id"] for r in recs} <= {1, 5, 6, 8, 9, 10, 11, 12}
    for r in recs:
        x, y, w, h = r["bbox"]
        assert 0 <= x and 0 <= y and x + w <= 640.5 and y + h <= 480.5 and w > 0 and h > 0
