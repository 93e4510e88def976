"""Synthetic hand-eye calibration sets with known answers (shared by tests, the benchmark and
``partpose calibrate example``).

Each view is rendered exactly: the printed ChArUco board (``CharucoBoard.generateImage``) is mapped into the
camera by the plane homography ``K [r1 r2 t] S^-1`` of the known ``cam_from_board`` (``cv2.warpPerspective``),
rendered at ``supersample`` x the resolution and averaged down (``INTER_AREA``) for anti-aliasing, with the
pixel-centre convention kept (``Camera.scaled``). A little Gaussian image noise is added (``image_noise``, grey
levels). The "0.2 px corner noise" of the issue is applied by perturbing the *detected* corners with i.i.d.
Gaussian noise per coordinate (``calibrate(..., corner_noise_px=0.2)``), on top of the detector's own error.

Harder conditions (``Conditions``, all off by default, so the clean sets stay bit for bit what they were):

* lens distortion (OpenCV k1, k2, p1, p2[, k3]): every distorted pixel centre of the supersampled image is
  undistorted (``cv2.undistortPoints`` iterated to 1e-9 px) and sent through the inverse homography into the
  printed board, one ``cv2.remap``; the detector sees really distorted corners and the camera file carries
  ``dist``, so the calibration must undistort;
* motion blur: a centred linear kernel (random direction, length in ``blur_px``) at the output resolution,
  so the blurred corner stays at the pose's mid-exposure position;
* bad robot poses: ``bad_poses`` views get their ``base_from_gripper`` reading moved by a random rotation and
  translation (magnitudes uniform in ``bad_pose_deg`` / ``bad_pose_mm``); ``SyntheticSet.bad_views`` lists them.

The extra conditions draw from their own random stream, so a hard set has the same view directions, distances
and robot motions as its clean twin (aimed at other board points when ``target_spread`` differs).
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
#: an industrial 12 mm C-mount lens on the default camera: ~5 % barrel distortion in the image corners (~40 px)
HARD_DIST = (-0.25, 0.12, 0.0008, -0.0006)


@dataclass(frozen=True)
class Conditions:
    """What makes a set hard. ``dist``: OpenCV (k1, k2, p1, p2[, k3]); ``blur_px``: (min, max) length of the
    linear motion-blur kernel in output pixels, (0, 0) = none; ``bad_poses``: how many robot readings are wrong,
    by a rotation in ``bad_pose_deg`` and a translation in ``bad_pose_mm`` (uniform ranges); ``target_spread``:
    see ``sample_cam_from_board`` (0.35 puts board corners ~600 px from the centre of the default camera)."""

    dist: tuple[float, ...] = ()
    blur_px: tuple[float, float] = (0.0, 0.0)
    bad_poses: int = 0
    bad_pose_mm: tuple[float, float] = (2.0, 6.0)
    bad_pose_deg: tuple[float, float] = (0.5, 2.0)
    target_spread: float = 0.1

    @classmethod
    def hard(cls, bad_poses: int = 2) -> Conditions:
        return cls(dist=HARD_DIST, blur_px=(2.0, 6.0), bad_poses=bad_poses, target_spread=0.35)


def default_camera(width: int = 1280, height: int = 1024, f: float = 1800.0) -> Camera:
    return Camera(np.array([[f, 0, (width - 1) / 2 + 7.3], [0, f, (height - 1) / 2 - 4.1], [0, 0, 1]]), width, height)


def ideal_pixel_map(camera: Camera) -> np.ndarray:
    """(H, W, 2) float32: for each pixel centre of the *distorted* image, where it lies in the ideal pinhole
    image of the same ``K`` (``cv2.undistortPoints`` iterated to convergence, not its default 5 steps)."""
    import cv2

    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-9)
    u = np.arange(camera.width, dtype=np.float64)
    out = np.empty((camera.height, camera.width, 2), np.float32)
    step = max(1, 2_000_000 // camera.width)  # rows per chunk: bounded memory at 3x supersampling
    for r0 in range(0, camera.height, step):
        v = np.arange(r0, min(camera.height, r0 + step), dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        ideal = cv2.undistortPoints(pts, camera.K, camera.dist, P=camera.K, criteria=crit)
        out[r0:r0 + len(v)] = ideal.reshape(len(v), camera.width, 2)
    return out


def motion_blur_kernel(length_px: float, angle_rad: float, samples_per_px: int = 8) -> np.ndarray:
    """A linear motion-blur kernel: the segment of ``length_px`` through the kernel centre at ``angle_rad``,
    bilinearly splatted, sum 1, first moment 0 (the blurred image of a point is centred where it was)."""
    r = int(np.ceil(length_px / 2)) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1))
    n = max(2, int(np.ceil(length_px * samples_per_px)) + 1)
    s = np.linspace(-length_px / 2, length_px / 2, n)
    x, y = r + s * np.cos(angle_rad), r + s * np.sin(angle_rad)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), w)
    return k / k.sum()


def render_board_view(board: BoardSpec, camera: Camera, cam_from_board: Pose, supersample: int = 3,
                      px_per_mm: float = 10.0, image_noise: float = 1.0, background: int = 110,
                      rng: np.random.Generator | None = None, _board_img: np.ndarray | None = None,
                      blur_kernel: np.ndarray | None = None, _ideal_map: np.ndarray | None = None) -> np.ndarray:
    """Render one grey (H, W) uint8 view of the board seen from ``cam_from_board`` (exact homography; with the
    camera's lens distortion when it has any; ``blur_kernel`` convolved at the output resolution)."""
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
    if camera.has_distortion:
        # distorted pixel -> ideal pixel (cached per camera) -> printed-board pixel, one interpolation
        ideal = ideal_pixel_map(cam_s) if _ideal_map is None else _ideal_map
        src = cv2.perspectiveTransform(ideal.reshape(-1, 1, 2), np.linalg.inv(H @ T)).reshape(ideal.shape)
        big = cv2.remap(img_p.astype(np.float32), src[..., 0], src[..., 1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    else:
        big = cv2.warpPerspective(img_p.astype(np.float32), H @ T, (cam_s.width, cam_s.height),
                                  flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    big = np.where(big < 0, float(background), big)
    out = cv2.resize(big, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    if blur_kernel is not None:
        out = cv2.filter2D(out, -1, blur_kernel.astype(np.float32), borderType=cv2.BORDER_REPLICATE)
    if image_noise > 0:
        rng = rng or np.random.default_rng(0)
        out = out + rng.normal(0, image_noise, out.shape)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def sample_cam_from_board(board: BoardSpec, n: int, rng: np.random.Generator, dist_mm=(380.0, 520.0),
                          max_tilt_deg: float = 35.0, max_roll_deg: float = 40.0,
                          target_spread: float = 0.1) -> list[Pose]:
    """``n`` well-spread views of the board: tilts up to ``max_tilt_deg`` all around, rolls, distances; the
    camera looks at a point up to ``target_spread`` x the board size from its centre (larger: the board
    reaches further into the image corners, where the lens distorts most)."""
    w, h = board.size_mm
    c = np.array([w / 2, h / 2, 0.0])
    poses = []
    for i in range(n):
        az = 2 * np.pi * (i / n) + rng.uniform(-0.3, 0.3)
        tilt = np.radians(rng.uniform(0.35, 1.0) * max_tilt_deg)
        d = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
        eye = c + rng.uniform(*dist_mm) * d
        sx, sy = rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)  # drawn as before: same stream for any spread
        target = c + np.array([sx * w, sy * h, 0.0]) * (target_spread / 0.1)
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
    #: indices of the views whose robot pose reading is wrong (``Conditions.bad_poses``)
    bad_views: list[int] = field(default_factory=list)
    #: the true robot poses (``base_from_gripper`` holds the readings, wrong for ``bad_views``)
    true_base_from_gripper: list[Pose] = field(default_factory=list)

    def truth_dict(self) -> dict:
        if self.setup == "eye-in-hand":
            return {"setup": self.setup, "gripper_from_cam": self.X.to_list16(), "base_from_board": self.Y.to_list16()}
        return {"setup": self.setup, "base_from_cam": self.X.to_list16(), "gripper_from_board": self.Y.to_list16()}


def make_set(setup: str = "eye-in-hand", n_views: int = 15, seed: int = 0, board: BoardSpec = DEFAULT_BOARD,
             camera: Camera | None = None, supersample: int = 3, image_noise: float = 1.0,
             robot_noise_mm: float = 0.0, robot_noise_deg: float = 0.0,
             conditions: Conditions = Conditions()) -> SyntheticSet:
    """Render a calibration set for ``setup`` (``eye-in-hand`` or ``eye-to-hand``) from known poses.

    ``conditions.dist`` replaces the camera's distortion; the set's ``camera`` is the one the images were taken
    with (its ``dist`` included)."""
    if setup not in ("eye-in-hand", "eye-to-hand"):
        raise ValueError(f"setup must be eye-in-hand or eye-to-hand, got {setup!r}")
    rng = np.random.default_rng(seed)
    hard_rng = np.random.default_rng([seed, 17])  # own stream: the clean draws below stay as they were
    camera = camera or default_camera()
    if conditions.dist:
        camera = Camera(camera.K, camera.width, camera.height, np.asarray(conditions.dist, dtype=np.float64))
    views = sample_cam_from_board(board, n_views, rng, target_spread=conditions.target_spread)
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
    true_bfg = list(bfg)
    bad = sorted(int(i) for i in hard_rng.choice(n_views, size=min(conditions.bad_poses, n_views), replace=False))
    for i in bad:
        bfg[i] = bfg[i] @ _random_motion(hard_rng, conditions.bad_pose_mm, conditions.bad_pose_deg)
    blur = [None] * n_views
    if conditions.blur_px[1] > 0:
        blur = [motion_blur_kernel(hard_rng.uniform(*conditions.blur_px), hard_rng.uniform(0, np.pi))
                for _ in range(n_views)]
    board_img = board.image(10.0)
    ideal = ideal_pixel_map(camera.scaled(supersample)) if camera.has_distortion else None
    images = [render_board_view(board, camera, v, supersample=supersample, image_noise=image_noise, rng=rng,
                                _board_img=board_img, blur_kernel=k, _ideal_map=ideal) for v, k in zip(views, blur)]
    return SyntheticSet(setup, board, camera, images, bfg, views, X, Y, [f"{i:03d}.png" for i in range(n_views)],
                        bad, true_bfg)


def _random_motion(rng: np.random.Generator, mm: tuple[float, float], deg: tuple[float, float]) -> Pose:
    """A rigid motion with a uniformly random axis and direction and magnitudes uniform in ``deg`` / ``mm``."""
    a, d = rng.normal(size=3), rng.normal(size=3)
    a *= np.radians(rng.uniform(*deg)) / np.linalg.norm(a)
    return Pose(axis_angle_to_rotmat(a), d * rng.uniform(*mm) / np.linalg.norm(d))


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
    cam["dist"] = (list(cam["dist"]) + [0.0] * 5)[:max(5, len(cam["dist"]))]
    write_json_atomic(out / "camera.json", cam)
    truth = s.truth_dict()
    truth["bad_robot_poses"] = [s.names[i] for i in s.bad_views]
    write_json_atomic(out / "truth.json", truth)
    return out
