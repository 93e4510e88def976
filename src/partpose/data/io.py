"""File I/O at the edges: atomic writes (no half-written file is ever visible), images, JSON."""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from partpose.errors import FormatError, InputError


@contextmanager
def atomic_path(path):
    """Yield a temporary path in the same folder; it is renamed onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path, obj, indent: int | None = 1) -> None:
    write_text_atomic(path, json.dumps(obj, indent=indent, default=_json_default))


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_json(path):
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(path, f"invalid JSON: {e.msg}", line=e.lineno) from None


def read_image(path, flags: str = "color") -> np.ndarray:
    """Read an image. ``flags``: ``"color"`` -> (H, W, 3) uint8 RGB; ``"unchanged"`` -> as stored (16-bit kept);
    ``"gray"`` -> (H, W) uint8. Raises InputError naming the file when it is missing or not an image."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: image not found")
    data = np.fromfile(str(path), dtype=np.uint8)
    return decode_image(data, flags=flags, name=str(path))


def decode_image(data: bytes | np.ndarray, flags: str = "color", name: str = "image") -> np.ndarray:
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray)) else np.asarray(data, np.uint8)
    if buf.size == 0:
        raise InputError(f"{name}: empty image file")
    cv_flags = {"color": cv2.IMREAD_COLOR, "unchanged": cv2.IMREAD_UNCHANGED, "gray": cv2.IMREAD_GRAYSCALE}[flags]
    im = cv2.imdecode(buf, cv_flags)
    if im is None:
        raise InputError(f"{name}: not a readable image (corrupt or unsupported format)")
    if flags == "color":
        im = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
    return im


def write_image_atomic(path, image: np.ndarray) -> None:
    """Write PNG/JPEG atomically. (H, W, 3) arrays are RGB; 16-bit single-channel kept as 16-bit PNG."""
    import cv2

    path = Path(path)
    im = np.asarray(image)
    if im.ndim == 3 and im.shape[2] == 3:
        im = cv2.cvtColor(im, cv2.COLOR_RGB2BGR)
    ext = path.suffix.lower() or ".png"
    ok, enc = cv2.imencode(ext, im)
    if not ok:
        raise InputError(f"{path}: could not encode image")
    with atomic_path(path) as tmp:
        enc.tofile(str(tmp))


def read_depth(path, depth_scale: float = 1.0) -> np.ndarray:
    """BOP depth PNG (uint16) -> float32 depth in mm (value * depth_scale); 0 means no measurement."""
    d = read_image(path, flags="unchanged")
    if d.ndim != 2:
        raise InputError(f"{path}: depth image must have one channel, got shape {d.shape}")
    return d.astype(np.float32) * np.float32(depth_scale)


def write_depth_atomic(path, depth_mm: np.ndarray, depth_scale: float = 1.0) -> None:
    """float depth (mm) -> uint16 PNG storing depth / depth_scale (BOP convention)."""
    d = np.round(np.asarray(depth_mm, dtype=np.float64) / depth_scale)
    if d.size and d.max() > 65535:
        raise InputError(f"{path}: depth {d.max() * depth_scale:.0f} mm does not fit uint16 with depth_scale={depth_scale}")
    write_image_atomic(path, np.clip(d, 0, 65535).astype(np.uint16))
