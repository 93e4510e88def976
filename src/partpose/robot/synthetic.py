"""Synthetic hand-eye calibration sets with known answers (shared by tests, the benchmark and
``partpose calibrate example``).

Each view is rendered exactly: the printed ChArUco board (``CharucoBoard.generateImage``) is mapped into the
camera by the plane homography ``K [r1 r2 t] S^-1`` of the known ``cam_from_board`` (``cv2.warpPerspective``),
rendered at ``supersample`` x the resolution and averaged down (``INTER_AREA``) for anti-aliasing, with the
pixel-centre convention kept (``Camera.scaled``). Ideal pinhole (no distortion). A little Gaussian image noise
is added (``image_noise``, grey levels). The "0.2 px corner noise" of the issue is applied by perturbing the
*detected* corners with i.i.d. Gaussian noise per coordinate (``calibrate(..., corner_noise_px=0.2)``), on top
of the detector's own error on these renders.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat, look_at_rotmat
from partpose.robot.board import BoardSpec

DEFAULT_BOARD = BoardSpec(squares_x=9, squares_y=7, square_mm=20.0, marker_mm=15.0, dictionary="DICT_5X5_100")


def default_camera(width: int = 1280, height: int = 1024, f: float = 1800.0) -> Camera:
    return Camera(np.array([[f, 0, (width - 1) / 2 + 7.3], [0, f, (height - 1) / 2 - 4.1], [0, 0, 1]]), width, height)


def render_board_view(board: BoardSpec, camera: Camera, cam_from_board: Pose, supersample: int = 3,
                      px_per_mm: float = 10.0, image_noise: float = 1.0, background: int = 110,
                      rng: np.random.Generator | None = None, _board_img: np.ndarray | None = None) -> np.ndarray:
    """Render one grey (H, W) uint8 view of the board seen from ``cam_from_board`` (exact homography)."""
    import cv2

    img = board.image(px_per_mm) if _board_img is None else _board_img
    cam_s = camera.scaled(supersample)
    # board pixel (u, v) -> board plane point (X, Y, 1): X = (u + 0.5) / ppm
    S_inv = np.array([[1 / px_per_mm, 0, 0.5 / px_per_mm], [0, 1 / px_per_mm, 0.5 / px_per_mm], [0, 0, 1]])
    R, t = cam_from_board.R, cam_from_board.t
    H = cam_s.K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S_inv
    # white paper border around the printed board (one square wide) so the outer markers have contrast
    pad = round(board.square_mm * px_per_mm)
    img_p = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    T = np.array([[1, 0, -pad], [0, 1, -pad], [0, 0, 1]], dtype=np.float64)
    big = cv2.warpPerspective(img_p.astype(np.float32), H @ T, (cam_s.width, cam_s.height), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    big = np.where(big < 0, float(background), big)
    out = cv2.resize(big, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    if image_noise > 0:
        rng = rng or np.random.default_rng(0)
        out = out + rng.normal(0, image_noise, out.shape)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def sample_cam_from_board(board: BoardSpec, n: int, rng: np.random.Generator, dist_mm=(380.0, 520.0),
                          max_tilt_deg: float = 35.0, max_roll_deg: float = 40.0) -> list[Pose]:
    """``n`` well-spread views of the board: tilts up to ``max_tilt_deg`` all around, rolls, distances."""
    w, h = board.size_mm
    c = np.array([w / 2, h / 2, 0.0])
    poses = []
    for i in range(n):
        az = 2 * np.pi * (i / n) + rng.uniform(-0.3, 0.3)
        tilt = np.radians(rng.uniform(0.35, 1.0) * max_tilt_deg)
        d = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
        eye = c + rng.uniform(*dist_mm) * d
        target = c + np.array([rng.uniform(-0.1, 0.1) * w, rng.uniform(-0.1, 0.1) * h, 0.0])
        R = look_at_rotmat(eye, target, up=(0.0, -1.0, 0.0))
        R = R @ axis_angle_to_rotmat(np.array([0, 0, np.radians(rng.uniform(-max_roll_deg, max_roll_deg))]))
        poses.append(Pose(R, eye).inverse())  # board_from_cam -> cam_from_board
    return poses


@dataclass
class SyntheticSet:
    """A calibration set with its ground truth. ``images`` grey uint8; ``base_from_gripper`` per view."""

    setup: str
    board: BoardSpec
    camera: Camera
    images: list[np.ndarray]
    base_from_gripper: list[Pose]
    cam_from_board: list[Pose]
    #: eye-in-hand: gripper_from_cam; eye-to-hand: base_from_cam
    X: Pose
    #: eye-in-hand: base_from_board; eye-to-hand: gripper_from_board
    Y: Pose
    names: list[str] = field(default_factory=list)

    def truth_dict(self) -> dict:
        if self.setup == "eye-in-hand":
            return {"setup": self.setup, "gripper_from_cam": self.X.to_list16(), "base_from_board": self.Y.to_list16()}
        return {"setup": self.setup, "base_from_cam": self.X.to_list16(), "gripper_from_board": self.Y.to_list16()}


def make_set(setup: str = "eye-in-hand", n_views: int = 15, seed: int = 0, board: BoardSpec = DEFAULT_BOARD,
             camera: Camera | None = None, supersample: int = 3, image_noise: float = 1.0,
             robot_noise_mm: float = 0.0, robot_noise_deg: float = 0.0) -> SyntheticSet:
    """Render a calibration set for ``setup`` (``eye-in-hand`` or ``eye-to-hand``) from known poses."""
    if setup not in ("eye-in-hand", "eye-to-hand"):
        raise ValueError(f"setup must be eye-in-hand or eye-to-hand, got {setup!r}")
    rng = np.random.default_rng(seed)
    camera = camera or default_camera()
    views = sample_cam_from_board(board, n_views, rng)
    if setup == "eye-in-hand":
        X = Pose(axis_angle_to_rotmat(np.array([0.08, -0.15, 1.55])), [42.0, -63.0, 95.0])  # gripper_from_cam
        Y = Pose(axis_angle_to_rotmat(np.array([0.0, 0.0, np.radians(30)])) @ axis_angle_to_rotmat(
            np.array([np.pi, 0, 0])), [520.0, 110.0, 5.0])  # base_from_board, board on the table facing up
        bfg = [Y @ v.inverse() @ X.inverse() for v in views]
    else:
        eye, target = np.array([650.0, -420.0, 820.0]), np.array([560.0, 20.0, 180.0])
        X = Pose(look_at_rotmat(eye, target, up=(0, 0, 1)), eye)  # base_from_cam
        Y = Pose(axis_angle_to_rotmat(np.array([0.2, -0.1, 0.7])), [15.0, -30.0, 60.0])  # gripper_from_board
        bfg = [X @ v @ Y.inverse() for v in views]
    if robot_noise_mm > 0 or robot_noise_deg > 0:
        bfg = [p @ Pose(axis_angle_to_rotmat(rng.normal(0, np.radians(robot_noise_deg), 3)),
                        rng.normal(0, robot_noise_mm, 3)) for p in bfg]
    board_img = board.image(10.0)
    images = [render_board_view(board, camera, v, supersample=supersample, image_noise=image_noise, rng=rng,
                                _board_img=board_img) for v in views]
    return SyntheticSet(setup, board, camera, images, bfg, views, X, Y, [f"{i:03d}.png" for i in range(n_views)])


def write_set(s: SyntheticSet, out_dir) -> Path:
    """Write ``images/NNN.png``, ``poses.json``, ``board.json``, ``camera.json``, ``truth.json`` into ``out_dir``."""
    from partpose.data.io import write_image_atomic, write_json_atomic

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for name, im in zip(s.names, s.images):
        write_image_atomic(out / "images" / name, im)
    write_json_atomic(out / "poses.json", [{"image": n, "base_from_gripper": p.to_list16()}
                                           for n, p in zip(s.names, s.base_from_gripper)])
    write_json_atomic(out / "board.json", s.board.to_dict())
    cam = s.camera.to_dict()
    cam["dist"] = [0.0] * 5
    write_json_atomic(out / "camera.json", cam)
    write_json_atomic(out / "truth.json", s.truth_dict())
    return out
