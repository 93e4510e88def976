"""Board poses: PnP + bundle adjustment recover known cameras; outlier frames are dropped with a reason."""

import numpy as np
import pytest
from annotate_helpers import board_centre_error

from partpose.annotate.example import EXAMPLE_BOARD
from partpose.annotate.poses import PoseConfig, bundle_adjust, estimate_poses
from partpose.errors import InputError
from partpose.geometry.camera import Camera, project
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat, look_at_rotmat
from partpose.robot.board import Detection

CAM = Camera(np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]), 640, 480)


def _views(n, rng):
    w, h = EXAMPLE_BOARD.size_mm
    c = np.array([w / 2, h / 2, 0])
    out = []
    for i in range(n):
        az, el = 2 * np.pi * i / n, np.radians(rng.uniform(40, 70))
        eye = c + 600 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
        out.append(Pose(look_at_rotmat(eye, c, up=(0, 0, -1)), eye).inverse())
    return out


def _dets(views, rng, noise_px=0.0):
    X = EXAMPLE_BOARD.corners_mm
    out = []
    for v in views:
        uv = project(v.apply(X), CAM.K)
        ids = np.flatnonzero((uv[:, 0] > 0) & (uv[:, 0] < 639) & (uv[:, 1] > 0) & (uv[:, 1] < 479))
        out.append(Detection(ids, uv[ids] + rng.normal(0, noise_px, (len(ids), 2)), X[ids]))
    return out


def test_bundle_adjustment_exact_corners_recovers_the_cameras():
    rng = np.random.default_rng(0)
    views = _views(6, rng)
    dets = _dets(views, rng)
    init = [Pose(axis_angle_to_rotmat(rng.normal(0, 0.01, 3)) @ v.R, v.t + rng.normal(0, 3, 3)) for v in views]
    poses, offsets, cost = bundle_adjust(dets, init, EXAMPLE_BOARD, CAM, PoseConfig())
    assert len(poses) == 6
    for p, v in zip(poses, views):
        mm, deg = board_centre_error(p, v, EXAMPLE_BOARD)
        assert mm < 1e-3 and deg < 1e-4
    assert np.abs(offsets).max() < 1e-4
    assert cost["final_rms_px"] < 1e-4 < cost["initial_rms_px"]


def test_noisy_corners_within_targets_and_outlier_frame_dropped():
    rng = np.random.default_rng(1)
    views = _views(10, rng)
    dets = _dets(views, rng, noise_px=0.2)
    dets[4].uv = dets[4].uv + rng.normal(0, 4.0, dets[4].uv.shape)  # a blurred / mis-detected frame
    names = [f"{i:03d}" for i in range(10)]
    res = estimate_poses(dets, names, EXAMPLE_BOARD, CAM, PoseConfig())
    assert "outlier" in res.frames[4].dropped and res.frames[4].cam_from_world is None
    assert res.kept == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    for i in res.kept:
        mm, deg = board_centre_error(res.frames[i].cam_from_world, views[i], EXAMPLE_BOARD)
        assert mm < 1.0 and deg < 0.2, (i, mm, deg)
        assert 0.1 < res.frames[i].rms_px < 0.5  # 0.2 px per coordinate -> ~0.28 px per corner


def test_too_few_corners_and_too_few_frames():
    rng = np.random.default_rng(2)
    views = _views(4, rng)
    dets = _dets(views, rng)
    for d in dets[1:]:
        d.ids, d.uv, d.xyz = d.ids[:3], d.uv[:3], d.xyz[:3]
    with pytest.raises(InputError, match="only 1 usable frame"):
        estimate_poses(dets, ["a", "b", "c", "d"], EXAMPLE_BOARD, CAM, PoseConfig())


def test_board_never_found_names_the_board_file():
    empty = Detection(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)))
    grey = [np.full((480, 640), 128, np.uint8)] * 3
    with pytest.raises(InputError, match="board.json: the board is not found in any frame"):
        estimate_poses([empty] * 3, ["a", "b", "c"], EXAMPLE_BOARD, CAM, PoseConfig(), grey, "seq/board.json")


def test_board_correction_absorbs_a_bowed_print():
    """A print bowed by 1.5 mm: the rigid board leaves reprojection above the 0.2 px noise floor (0.28 px per
    corner) and tilts the cameras; the adjusted board corrections bring both down."""
    rng = np.random.default_rng(0)
    views = _views(20, rng)
    X = EXAMPLE_BOARD.corners_mm
    w = EXAMPLE_BOARD.size_mm[0]
    bowed = X + np.outer(-1.5 * (1 - (2 * X[:, 0] / w - 1) ** 2), [0, 0, 1])
    dets = []
    for v in views:
        uv = project(v.apply(bowed), CAM.K)
        ids = np.flatnonzero((uv[:, 0] > 0) & (uv[:, 0] < 639) & (uv[:, 1] > 0) & (uv[:, 1] < 479))
        dets.append(Detection(ids, uv[ids] + rng.normal(0, 0.2, (len(ids), 2)), X[ids]))
    names = [str(i) for i in range(20)]
    rigid = estimate_poses(dets, names, EXAMPLE_BOARD, CAM, PoseConfig(refine_board=False))
    adj = estimate_poses(dets, names, EXAMPLE_BOARD, CAM, PoseConfig(refine_board=True))
    assert adj.ba_cost["final_rms_px"] < 0.3 < rigid.ba_cost["final_rms_px"]

    def mean_deg(r):
        return np.mean([board_centre_error(r.frames[i].cam_from_world, views[i], EXAMPLE_BOARD)[1] for i in r.kept])

    assert mean_deg(adj) < 0.8 * mean_deg(rigid)
    assert np.abs(rigid.board_offsets_mm).max() == 0.0 < np.abs(adj.board_offsets_mm).max()
