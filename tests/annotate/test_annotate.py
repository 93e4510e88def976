"""End to end on a small rendered sequence (8 frames, 320 x 240, depth noise, 0.2 px corner noise): cameras, CAD
poses and masks against the truth; the dataset loads in ``partpose eval`` and the truth as results scores ~1.0.

At 320 x 240 with ~20 corners per frame the bounds are looser than the issue's (1 mm / 0.2 deg cameras, 1 mm /
0.5 deg parts): those are checked at 640 x 480 in ``test_targets.py`` (slow) and ``benchmarks/bench_annotate.py``."""

import json
from dataclasses import replace

import numpy as np
import pytest
from annotate_helpers import board_centre_error, mask_iou, pose_error

from partpose.annotate.run import AnnotateSettings, annotate
from partpose.data.bop import BopDataset
from partpose.data.io import read_image


@pytest.fixture(scope="module")
def annotated(small_dir, models_dir, tmp_path_factory):
    s = AnnotateSettings()
    s = replace(s, poses=replace(s.poses, corner_noise_px=0.2))
    out = tmp_path_factory.mktemp("ann") / "bop"
    return annotate(small_dir, models_dir, [1, 6], out, s, quiet=True)


def test_camera_and_part_poses_match_the_truth(annotated, small_example):
    res, ex = annotated, small_example
    assert res.mode == "depth" and sorted(res.cam_from_world) == list(range(8))
    for i, cw in res.cam_from_world.items():
        mm, deg = board_centre_error(cw, ex.cam_from_world[i], ex.board)
        assert mm < 2.0 and deg < 1.0, (i, mm, deg)
    assert sorted(res.world_from_obj) == [1, 6]
    for o, P in res.world_from_obj.items():
        mm, deg = pose_error(P, ex.world_from_obj[o])
        assert mm < 1.5 and deg < 1.5, (o, mm, deg)


def test_bop_dataset_masks_and_info(annotated, small_example):
    ds = BopDataset(annotated.out)
    assert ds.scene_ids() == [1] and ds.image_ids(1) == list(range(8))
    ious = []
    for im in ds.image_ids(1):
        gts = ds.gt(1, im)
        assert [g.obj_id for g in gts] == [1, 6]
        for k, g in enumerate(gts):
            m = read_image(ds.mask_path(1, im, k, visib=True), "gray") > 0
            truth = small_example.masks_visib[im][k]
            if truth.sum() > 200:
                ious.append(mask_iou(m, truth))
            assert g.info["px_count_visib"] == int(m.sum())
        assert ds.depth(1, im) is not None
    assert len(ious) >= 12 and min(ious) >= 0.95, ious
    sc = json.loads((annotated.out / "test" / "000001" / "scene_camera.json").read_text())
    assert len(sc["0"]["cam_R_w2c"]) == 9
    assert (annotated.out / "models" / "obj_000006.ply").exists()
    assert (annotated.out / "test_targets_bop19.json").exists()
    for name in ("report.md", "reprojection.png", "overlays.png", "scene.png", "scene.ply"):
        assert (annotated.out / "report" / name).exists()


def test_truth_as_results_scores_one_in_partpose_eval(annotated, small_dir, tmp_path):
    from partpose.cli.main import main

    rc = main(["eval", str(annotated.out), str(small_dir / "truth" / "results.csv"), "--out", str(tmp_path / "ev")])
    assert rc == 0
    s = json.loads((tmp_path / "ev" / "scores.json").read_text())
    assert s["n_targets"] >= 12
    # MSSD / MSPD are exactly 1; VSD may lose a strict threshold on a barely visible part at this resolution
    assert s["ar_mssd"] == pytest.approx(1.0) and s["ar_mspd"] == pytest.approx(1.0)
    assert s["ar_vsd"] >= 0.995


def test_picked_pairs_give_the_same_pose(annotated, small_example, small_dir, models_dir, tmp_path):
    """--init-pairs: 4 model points and where they are in the board frame (with 2 mm picking noise)."""
    rng = np.random.default_rng(0)
    from partpose.annotate.align import align_depth, read_pairs
    from partpose.annotate.fusion import fuse
    from partpose.annotate.sequence import load_sequence
    from partpose.data.catalog import Catalog

    seq = load_sequence(small_dir)
    cat = Catalog.from_dir(models_dir)
    pts = cat[6].vertices[rng.choice(len(cat[6].vertices), 4, replace=False)].astype(float)
    scene = small_example.world_from_obj[6].apply(pts) + rng.normal(0, 2.0, (4, 3))
    p = tmp_path / "pairs.json"
    p.write_text(json.dumps({"6": {"model_mm": pts.tolist(), "scene_mm": scene.tolist()}}))
    cw = annotated.cam_from_world
    fused = fuse([(seq.rgb(i), seq.depth(i), cw[i]) for i in sorted(cw)], seq.camera, seq.board.size_mm)
    a = align_depth(fused.points, fused.normals, cat, [6], seq.board.size_mm, pairs=read_pairs(p))[0]
    assert a.source == "pairs"
    assert pose_error(a.world_from_obj, annotated.world_from_obj[6])[0] < 0.3
