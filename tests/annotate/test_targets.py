"""The issue's targets at full size (slow): 20 frames at 640 x 480 of three LM-O parts, depth noise and 0.2 px
corner noise: cameras within 1 mm / 0.2 deg (board centre in the camera frame), parts within 1 mm / 0.5 deg,
masks IoU >= 0.95, the truth scores AR 1.0 in ``partpose eval``."""

import json
from dataclasses import replace

import numpy as np
import pytest
from annotate_helpers import board_centre_error, mask_iou, pose_error

from partpose.annotate.example import ExampleConfig, make_example, write_example
from partpose.annotate.run import AnnotateSettings, annotate
from partpose.data.bop import BopDataset
from partpose.data.io import read_image


@pytest.mark.slow
def test_full_size_sequence_meets_the_targets(tmp_path):
    from partpose.cli.main import main

    cfg = ExampleConfig(n_frames=20)
    ex = make_example(cfg, seed=0)
    seq = write_example(ex, tmp_path / "seq", cfg.depth_scale)
    s = AnnotateSettings()
    s = replace(s, poses=replace(s.poses, corner_noise_px=0.2))
    res = annotate(seq, cfg.models_dir, list(cfg.obj_ids), tmp_path / "bop", s, quiet=True)
    assert len(res.cam_from_world) >= 18
    for i, cw in res.cam_from_world.items():
        mm, deg = board_centre_error(cw, ex.cam_from_world[i], ex.board)
        assert mm < 1.0 and deg < 0.2, (i, mm, deg)
    for o, P in res.world_from_obj.items():
        mm, deg = pose_error(P, ex.world_from_obj[o])
        assert mm < 1.0 and deg < 0.5, (o, mm, deg)
    ds = BopDataset(tmp_path / "bop")
    ious = [mask_iou(read_image(ds.mask_path(1, im, k), "gray") > 0, ex.masks_visib[im][k])
            for im in ds.image_ids(1) for k in range(3) if ex.masks_visib[im][k].sum() >= 1000]
    assert len(ious) > 40 and min(ious) >= 0.95  # masks of >= 1000 px (smaller ones: see the benchmark)
    assert main(["eval", str(tmp_path / "bop"), str(seq / "truth" / "results.csv"), "--out", str(tmp_path / "ev")]) == 0
    sc = json.loads((tmp_path / "ev" / "scores.json").read_text())
    assert sc["ar"] == pytest.approx(1.0)
    assert np.isfinite(sc["ar_vsd"])
