"""An annotation sequence folder: ``rgb/``, optional ``depth/``, ``camera.json`` (BOP camera, optional
``depth_scale`` mm per unit), ``board.json`` (the ChArUco board of ``partpose calibrate``). Everything is checked
before any work starts, and every problem names the file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.robot.board import BoardSpec

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: plausible working range of a depth camera (mm); medians outside it mean a unit mix-up
DEPTH_RANGE_MM = (100.0, 5000.0)


@dataclass(frozen=True)
class Sequence:
    """A checked sequence. ``names`` are the frame stems (sorted); ``depth_paths`` None without depth."""

    root: Path
    names: list[str]
    rgb_paths: list[Path]
    depth_paths: list[Path] | None
    camera: Camera
    depth_scale: float
    board: BoardSpec
    camera_path: Path
    board_path: Path
    #: the camera as calibrated when it has lens distortion: images are undistorted on load to ``camera`` (same K)
    distorted: Camera | None = None

    @property
    def has_depth(self) -> bool:
        return self.depth_paths is not None

    def __len__(self) -> int:
        return len(self.names)

    def rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``i``."""
        from partpose.data.io import read_image

        im = read_image(self.rgb_paths[i], "color")
        return im if self.distorted is None else self._undistort(im, nearest=False)

    def depth(self, i: int) -> np.ndarray | None:
        """(H, W) float32 mm of frame ``i`` (0 = no measurement), None without depth."""
        from partpose.data.io import read_depth

        if self.depth_paths is None:
            return None
        d = read_depth(self.depth_paths[i], self.depth_scale)
        return d if self.distorted is None else self._undistort(d, nearest=True)

    def _undistort(self, im: np.ndarray, nearest: bool) -> np.ndarray:
        """Remap to the ideal pinhole of the same K (depth: nearest neighbour, no mixing across edges)."""
        import cv2

        c = self.distorted
        m1, m2 = cv2.initUndistortRectifyMap(c.K, c.dist, None, c.K, (c.width, c.height), cv2.CV_32FC1)
        return cv2.remap(im, m1, m2, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)


def _images(folder: Path) -> dict[str, Path]:
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}


def load_sequence(root, use_depth: bool = True) -> Sequence:
    """Check and open a sequence folder (see the module docstring). ``use_depth=False`` ignores ``depth/``."""
    import cv2

    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: sequence folder not found")
    rgb_dir, depth_dir = root / "rgb", root / "depth"
    if not rgb_dir.is_dir():
        raise InputError(f"{rgb_dir}: the sequence has no rgb/ folder")
    rgb = _images(rgb_dir)
    if not rgb:
        raise InputError(f"{rgb_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    cam_path, board_path = root / "camera.json", root / "board.json"
    if not cam_path.exists():
        raise InputError(f"{cam_path}: camera file not found (BOP camera: cam_K, width, height, depth_scale)")
    if not board_path.exists():
        raise InputError(f"{board_path}: board file not found (the ChArUco board of partpose calibrate)")
    camera = Camera.from_json(cam_path)
    from partpose.data.io import read_json

    depth_scale = float(read_json(cam_path).get("depth_scale", 1.0))
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"{cam_path}: depth_scale must be a positive number (mm per depth unit), got {depth_scale}")
    board = BoardSpec.from_json(board_path)
    if board.square_mm < 2.0:
        raise InputError(f"{board_path}: square_mm={board.square_mm} looks like metres; board sizes are in mm")
    names = sorted(rgb)
    # every image must have the camera's size (header read only)
    for n in names:
        im = cv2.imread(str(rgb[n]), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise InputError(f"{rgb[n]}: not a readable image")
        if im.shape[:2] != (camera.height, camera.width):
            raise InputError(f"{rgb[n]}: image is {im.shape[1]}x{im.shape[0]} but {cam_path} says "
                             f"{camera.width}x{camera.height}")
    depth_paths = None
    if use_depth and depth_dir.is_dir():
        dep = _images(depth_dir)
        missing = [n for n in names if n not in dep]
        if missing:
            raise InputError(f"{depth_dir}: no depth image for rgb frame(s) {', '.join(missing[:5])}")
        depth_paths = [dep[n] for n in names]
        _check_depth(depth_paths, depth_scale, camera, cam_path)
    distorted = camera if camera.has_distortion else None
    pinhole = Camera(camera.K, camera.width, camera.height)
    return Sequence(root, names, [rgb[n] for n in names], depth_paths, pinhole, depth_scale, board, cam_path,
                    board_path, distorted)


def _check_depth(paths: list[Path], depth_scale: float, camera: Camera, cam_path: Path) -> None:
    """Size and unit checks on the depth images (all sizes, the units on a few frames)."""
    import cv2

    probe = set(np.linspace(0, len(paths) - 1, min(3, len(paths))).round().astype(int).tolist())
    for i, p in enumerate(paths):
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError(f"{p}: not a readable depth image")
        if d.shape[:2] != (camera.height, camera.width):
            raise InputError(f"{p}: depth is {d.shape[1]}x{d.shape[0]} but the rgb images (and {cam_path}) are "
                             f"{camera.width}x{camera.height}")
        if d.ndim != 2:
            raise InputError(f"{p}: depth must be one channel (uint16 PNG, BOP), got {d.shape[2]} channels")
        if i in probe:
            v = d[d > 0].astype(np.float64) * depth_scale
            if v.size == 0:
                continue
            med = float(np.median(v))
            if med < DEPTH_RANGE_MM[0] / 10:
                raise InputError(f"{p}: median depth {med:.3g} mm with depth_scale={depth_scale} of {cam_path}: "
                                 "the depth looks like metres; set depth_scale so that value x depth_scale is mm")
            if med > DEPTH_RANGE_MM[1] * 10:
                raise InputError(f"{p}: median depth {med:.3g} mm with depth_scale={depth_scale} of {cam_path}: "
                                 "too far for a depth camera (depth_scale wrong? values x depth_scale must be mm)")
