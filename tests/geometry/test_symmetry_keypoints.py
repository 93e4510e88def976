import numpy as np
import pytest

from partpose.geometry.keypoints import bbox_corners, farthest_point_sampling, fps_keypoints
from partpose.geometry.symmetry import symmetry_transforms


def test_discrete_symmetry_included():
    flip = np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()
    syms = symmetry_transforms({"diameter": 100.0, "symmetries_discrete": [flip]})
    assert len(syms) == 2
    np.testing.assert_allclose(syms[0].matrix, np.eye(4))
    np.testing.assert_allclose(syms[1].matrix, np.array(flip).reshape(4, 4))


def test_continuous_symmetry_step():
    info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetry_transforms(info, max_sym_disc_step=0.01)
    # ceil(pi / 0.01) = 315 steps; rim point at radius d/2 moves at most 0.01 * d per step
    assert len(syms) == 315
    p = np.array([50.0, 0, 0])
    step = np.linalg.norm(syms[1].apply(p) - syms[0].apply(p))
    assert step <= 0.01 * 100.0 + 1e-9
    for s in syms[:5]:
        assert s.apply([0, 0, 7.0])[2] == pytest.approx(7.0)  # points on the axis stay


def test_lmo_symmetries(lmo_root):
    import json

    infos = json.loads((lmo_root / "models_eval" / "models_info.json").read_text())
    assert len(symmetry_transforms(infos["10"])) >= 2  # eggbox
    assert len(symmetry_transforms(infos["1"])) == 1


def test_fps_spreads_points():
    pts = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [0, 10, 0], [0.5, 0.5, 0]], float)
    idx = farthest_point_sampling(pts, 3, start=np.zeros(3))
    assert set(idx.tolist()) == {2, 3, 0} or set(idx.tolist()) == {2, 3, 1}
    kp = fps_keypoints(np.random.default_rng(0).normal(size=(500, 3)), 8)
    assert kp.shape == (9, 3)


def test_bbox_corners():
    info = {"min_x": -1, "min_y": -2, "min_z": -3, "size_x": 2, "size_y": 4, "size_z": 6}
    c = bbox_corners(info)
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c.min(0), [-1, -2, -3])
    np.testing.assert_allclose(c.max(0), [1, 2, 3])
