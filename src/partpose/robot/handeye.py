"""Hand-eye calibration from ChArUco views: OpenCV closed forms, then a joint refinement on reprojection error.

Unknowns (both solved, mm):

* ``eye-in-hand`` (camera on the flange, board fixed): ``X = gripper_from_cam``, ``Y = base_from_board``;
  per view ``cam_from_board_i = X^-1 @ gripper_from_base_i @ Y``.
* ``eye-to-hand`` (camera fixed, board held by the gripper): ``X = base_from_cam``, ``Y = gripper_from_board``;
  per view ``cam_from_board_i = X^-1 @ base_from_gripper_i @ Y``.

This is the loop ``A_i Y = X B_i`` of seed 004 (Eq. 4-5). Seed 004 minimises the loop-closure difference; we
take the OpenCV solutions (``calibrateHandEye`` all methods, ``calibrateRobotWorldHandEye`` both methods) and
Park on minimal 3-view sets as hypotheses, keep the one with the least median loop error in px (LMedS), and
refine X and Y jointly on the corner reprojection error (robust Huber loss, 1 px), which weighs each view by
what the camera actually measured. Views with a wrong robot pose reading are found by a forward search (each
view judged by a fit it is not part of) and left out (``solve``; docs/robot.md has the numbers).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.errors import FormatError, InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat, rotation_angle_deg, rotmat_to_axis_angle
from partpose.robot.board import MIN_CORNERS, BoardSpec, Detection, board_pose, calibrate_intrinsics, detect_charuco

SETUPS = ("eye-in-hand", "eye-to-hand")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
HAND_EYE_METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
ROBOT_WORLD_METHODS = ("SHAH", "LI")


@dataclass
class View:
    name: str
    base_from_gripper: Pose
    det: Detection
    cam_from_board: Pose  # from PnP
    pnp_rms_px: float


@dataclass
class HandEyeResult:
    setup: str
    X: Pose  # gripper_from_cam (eye-in-hand) or base_from_cam (eye-to-hand)
    Y: Pose  # base_from_board (eye-in-hand) or gripper_from_board (eye-to-hand)
    method: str
    camera: Camera
    per_image: list[dict]
    residual_mm: float
    residual_deg: float
    reproj_rms_px: float
    initial: dict[str, tuple[Pose, Pose]] = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    initial_inliers: dict[str, tuple[Pose, Pose]] = field(default_factory=dict)

    @property
    def x_name(self) -> str:
        return "gripper_from_cam" if self.setup == "eye-in-hand" else "base_from_cam"

    @property
    def y_name(self) -> str:
        return "base_from_board" if self.setup == "eye-in-hand" else "gripper_from_board"

    def _poses(self, d: dict[str, tuple[Pose, Pose]]) -> dict:
        return {k: {self.x_name: x.to_list16(), self.y_name: y.to_list16()} for k, (x, y) in d.items()}

    def to_dict(self) -> dict:
        return {
            "setup": self.setup,
            self.x_name: self.X.to_list16(),
            self.y_name: self.Y.to_list16(),
            "method": self.method,
            "residual_mm": self.residual_mm,
            "residual_deg": self.residual_deg,
            "reproj_rms_px": self.reproj_rms_px,
            "outliers": [p["image"] for p in self.per_image if p["outlier"]],
            "per_image": self.per_image,
            "skipped": self.skipped,
            "initial": self._poses(self.initial),
            "initial_inliers": self._poses(self.initial_inliers),
            "camera": self.camera.to_dict(),
        }


# --- small SE(3) helpers ------------------------------------------------------------------------------------
def _exp(v) -> Pose:
    return Pose(axis_angle_to_rotmat(np.asarray(v[:3])), np.asarray(v[3:6]))


def _mean_pose(poses: list[Pose]) -> Pose:
    M = sum(p.R for p in poses)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    return Pose(R, np.mean([p.t for p in poses], axis=0))


def pose_error(a: Pose, b: Pose) -> tuple[float, float]:
    """(translation mm, rotation deg) between two poses."""
    return float(np.linalg.norm(a.t - b.t)), float(rotation_angle_deg(a.R, b.R))


def predict_cam_from_board(setup: str, X: Pose, Y: Pose, base_from_gripper: Pose) -> Pose:
    if setup == "eye-in-hand":
        return X.inverse() @ base_from_gripper.inverse() @ Y
    return X.inverse() @ base_from_gripper @ Y


def _project(pts_cam: np.ndarray, camera: Camera) -> np.ndarray:
    """Camera-frame points (N, 3) -> distorted pixels (N, 2), OpenCV model (k1, k2, p1, p2, k3)."""
    x = pts_cam[:, 0] / pts_cam[:, 2]
    y = pts_cam[:, 1] / pts_cam[:, 2]
    d = np.zeros(5)
    d[: min(5, camera.dist.size)] = camera.dist[:5]
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = camera.K
    return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)


# --- closed forms (OpenCV) ------------------------------------------------------------------------------------
def _Y_from_X(setup: str, X: Pose, views: list[View]) -> Pose:
    if setup == "eye-in-hand":
        return _mean_pose([v.base_from_gripper @ X @ v.cam_from_board for v in views])
    return _mean_pose([v.base_from_gripper.inverse() @ X @ v.cam_from_board for v in views])


def opencv_solutions(setup: str, views: list[View]) -> dict[str, tuple[Pose, Pose]]:
    """All OpenCV hand-eye solutions: ``{"TSAI": (X, Y), ..., "RW_SHAH": (X, Y), "RW_LI": (X, Y)}``."""
    import cv2

    A = [v.base_from_gripper if setup == "eye-in-hand" else v.base_from_gripper.inverse() for v in views]
    Rg = [a.R for a in A]
    tg = [a.t.reshape(3, 1) for a in A]
    Rc = [v.cam_from_board.R for v in views]
    tc = [v.cam_from_board.t.reshape(3, 1) for v in views]
    out = {}
    for m in HAND_EYE_METHODS:
        try:
            R, t = cv2.calibrateHandEye(Rg, tg, Rc, tc, method=getattr(cv2, f"CALIB_HAND_EYE_{m}"))
            X = Pose(R, t.reshape(3)).orthonormalized()
            out[m] = (X, _Y_from_X(setup, X, views))
        except (cv2.error, InputError):
            continue
    # robot-world-hand-eye: cam_from_board_i = cam_from_"gripper" @ "gripper"_from_"base"_i @ "base"_from_board
    # with "gripper"/"base" = gripper/base (eye-in-hand) or base/gripper (eye-to-hand).
    B = [v.base_from_gripper.inverse() if setup == "eye-in-hand" else v.base_from_gripper for v in views]
    for m in ROBOT_WORLD_METHODS:
        try:
            R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
                Rc, tc, [b.R for b in B], [b.t.reshape(3, 1) for b in B],
                method=getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{m}"))
            cam_from_g = Pose(R_gc, t_gc.reshape(3)).orthonormalized()
            board_from_b = Pose(R_bw, t_bw.reshape(3)).orthonormalized()
            out["RW_" + m] = (cam_from_g.inverse(), board_from_b.inverse())
        except (cv2.error, InputError):
            continue
    return out


def loop_residuals(setup: str, X: Pose, Y: Pose, views: list[View]) -> tuple[np.ndarray, np.ndarray]:
    """Per view: (mm at the board centre, deg) between the PnP board pose and the one predicted by X, Y."""
    mm, deg = [], []
    for v in views:
        c = v.det.xyz.mean(axis=0)
        P = predict_cam_from_board(setup, X, Y, v.base_from_gripper)
        mm.append(float(np.linalg.norm(P.apply(c) - v.cam_from_board.apply(c))))
        deg.append(float(rotation_angle_deg(P.R, v.cam_from_board.R)))
    return np.array(mm), np.array(deg)


# --- joint refinement ---------------------------------------------------------------------------------------
class _Corners:
    """All corners of all views stacked once (``idx`` (N,) view index, ``xyz`` (N, 3) mm, ``uv`` (N, 2) px) and
    each view's robot transform ``B_i`` (so that ``cam_from_board_i = X^-1 @ B_i @ Y``)."""

    def __init__(self, setup: str, views: list[View]):
        self.n = len(views)
        self.B = np.stack([(v.base_from_gripper.inverse() if setup == "eye-in-hand" else v.base_from_gripper).matrix
                           for v in views])
        self.idx = np.concatenate([np.full(len(v.det), i) for i, v in enumerate(views)])
        self.xyz = np.concatenate([v.det.xyz for v in views])
        self.uv = np.concatenate([v.det.uv for v in views])
        self.count = np.bincount(self.idx, minlength=self.n)
        self.P_pnp = np.stack([v.cam_from_board.matrix for v in views])

    def _uv(self, P: np.ndarray, camera: Camera) -> np.ndarray:
        Pi = P[self.idx]
        return _project(np.einsum("nij,nj->ni", Pi[:, :3, :3], self.xyz) + Pi[:, :3, 3], camera)

    def errors(self, Xm: np.ndarray, Ym: np.ndarray, camera: Camera) -> np.ndarray:
        """(N, 2) px: projected minus detected corners under the 4x4 matrices X, Y."""
        return self._uv(np.linalg.inv(Xm)[None] @ self.B @ Ym[None], camera) - self.uv

    def _per_view(self, e: np.ndarray) -> np.ndarray:
        return np.sqrt(np.bincount(self.idx, np.sum(e * e, axis=1), minlength=self.n) / self.count)

    def rms(self, Xm: np.ndarray, Ym: np.ndarray, camera: Camera) -> np.ndarray:
        """(n_views,) px: RMS reprojection error of the detected corners."""
        return self._per_view(self.errors(Xm, Ym, camera))

    def loop_px(self, Xm: np.ndarray, Ym: np.ndarray, camera: Camera) -> np.ndarray:
        """(n_views,) px: RMS distance between the corners projected by X, Y and by the view's own PnP pose. The
        corner noise the PnP fit absorbs is gone, so a wrong robot pose stands out several times more clearly
        than in ``rms`` (which carries the full per-corner noise of every view)."""
        P = np.linalg.inv(Xm)[None] @ self.B @ Ym[None]
        return self._per_view(self._uv(P, camera) - self._uv(self.P_pnp, camera))


