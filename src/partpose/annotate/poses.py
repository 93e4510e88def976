"""Camera pose per frame from the board: ChArUco detection (sub-pixel corners, ``robot.board``), PnP
initialisation, then a bundle adjustment over the whole sequence (Triggs et al., "Bundle Adjustment -- A Modern
Synthesis"): all ``cam_from_world`` poses and, optionally, a per-corner correction of the printed board (kept
near the nominal board by a prior of ``board_sigma_mm``, which also fixes the gauge), robust (soft-L1) on the
corner reprojections, sparse Jacobian (``scipy.optimize.least_squares``). World frame = board frame (mm).

Frames with too few corners, or whose RMS reprojection after the adjustment is an outlier, are dropped with the
reason; the adjustment is then run again on the frames kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from partpose.errors import InputError
from partpose.geometry.pose import Pose
from partpose.robot.board import MIN_CORNERS, BoardSpec, Detection, board_pose, detect_charuco

OTHER_DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_250", "DICT_5X5_100", "DICT_5X5_250", "DICT_6X6_250",
                      "DICT_7X7_250", "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11")


@dataclass(frozen=True)
class PoseConfig:
    """Board poses and their joint refinement."""

    min_corners: int = MIN_CORNERS  # corners for a frame to count
    min_frames: int = 3  # usable frames needed
    sigma_px: float = 0.3  # corner noise used to weigh the terms (px)
    robust_px: float = 1.0  # soft-L1 scale on the reprojection (px)
    refine_board: bool = True  # also estimate a per-corner correction of the printed board
    board_sigma_mm: float = 0.2  # prior on that correction (printing / flatness tolerance)
    max_rms_px: float = 1.5  # a frame with RMS above max(this, outlier_factor x median) is dropped
    outlier_factor: float = 3.0
    corner_noise_px: float = 0.0  # Gaussian noise added to the detected corners (synthetic experiments)
    seed: int = 0


@dataclass
class FramePose:
    """One frame: corners found, ``cam_from_world`` (None when dropped), RMS before / after the adjustment (px)."""

    name: str
    n_corners: int
    cam_from_world: Pose | None = None
    rms_pnp_px: float = float("nan")
    rms_px: float = float("nan")
    dropped: str = ""  # reason, empty when kept


@dataclass
class PoseResult:
    frames: list[FramePose]
    board_offsets_mm: np.ndarray  # (N_corners, 3) correction of the board corners (zeros without refine_board)
    ba_cost: dict = field(default_factory=dict)

    @property
    def kept(self) -> list[int]:
        return [i for i, f in enumerate(self.frames) if not f.dropped]


def _rodrigues(rv: np.ndarray) -> np.ndarray:
    """(F, 3) axis-angle -> (F, 3, 3) rotations (vectorised Rodrigues)."""
    th = np.linalg.norm(rv, axis=1)[:, None, None]
    k = rv / np.maximum(th[:, :, 0], 1e-12)
    Kx = np.zeros((len(rv), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def detect_all(images, board: BoardSpec, camera, names, cfg: PoseConfig, progress=None) -> list[Detection]:
    """ChArUco corners per image (undistorted pixels), with ``corner_noise_px`` added when set."""
    rng = np.random.default_rng(cfg.seed)
    out = []
    for im in images:
        d = detect_charuco(im, board, camera)
        if cfg.corner_noise_px > 0 and len(d):
            d.uv = d.uv + rng.normal(0, cfg.corner_noise_px, d.uv.shape)
        out.append(d)
        if progress is not None:
            progress()
    return out


def _board_mismatch(images, board: BoardSpec, board_path) -> InputError:
    """Why no frame shows the board: markers of another dictionary, or markers but no corners."""
    import cv2

    grey = [im if im.ndim == 2 else cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images[:: max(1, len(images) // 5)]]
    own = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary)))
    n_own = sum(0 if (ids := own.detectMarkers(g)[1]) is None else len(ids) for g in grey)
    if n_own >= 4:
        return InputError(f"{board_path}: {board.dictionary} markers are found but no board corners: the board "
                          f"file does not match the images ({board.squares_x}x{board.squares_y} squares, "
                          f"legacy={board.legacy}?)")
    for name in OTHER_DICTIONARIES:
        if name == board.dictionary:
            continue
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        n = sum(0 if (ids := det.detectMarkers(g)[1]) is None else len(ids) for g in grey)
        if n >= 8:
            return InputError(f"{board_path}: the images show {name} markers, the board file says {board.dictionary}")
    return InputError(f"{board_path}: the board is not found in any frame (no {board.dictionary} markers)")


def estimate_poses(dets: list[Detection], names: list[str], board: BoardSpec, camera, cfg: PoseConfig,
                   images=None, board_path="board.json") -> PoseResult:
    """PnP per frame, bundle adjustment, outlier frames dropped (see the module docstring). ``images`` (optional)
    explain a board that is never found."""
    frames = [FramePose(n, len(d)) for n, d in zip(names, dets)]
    if all(len(d) == 0 for d in dets):
        raise _board_mismatch(images, board, board_path) if images is not None else \
            InputError(f"{board_path}: the board is not found in any frame")
    for f, d in zip(frames, dets):
        if len(d) < cfg.min_corners:
            f.dropped = f"only {len(d)} board corners found (needs {cfg.min_corners})"
            continue
        f.cam_from_world, f.rms_pnp_px = board_pose(d, camera)
    pnp_ok = [f for f in frames if not f.dropped]
    if pnp_ok and np.median([f.rms_pnp_px for f in pnp_ok]) > 5.0:
        raise InputError(f"{board_path}: the corners found do not fit the board geometry (median PnP reprojection "
                         f"{np.median([f.rms_pnp_px for f in pnp_ok]):.1f} px): the board file does not match the "
                         "images (squares, sizes or legacy pattern)")
    _require(frames, cfg, "after the corner count")
    offsets = np.zeros((len(board.corners_mm), 3))
    cost = {}
    for _round in range(3):  # adjust, drop outlier frames, adjust again
        keep = [i for i, f in enumerate(frames) if not f.dropped]
        poses, offsets, cost = bundle_adjust([dets[i] for i in keep], [frames[i].cam_from_world for i in keep],
                                             board, camera, cfg)
        for i, p in zip(keep, poses):
            frames[i].cam_from_world = p
            frames[i].rms_px = _rms(dets[i], p, board, offsets, camera)
        med = float(np.median([frames[i].rms_px for i in keep]))
        lim = max(cfg.max_rms_px, cfg.outlier_factor * med)
        bad = [i for i in keep if frames[i].rms_px > lim]
        if not bad:
            break
        for i in bad:
            frames[i].dropped = f"reprojection RMS {frames[i].rms_px:.2f} px > {lim:.2f} px (outlier)"
        _require(frames, cfg, "after dropping reprojection outliers")
    for f in frames:
        if f.dropped:
            f.cam_from_world = None
    return PoseResult(frames, offsets, cost)


def _require(frames, cfg: PoseConfig, when: str) -> None:
    n = sum(not f.dropped for f in frames)
    if n < cfg.min_frames:
        reasons = "; ".join(f"{f.name}: {f.dropped}" for f in frames if f.dropped)[:400]
        raise InputError(f"only {n} usable frame(s) {when} (needs {cfg.min_frames}): {reasons}")


def _rms(d: Detection, p: Pose, board: BoardSpec, offsets, camera) -> float:
    from partpose.geometry.camera import project

    uv = project(p.apply(board.corners_mm[d.ids] + offsets[d.ids]), camera.K)
    return float(np.sqrt(np.mean(np.sum((uv - d.uv) ** 2, axis=1))))


def bundle_adjust(dets: list[Detection], init: list[Pose], board: BoardSpec, camera, cfg: PoseConfig):
    """Refine ``cam_from_world`` per frame (and the board corner offsets) on all corner observations.
    Returns (poses, offsets (N, 3) mm, cost dict)."""
    import cv2
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    X0 = board.corners_mm
    nc, nf = len(X0), len(dets)
    fi = np.concatenate([np.full(len(d), k) for k, d in enumerate(dets)])
    ci = np.concatenate([d.ids for d in dets])
    uv = np.concatenate([d.uv for d in dets])
    used = np.unique(ci)
    col = {c: k for k, c in enumerate(used)}  # only corners seen get offset parameters
    oi = np.array([col[c] for c in ci])
    no = len(used) if cfg.refine_board else 0
    x0 = np.concatenate([np.concatenate([cv2.Rodrigues(p.R)[0].reshape(3), p.t]) for p in init] + [np.zeros(3 * no)])
    K = camera.K

    def residuals(x):
        cam = x[:6 * nf].reshape(nf, 6)
        R = _rodrigues(cam[:, :3])
        Xw = X0[ci] + (x[6 * nf:].reshape(no, 3)[oi] if no else 0.0)
        Xc = np.einsum("nij,nj->ni", R[fi], Xw) + cam[fi, 3:]
        p = Xc[:, :2] / Xc[:, 2:3]
        pred = np.stack([K[0, 0] * p[:, 0] + K[0, 2], K[1, 1] * p[:, 1] + K[1, 2]], axis=1)
        r = ((pred - uv) / cfg.sigma_px).reshape(-1)
        if no:
            r = np.concatenate([r, x[6 * nf:] / cfg.board_sigma_mm])
        return r

    n_obs = len(ci)
    A = lil_matrix((2 * n_obs + 3 * no, len(x0)), dtype=np.int8)
    rows = np.arange(n_obs)
    for k in range(6):
        A[2 * rows, 6 * fi + k] = 1
        A[2 * rows + 1, 6 * fi + k] = 1
    if no:
        for k in range(3):
            A[2 * rows, 6 * nf + 3 * oi + k] = 1
            A[2 * rows + 1, 6 * nf + 3 * oi + k] = 1
        A[2 * n_obs + np.arange(3 * no), 6 * nf + np.arange(3 * no)] = 1
    f_scale = cfg.robust_px / cfg.sigma_px
    r0 = residuals(x0)
    res = least_squares(residuals, x0, jac_sparsity=A, loss="soft_l1", f_scale=f_scale, x_scale="jac",
                        method="trf", xtol=1e-10, ftol=1e-10, max_nfev=50)
    cam = res.x[:6 * nf].reshape(nf, 6)
    poses = [Pose(cv2.Rodrigues(c[:3])[0], c[3:]) for c in cam]
    offsets = np.zeros((nc, 3))
    if no:
        offsets[used] = res.x[6 * nf:].reshape(no, 3)
    # RMS of the 2D corner distance (px), as the per-frame figures
    cost = {"initial_rms_px": float(np.sqrt(2 * np.mean(r0[:2 * n_obs] ** 2)) * cfg.sigma_px),
            "final_rms_px": float(np.sqrt(2 * np.mean(res.fun[:2 * n_obs] ** 2)) * cfg.sigma_px),
            "n_observations": int(n_obs), "n_frames": int(nf), "iterations": int(res.nfev)}
    return poses, offsets, cost
