"""Writing a synthetic BOP split so that an interrupted run can be resumed and gives the same dataset.

* Image ``index`` (0-based, over the whole run) is image ``im_id = index % images_per_scene`` of scene
  ``scene_id = first_scene + index // images_per_scene``.
* Each image's files (rgb, depth, masks, ...) are written atomically (temporary name + rename) by the worker
  that makes the image; the scene JSON files are rewritten atomically by the parent after each chunk of images,
  listing only images whose files are all on disk. An image counts as done when it is in all three JSON files
  and its files exist, so a killed run leaves nothing half-written and a rerun makes only the missing images.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import numpy as np

from partpose.data.bop import BopSceneWriter
from partpose.data.io import atomic_path, read_json, write_json_atomic
from partpose.errors import InputError

DEPTH_SCALE = 0.1  # mm per depth unit: 0.1 mm resolution up to 6.5 m (as BOP's PBR renders)


def _encode(path: Path, image: np.ndarray, jpeg_quality: int = 95) -> bytes:
    import cv2

    im = np.asarray(image)
    if im.ndim == 3 and im.shape[2] == 3:
        im = cv2.cvtColor(im, cv2.COLOR_RGB2BGR)
    ext = path.suffix.lower()
    # PNG: fast deflate without row filters (OpenCV's default adaptive filtering is 5x slower for masks); masks
    # and depth (one channel) with the run-length strategy: as fast, masks 2.7x smaller
    if ext in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
        if im.ndim == 2:
            params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    ok, enc = cv2.imencode(ext, im, params)
    if not ok:
        raise InputError(f"{path}: could not encode image")
    return enc


def write_image_fast(path, image: np.ndarray, jpeg_quality: int = 95, sink: dict | None = None) -> None:
    """Atomic image write; PNGs use fast compression (level 1, no filter), JPEGs ``jpeg_quality``. With ``sink``
    (a dict) the encoded bytes are stored there under ``path`` instead."""
    path = Path(path)
    enc = _encode(path, image, jpeg_quality)
    if sink is not None:
        sink[str(path)] = enc.tobytes()
        return
    with atomic_path(path) as tmp:
        enc.tofile(str(tmp))


def write_depth_fast(path, depth_mm: np.ndarray, depth_scale: float = DEPTH_SCALE, sink: dict | None = None) -> None:
    d = np.rint(np.asarray(depth_mm, dtype=np.float32) / np.float32(depth_scale))
    write_image_fast(path, np.clip(d, 0, 65535).astype(np.uint16), sink=sink)


def write_files(root, files: dict) -> None:
    """Write ``{path relative to root: bytes}`` (from a ``sink``) atomically, in order (rgb, the completion
    marker, comes last)."""
    root = Path(root)
    for rel, data in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)


class SplitLayout:
    """Paths of one synthetic split (``ROOT/<split>/<scene_id:06d>/...``)."""

    def __init__(self, root, split: str = "train_synth", images_per_scene: int = 1000, first_scene: int = 0,
                 rgb_ext: str = ".jpg"):
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        self.images_per_scene = int(images_per_scene)
        self.first_scene = int(first_scene)
        self.rgb_ext = rgb_ext
        if self.images_per_scene <= 0:
            raise InputError("images per scene must be positive")

    def ids(self, index: int) -> tuple[int, int]:
        return self.first_scene + index // self.images_per_scene, index % self.images_per_scene

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{int(scene_id):06d}"

    def image_files(self, scene_id: int, im_id: int, n_inst: int, extra_kinds=()) -> list[Path]:
        d = self.scene_dir(scene_id)
        name = f"{int(im_id):06d}"
        out = [d / "rgb" / (name + self.rgb_ext), d / "depth" / (name + ".png")]
        out += [d / k / (name + (self.rgb_ext if k.startswith("rgb") else ".png")) for k in extra_kinds]
        for g in range(n_inst):
            out.append(d / "mask" / f"{name}_{g:06d}.png")
            out.append(d / "mask_visib" / f"{name}_{g:06d}.png")
        return out

    def write_image(self, scene_id: int, im_id: int, rgb, depth, masks_amodal, masks_visib, extras=None,
                    jpeg_quality: int = 95, sink: dict | None = None) -> None:
        """Write one image's files atomically. ``extras``: ``{kind: array}`` e.g. ``rgb_right``, ``depth_noisy``
        (depth-like kinds are stored with DEPTH_SCALE). ``sink``: collect ``{path relative to the root: bytes}``
        instead of writing (see ``write_files``)."""
        rel = Path(self.split) / f"{int(scene_id):06d}"
        d = rel if sink is not None else self.scene_dir(scene_id)
        name = f"{int(im_id):06d}"
        for g, (ma, mv) in enumerate(zip(masks_amodal, masks_visib)):
            write_image_fast(d / "mask" / f"{name}_{g:06d}.png", ma.view(np.uint8) * np.uint8(255), sink=sink)
            write_image_fast(d / "mask_visib" / f"{name}_{g:06d}.png", mv.view(np.uint8) * np.uint8(255), sink=sink)
        for kind, arr in (extras or {}).items():
            if kind.startswith("depth"):
                write_depth_fast(d / kind / (name + ".png"), arr, sink=sink)
            else:
                write_image_fast(d / kind / (name + (self.rgb_ext if kind.startswith("rgb") else ".png")), arr,
                                 jpeg_quality, sink=sink)
        write_depth_fast(d / "depth" / (name + ".png"), depth, sink=sink)
        write_image_fast(d / "rgb" / (name + self.rgb_ext), rgb, jpeg_quality, sink=sink)  # last: marks completion


def clean_temporaries(scene_dir: Path) -> int:
    """Remove temporary files a killed run left behind (``.name.XXXX.tmp.ext``)."""
    n = 0
    if not scene_dir.is_dir():
        return 0
    for sub in [scene_dir, *[p for p in scene_dir.iterdir() if p.is_dir()]]:
        for p in sub.iterdir():
            if p.name.startswith(".") and ".tmp" in p.name:
                try:
                    p.unlink()
                    n += 1
                except FileNotFoundError:
                    pass
    return n


class SceneRecords:
    """The parent's view of the annotations: one ``BopSceneWriter`` per scene, flushed atomically."""

    def __init__(self, layout: SplitLayout, extra_kinds=()):
        self.layout = layout
        self.extra_kinds = tuple(extra_kinds)
        self.writers: dict[int, BopSceneWriter] = {}
        self.dirty: set[int] = set()

    def writer(self, scene_id: int) -> BopSceneWriter:
        if scene_id not in self.writers:
            self.writers[scene_id] = BopSceneWriter(self.layout.split_dir, scene_id)
        return self.writers[scene_id]

    def done(self, index: int) -> bool:
        sid, im = self.layout.ids(index)
        w = self.writer(sid)
        k = str(im)
        if k not in w.scene_gt or k not in w.scene_camera or k not in w.scene_gt_info:
            return False
        n = len(w.scene_gt[k])
        return all(p.exists() for p in self.layout.image_files(sid, im, n, self.extra_kinds))

    def forget(self, index: int) -> None:
        """Drop a (partial) entry so that the image is made again."""
        sid, im = self.layout.ids(index)
        w = self.writer(sid)
        for d in (w.scene_gt, w.scene_camera, w.scene_gt_info):
            d.pop(str(im), None)

    def add(self, rec: dict) -> None:
        from partpose.geometry.camera import Camera
        from partpose.geometry.pose import Pose

        sid, im = rec["scene_id"], rec["im_id"]
        w = self.writer(sid)
        cam = Camera(np.asarray(rec["cam_K"]), rec["width"], rec["height"])
        inst = [(o, Pose(np.asarray(R).reshape(3, 3), t)) for o, R, t in rec["instances"]]
        w.add_image(im, cam, inst, rec["gt_info"], depth_scale=DEPTH_SCALE)
        w.scene_camera[str(im)].update(rec.get("camera_extra", {}))
        self.dirty.add(sid)

    def flush(self) -> None:
        for sid in sorted(self.dirty):
            self.writers[sid].flush()
        self.dirty.clear()