def refine(setup: str, X0: Pose, Y0: Pose, views: list[View], camera: Camera, loss: str = "huber",
           f_scale_px: float = 1.0) -> tuple[Pose, Pose]:
    """Minimise the corner reprojection error of all views over X and Y (12 parameters)."""
    from scipy.optimize import least_squares

    c = _Corners(setup, views)
    X0m, Y0m = X0.matrix, Y0.matrix

    def T(p):
        M = np.eye(4)
        M[:3, :3] = axis_angle_to_rotmat(p[:3])
        M[:3, 3] = p[3:6]
        return M

    sol = least_squares(lambda p: c.errors(X0m @ T(p[:6]), Y0m @ T(p[6:]), camera).reshape(-1), np.zeros(12),
                        method="trf", loss=loss, f_scale=f_scale_px, x_scale="jac", xtol=1e-10, ftol=1e-10,
                        gtol=1e-10, max_nfev=100)
    return Pose.from_matrix(X0m @ T(sol.x[:6])), Pose.from_matrix(Y0m @ T(sol.x[6:]))


def reprojection_rms(setup: str, X: Pose, Y: Pose, views: list[View], camera: Camera) -> np.ndarray:
    """(n_views,) RMS corner reprojection error (px) of each view under X, Y."""
    return _Corners(setup, views).rms(X.matrix, Y.matrix, camera)


