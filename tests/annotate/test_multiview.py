"""RGB-only annotation: board-difference foreground, visual hull, joint silhouette alignment."""

from dataclasses import replace

import numpy as np
import pytest
from annotate_helpers import pose_error

from partpose.annotate.multiview import FOREGROUND, UNKNOWN, MultiViewConfig, foreground, visual_hull


def test_foreground_is_the_parts(small_example):
    ex = small_example
    img = ex.board.image(10.0)
    for i in (0, 3, 6):
        lab = foreground(ex.rgb[i], ex.board, ex.camera, ex.cam_from_world[i], MultiViewConfig(), img)
        truth = np.any(ex.masks_visib[i], axis=0)
        known = lab != UNKNOWN
        fg = lab == FOREGROUND
        iou = (fg & truth & known).sum() / max(((fg | truth) & known).sum(), 1)
        assert iou > 0.9, (i, iou)
        assert (fg & ~truth).sum() < 0.05 * truth.sum()


def test_visual_hull_holds_the_parts(small_example, models_dir):
    from scipy import ndimage

    from partpose.data.catalog import Catalog

    ex = small_example
    img = ex.board.image(10.0)
    cfg = MultiViewConfig()
    labels = [foreground(ex.rgb[i], ex.board, ex.camera, ex.cam_from_world[i], cfg, img) for i in range(8)]
    hull = visual_hull(labels, ex.cam_from_world, ex.camera, ex.board.size_mm, cfg)
    cat = Catalog.from_dir(models_dir)
    # surface points sit on voxel boundaries: test against the hull grown by one voxel
    grown = replace(hull, occ=ndimage.binary_dilation(hull.occ))
    for o, P in ex.world_from_obj.items():
        pts = P.apply(cat[o].sample_points(2000, seed=1))
        assert grown.inside(pts).mean() > 0.95, o
    assert len(hull.components()) >= 1
    # the hull is bounded: far fewer voxels than the grid
    assert hull.occ.mean() < 0.05


@pytest.mark.slow
def test_rgb_only_annotation_recovers_the_parts(small_dir, small_example, models_dir, tmp_path):
    from partpose.annotate.run import AnnotateSettings, annotate

    s = AnnotateSettings(use_depth=False, report=False)
    s = replace(s, poses=replace(s.poses, corner_noise_px=0.2))
    res = annotate(small_dir, models_dir, [1, 6], tmp_path / "bop", s, quiet=True)
    assert res.mode == "multiview"
    for o, P in res.world_from_obj.items():
        mm, deg = pose_error(P, small_example.world_from_obj[o])
        assert mm < 2.0 and deg < 2.0, (o, mm, deg)
    assert not (tmp_path / "bop" / "test" / "000001" / "depth").exists()
