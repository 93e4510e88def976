"""ChArUco calibration boards: the board file, detection with sub-pixel corners, board pose per image.

Board frame (OpenCV ``CharucoBoard``): origin at the outer top-left corner of the printed board, x along the
squares_x direction, y along squares_y (down the printed image), z into the board; mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose

#: at least this many ChArUco corners for a view to count (PnP on fewer is too fragile)
MIN_CORNERS = 6


@dataclass(frozen=True)
class BoardSpec:
    """``{"type": "charuco", "squares_x", "squares_y", "square_mm", "marker_mm", "dictionary"}``."""

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self):
        import cv2

        if self.squares_x < 2 or self.squares_y < 2:
            raise InputError(f"board needs at least 2x2 squares, got {self.squares_x}x{self.squares_y}")
        if not (0 < self.marker_mm < self.square_mm):
            raise InputError(f"board marker_mm ({self.marker_mm}) must be in (0, square_mm={self.square_mm})")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise InputError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100, DICT_6X6_250)")

    @classmethod
    def from_dict(cls, d: dict, name: str = "board") -> BoardSpec:
        if not isinstance(d, dict):
            raise InputError(f"{name}: board must be a JSON object")
        if d.get("type", "charuco") != "charuco":
            raise InputError(f"{name}: only type 'charuco' boards are supported, got {d.get('type')!r}")
        try:
            return cls(int(d["squares_x"]), int(d["squares_y"]), float(d["square_mm"]), float(d["marker_mm"]),
                       str(d.get("dictionary", "DICT_5X5_100")), bool(d.get("legacy", False)))
        except KeyError as e:
            raise InputError(f"{name}: board is missing field {e.args[0]!r}") from None
        except InputError as e:
            raise InputError(f"{name}: {e}") from None
        except (TypeError, ValueError) as e:
            raise InputError(f"{name}: board has a bad value ({e})") from None

    @classmethod
    def from_json(cls, path) -> BoardSpec:
        from partpose.data.io import read_json

        return cls.from_dict(read_json(path), name=str(path))

    def to_dict(self) -> dict:
        return {"type": "charuco", "squares_x": self.squares_x, "squares_y": self.squares_y,
                "square_mm": self.square_mm, "marker_mm": self.marker_mm, "dictionary": self.dictionary}

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    def cv_board(self):
        import cv2

        dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm, self.marker_mm, dic)
        if self.legacy:
            b.setLegacyPattern(True)
        return b

    @property
    def corners_mm(self) -> np.ndarray:
        """(N, 3) inner chessboard corners in the board frame, index = ChArUco corner id."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def image(self, px_per_mm: float) -> np.ndarray:
        """The printed board as a uint8 grey image, no margin; pixel (u, v) centre = board ((u+.5)/ppm, (v+.5)/ppm)."""
        w, h = self.size_mm
        size = (round(w * px_per_mm), round(h * px_per_mm))
        return self.cv_board().generateImage(size, marginSize=0, borderBits=1)


@dataclass
class Detection:
    """ChArUco corners found in one image: ``ids`` (N,), ``uv`` (N, 2) px (as detected, distorted), ``xyz`` (N, 3) mm."""

    ids: np.ndarray
    uv: np.ndarray
    xyz: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


def detect_charuco(image: np.ndarray, board: BoardSpec, camera: Camera | None = None) -> Detection:
    """Detect the board's markers and interpolate the ChArUco corners (sub-pixel refined by OpenCV,
    then once more with ``cornerSubPix``). Returns an empty Detection when the board is not found."""
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    cb = board.cv_board()
    cp = cv2.aruco.CharucoParameters()
    if camera is not None:
        cp.cameraMatrix = camera.K
        cp.distCoeffs = camera.dist if camera.dist.size else np.zeros(5)
    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.CharucoDetector(cb, cp, dp)
    corners, ids, _, _ = det.detectBoard(gray)
    if ids is None or len(ids) == 0:
        return Detection(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)))
    corners = corners.reshape(-1, 1, 2).astype(np.float32)
    # window ~ a third of the smallest square side seen in the image, at least 3 px
    win = 5
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), crit)
    ids = ids.reshape(-1).astype(int)
    order = np.argsort(ids)
    ids = ids[order]
    return Detection(ids, corners.reshape(-1, 2)[order].astype(np.float64), board.corners_mm[ids])


def board_pose(det: Detection, camera: Camera) -> tuple[Pose, float]:
    """``cam_from_board`` by PnP (IPPE init + LM refinement) and its RMS reprojection error (px)."""
    import cv2

    if len(det) < 4:
        raise InputError(f"board pose needs at least 4 corners, got {len(det)}")
    dist = camera.dist if camera.dist.size else np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(det.xyz, det.uv, camera.K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(det.xyz, det.uv, camera.K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    rvec, tvec = cv2.solvePnPRefineLM(det.xyz, det.uv, camera.K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(det.xyz, rvec, tvec, camera.K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.uv) ** 2, axis=1))))
    return Pose.from_rvec_tvec(rvec.reshape(3), tvec.reshape(3)), rms


def calibrate_intrinsics(dets: list[Detection], width: int, height: int, fix_k3: bool = True) -> tuple[Camera, float]:
    """Camera intrinsics from ChArUco detections (``cv2.calibrateCamera``); returns (camera, RMS px)."""
    import cv2

    dets = [d for d in dets if len(d) >= MIN_CORNERS]
    if len(dets) < 3:
        raise InputError(f"intrinsics calibration needs at least 3 views with the board, got {len(dets)}")
    obj = [d.xyz.astype(np.float32).reshape(-1, 1, 3) for d in dets]
    img = [d.uv.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, (width, height), None, None, flags=flags)
    return Camera(K, width, height, dist.reshape(-1)[:5]), float(rms)


def load_board(path: Path | str) -> BoardSpec:
    return BoardSpec.from_json(path)