def _subset_hypotheses(setup: str, views: list[View], max_subsets: int, seed: int) -> list[tuple[Pose, Pose]]:
    """RANSAC-style hypotheses: ``calibrateHandEye`` (Park) on minimal sets of 3 views (2 motions, the least
    that fixes X), all triples when there are at most ``max_subsets``, else that many random ones."""
    import itertools

    import cv2

    n = len(views)
    triples = list(itertools.combinations(range(n), 3))
    if len(triples) > max_subsets:
        rng = np.random.default_rng(seed)
        triples = [triples[i] for i in rng.choice(len(triples), max_subsets, replace=False)]
    out = []
    for tr in triples:
        sub = [views[i] for i in tr]
        A = [v.base_from_gripper if setup == "eye-in-hand" else v.base_from_gripper.inverse() for v in sub]
        try:
            R, t = cv2.calibrateHandEye([a.R for a in A], [a.t.reshape(3, 1) for a in A],
                                        [v.cam_from_board.R for v in sub],
                                        [v.cam_from_board.t.reshape(3, 1) for v in sub],
                                        method=cv2.CALIB_HAND_EYE_PARK)
            X = Pose(R, t.reshape(3)).orthonormalized()
        except (cv2.error, InputError):
            continue
        if np.all(np.isfinite(X.matrix)):
            out.append((X, _Y_from_X(setup, X, sub)))
    return out