def check_or_write_config(root: Path, config: dict) -> None:
    """``ROOT/synth_config.json`` records what made the dataset; resuming with other settings is an error."""
    path = Path(root) / "synth_config.json"
    norm = json.loads(json.dumps(config))
    if path.exists():
        old = read_json(path)
        diff = sorted(k for k in set(old) | set(norm) if old.get(k) != norm.get(k))
        if diff:
            raise InputError(f"{root} holds a dataset made with other settings ({', '.join(diff)} differ); "
                             "use a new --out folder or the same settings to resume")
        return
    write_json_atomic(path, norm)


def write_dataset_files(root: Path, camera, models_dir) -> None:
    """BOP root files: ``camera.json`` and a ``models`` link to the CAD folder (so BopDataset can read it)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    cam = {"cx": camera.cx, "cy": camera.cy, "fx": camera.fx, "fy": camera.fy, "width": camera.width,
           "height": camera.height, "depth_scale": DEPTH_SCALE}
    p = root / "camera.json"
    if not p.exists():
        write_json_atomic(p, cam)
    link = root / "models"
    if not link.exists() and not link.is_symlink():
        with contextlib.suppress(OSError):
            os.symlink(Path(models_dir).resolve(), link, target_is_directory=True)
    with atomic_path(root / ".gitignore") as tmp:  # datasets are never meant to be committed
        tmp.write_text("*\n")
