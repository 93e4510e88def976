"""Shared by the annotate tests: the small example configuration and pose error helpers."""

import numpy as np

from partpose.annotate.example import ExampleConfig
from partpose.robot.board import BoardSpec

#: 400 x 280 mm with big squares: markers of ~18 px at 320 x 240
SMALL_BOARD = BoardSpec(squares_x=10, squares_y=7, square_mm=40.0, marker_mm=30.0, dictionary="DICT_5X5_100")
SMALL = ExampleConfig(n_frames=8, width=320, height=240, f_px=360.0, obj_ids=(1, 6), distance_mm=(520.0, 650.0),
                      board=SMALL_BOARD)


def board_centre_error(est, truth, board) -> tuple[float, float]:
    """(mm, deg) of a cam_from_world estimate: the board centre's position error in the camera frame (a BOP-style
    translation error with the world origin at the board centre) and the rotation angle."""
    from partpose.geometry.rotations import rotation_angle_deg

    c = np.array([board.size_mm[0] / 2, board.size_mm[1] / 2, 0.0])
    return float(np.linalg.norm(est.apply(c) - truth.apply(c))), float(rotation_angle_deg(est.R, truth.R))


def pose_error(est, truth) -> tuple[float, float]:
    """(mm, deg) between two poses: translation distance and rotation angle."""
    from partpose.geometry.rotations import rotation_angle_deg

    return float(np.linalg.norm(est.t - truth.t)), float(rotation_angle_deg(est.R, truth.R))


def mask_iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))