def _outliers(px: np.ndarray, ref: np.ndarray, factor: float, min_px: float) -> np.ndarray:
    """Views whose error is above max(``min_px``, ``factor`` x the scale), the scale being the median error of the
    ``ref`` views (those fitted) times sqrt((n + 2) / (n - 2)): the 12 unknowns absorb on average 2/n of each
    view's 6 pose degrees of freedom, so a view outside the fit is predicted that much worse than a fitted one."""
    n = int(ref.sum())
    return px > max(min_px, factor * float(np.median(px[ref])) * np.sqrt((n + 2) / max(n - 2, 1)))


def solve(setup: str, views: list[View], camera: Camera, outlier_factor: float = 3.0,
          outlier_min_px: float = 1.0, skipped: list[dict] | None = None, max_subsets: int = 200,
          seed: int = 0) -> HandEyeResult:
    """Closed forms on all views + minimal-subset hypotheses -> the one with the least median loop error in px
    (LMedS, Rousseeuw 1984: robust to up to half the views having wrong robot poses; ``_Corners.loop_px``) ->
    joint refinement on the half it explains best -> forward search: views whose loop error under that fit is
    below max(``outlier_min_px``, ``outlier_factor`` x the inliers' median) join, refit, repeat; the rest are
    outliers (a wrong robot pose that moves the board by less than ~3x the PnP noise is not detectable).

    ``initial`` holds each OpenCV method on all views; ``initial_inliers`` the same on the final inliers."""
    if setup not in SETUPS:
        raise InputError(f"setup must be one of {', '.join(SETUPS)}, got {setup!r}")
    if len(views) < 3:
        raise InputError(f"hand-eye calibration needs at least 3 usable views, got {len(views)}")
    t0 = time.perf_counter()
    _check_motion(views)
    init = opencv_solutions(setup, views)
    if not init:
        raise InputError("no OpenCV hand-eye method found a solution (degenerate robot motion?)")
    hyps = list(init.items())
    if len(views) > 3:
        hyps += [(f"subset{i}", xy) for i, xy in enumerate(_subset_hypotheses(setup, views, max_subsets, seed))]
    corners = _Corners(setup, views)
    scored = [(float(np.median(corners.loop_px(x.matrix, y.matrix, camera))), k, (x, y)) for k, (x, y) in hyps]
    _, method, (X, Y) = min(scored, key=lambda e: e[0])
    # forward search (Atkinson & Riani 2000): refine on the half of the views the hypothesis explains best, then
    # admit the views the current fit predicts within the threshold, refit, until none is admitted. A view is
    # always judged by a fit it is not part of, so a wrong robot pose cannot hide by pulling the fit towards it.
    loop = corners.loop_px(X.matrix, Y.matrix, camera)
    inl = np.zeros(len(views), bool)
    inl[np.argsort(loop)[:max(3, (len(views) + 2) // 2)]] = True
    while True:
        X, Y = refine(setup, X, Y, [v for v, c in zip(views, inl) if c], camera)
        loop = corners.loop_px(X.matrix, Y.matrix, camera)
        add = ~inl & ~_outliers(loop, inl, outlier_factor, outlier_min_px)
        if not add.any():
            break
        inl |= add
    rms = reprojection_rms(setup, X, Y, views, camera)
    outlier = ~inl
    init_inl = init if inl.all() else opencv_solutions(setup, [v for v, c in zip(views, inl) if c])
    mm, deg = loop_residuals(setup, X, Y, views)
    per = [{"image": v.name, "n_corners": len(v.det), "pnp_rms_px": round(v.pnp_rms_px, 4),
            "reproj_rms_px": round(float(r), 4), "loop_px": round(float(lp), 4), "residual_mm": round(float(a), 4),
            "residual_deg": round(float(b), 5), "outlier": bool(o)}
           for v, r, lp, a, b, o in zip(views, rms, loop, mm, deg, outlier)]
    start = "subset" if method.startswith("subset") else method
    return HandEyeResult(setup, X, Y, f"{start}+refine", camera, per, float(mm[inl].mean()), float(deg[inl].mean()),
                         float(np.sqrt(np.mean(rms[inl] ** 2))), init, skipped or [], time.perf_counter() - t0,
                         init_inl)


def _check_motion(views: list[View]) -> None:
    R0 = views[0].base_from_gripper.R
    ang = [float(rotation_angle_deg(v.base_from_gripper.R, R0)) for v in views[1:]]
    if max(ang) < 2.0:
        raise InputError(f"the robot poses hardly rotate (max {max(ang):.2f} deg between views); hand-eye calibration "
                         "needs rotations about at least two different axes")
    axes = [rotmat_to_axis_angle(v.base_from_gripper.R @ R0.T) for v in views[1:]]
    axes = np.array([a / np.linalg.norm(a) for a, g in zip(axes, ang) if g > 2.0])
    if len(axes) < 2 or np.linalg.matrix_rank(axes, tol=0.05) < 2:
        raise InputError("all robot rotations are about one axis; hand-eye calibration needs two different axes")


# --- files --------------------------------------------------------------------------------------------------
def read_robot_poses(path) -> list[tuple[str, Pose]]:
    """``[{"image": "000.png", "base_from_gripper": 16 numbers row-major (mm)}, ...]``."""
    from partpose.data.io import read_json

    path = Path(path)
    data = read_json(path)
    if isinstance(data, dict) and "poses" in data:
        data = data["poses"]
    if not isinstance(data, list):
        raise FormatError(path, 'expected a list of {"image": ..., "base_from_gripper": 16 numbers}')
    out, seen = [], set()
    for i, e in enumerate(data):
        if not isinstance(e, dict) or "image" not in e or "base_from_gripper" not in e:
            raise FormatError(path, f'entry {i}: expected {{"image": ..., "base_from_gripper": 16 numbers}}')
        name = str(e["image"])
        if name in seen:
            raise FormatError(path, f"entry {i}: image {name!r} is listed twice")
        seen.add(name)
        try:
            T = np.asarray(e["base_from_gripper"], dtype=np.float64)
            P = Pose.from_matrix(T).orthonormalized()
        except (InputError, TypeError, ValueError) as err:
            raise FormatError(path, f"entry {i} ({name}): bad base_from_gripper ({err})") from None
        if abs(np.linalg.det(Pose.from_matrix(T).R) - 1) > 1e-3:
            raise FormatError(path, f"entry {i} ({name}): base_from_gripper rotation is not a rotation matrix")
        out.append((name, P))
    if out and max(np.linalg.norm(p.t) for _, p in out) < 5.0:
        raise FormatError(path, "all robot translations are below 5 mm: the file looks like metres, expected mm")
    return out


def load_views(images_dir, poses_path, board: BoardSpec, camera: Camera | None, skip_missing: bool = False,
               corner_noise_px: float = 0.0, seed: int = 0) -> tuple[list[View], list[dict], Camera]:
    """Match images to robot poses, detect the board, estimate the board pose per view.

    Without ``camera`` the intrinsics are calibrated from the same detections first. ``corner_noise_px`` adds
    Gaussian noise (px, per coordinate) to the detected corners, for experiments with synthetic images.
    """
    from partpose.data.io import read_image

    images_dir, poses_path = Path(images_dir), Path(poses_path)
    if not images_dir.is_dir():
        raise InputError(f"{images_dir}: images folder not found")
    poses = read_robot_poses(poses_path)
    files = {p.name for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    missing = [n for n, _ in poses if n not in files]
    if missing:
        raise InputError(f"{poses_path}: names {len(missing)} image(s) not in {images_dir}: {', '.join(missing[:5])}"
                         f"{' ...' if len(missing) > 5 else ''} (the robot-pose file does not match the images)")
    extra = sorted(files - {n for n, _ in poses})
    if extra:
        raise InputError(f"{images_dir}: {len(extra)} image(s) have no robot pose in {poses_path}: "
                         f"{', '.join(extra[:5])}{' ...' if len(extra) > 5 else ''}")
    if len(poses) < 3:
        raise InputError(f"{poses_path}: hand-eye calibration needs at least 3 views, the file lists {len(poses)}")
    rng = np.random.default_rng(seed)
    dets, skipped, shape = [], [], None
    for name, _ in poses:
        im = read_image(images_dir / name, flags="gray")
        if shape is None:
            shape = im.shape
        elif im.shape != shape:
            raise InputError(f"{images_dir / name}: image size {im.shape[1]}x{im.shape[0]} differs from the first "
                             f"image ({shape[1]}x{shape[0]})")
        if camera is not None and (im.shape[1], im.shape[0]) != (camera.width, camera.height):
            raise InputError(f"{images_dir / name}: image is {im.shape[1]}x{im.shape[0]} but the camera file says "
                             f"{camera.width}x{camera.height}")
        d = detect_charuco(im, board, camera)
        if len(d) < MIN_CORNERS:
            msg = f"{images_dir / name}: board not found ({len(d)} ChArUco corners, need {MIN_CORNERS})"
            if not skip_missing:
                raise InputError(msg + "; check the board file or pass --skip-missing to drop such views")
            skipped.append({"image": name, "reason": f"board not found ({len(d)} corners)"})
            dets.append(None)
            continue
        if corner_noise_px > 0:
            d = Detection(d.ids, d.uv + rng.normal(0, corner_noise_px, d.uv.shape), d.xyz)
        dets.append(d)
    usable = [d for d in dets if d is not None]
    if len(usable) < 3:
        raise InputError(f"{images_dir}: only {len(usable)} usable view(s) (board found in "
                         f"{len(usable)} of {len(poses)} images); hand-eye calibration needs at least 3")
    if camera is None:
        camera, _ = calibrate_intrinsics(usable, shape[1], shape[0])
    views = []
    for (name, bfg), d in zip(poses, dets):
        if d is None:
            continue
        P, rms = board_pose(d, camera)
        views.append(View(name, bfg, d, P, rms))
    return views, skipped, camera


def calibrate_from_files(images_dir, poses_path, board_path, camera_path=None, setup: str = "eye-in-hand",
                         skip_missing: bool = False, corner_noise_px: float = 0.0, seed: int = 0) -> HandEyeResult:
    board = BoardSpec.from_json(board_path)
    camera = Camera.from_json(camera_path) if camera_path else None
    views, skipped, camera = load_views(images_dir, poses_path, board, camera, skip_missing, corner_noise_px, seed)
    return solve(setup, views, camera, skipped=skipped)
