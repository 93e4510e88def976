"""BOP dataset format (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md).

Layout: ``ROOT/{models,models_eval}/``, ``ROOT/<split>/<scene_id:06d>/{rgb,depth,mask,mask_visib}/`` with
``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json``; ``ROOT/test_targets_bop19.json``.
Poses ``cam_R_m2c`` / ``cam_t_m2c`` (mm) are read as ``cam_from_obj`` Poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.data.io import read_depth, read_image, read_json, write_json_atomic
from partpose.errors import FormatError, InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class GtInstance:
    """One annotated object instance in one image (``cam_from_obj`` in mm)."""

    obj_id: int
    cam_from_obj: Pose
    gt_index: int = 0
    info: dict | None = None  # the matching scene_gt_info entry (bbox_obj, bbox_visib, px_count_*, visib_fract)


@dataclass(frozen=True)
class Target:
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def pose_from_bop(entry: dict, path=None, where: str = "") -> Pose:
    try:
        R = np.asarray(entry["cam_R_m2c"], dtype=np.float64)
        t = np.asarray(entry["cam_t_m2c"], dtype=np.float64)
    except KeyError as e:
        raise FormatError(path, f"{where}missing {e.args[0]!r}") from None
    except (TypeError, ValueError):
        raise FormatError(path, f"{where}pose values are not numbers") from None
    try:
        return Pose(R, t)
    except InputError as e:
        raise FormatError(path, f"{where}{e}") from None


def pose_to_bop(p: Pose) -> dict:
    return {"cam_R_m2c": [float(x) for x in p.R.reshape(-1)], "cam_t_m2c": [float(x) for x in p.t]}


class BopDataset:
    """Read access to one split of a BOP dataset. ``root`` is the dataset folder (with ``models/``)."""

    def __init__(self, root, split: str = "test"):
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise InputError(f"{self.root}: dataset folder not found")
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise InputError(f"{self.root}: has no '{split}' split folder")
        self._json_cache: dict[tuple[int, str], dict] = {}

    # ---- layout ---------------------------------------------------------------------------
    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    @property
    def models_eval_dir(self) -> Path:
        d = self.root / "models_eval"
        return d if d.is_dir() else self.models_dir

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{int(scene_id):06d}"

    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def image_path(self, scene_id: int, im_id: int, kind: str = "rgb") -> Path:
        d = self.scene_dir(scene_id) / kind
        for ext in (".png", ".jpg", ".tif"):
            p = d / f"{int(im_id):06d}{ext}"
            if p.exists():
                return p
        return d / f"{int(im_id):06d}.png"

    def mask_path(self, scene_id: int, im_id: int, gt_index: int, visib: bool = True) -> Path:
        kind = "mask_visib" if visib else "mask"
        return self.scene_dir(scene_id) / kind / f"{int(im_id):06d}_{int(gt_index):06d}.png"

    # ---- annotations ----------------------------------------------------------------------
    def _scene_json(self, scene_id: int, name: str) -> dict:
        key = (int(scene_id), name)
        if key not in self._json_cache:
            self._json_cache[key] = self._load_scene_json(*key)
        return self._json_cache[key]

    def _load_scene_json(self, scene_id: int, name: str) -> dict:
        path = self.scene_dir(scene_id) / name
        raw = read_json(path)
        if not isinstance(raw, dict):
            raise FormatError(path, "expected a JSON object keyed by image id")
        try:
            return {int(k): v for k, v in raw.items()}
        except ValueError:
            raise FormatError(path, "image ids (keys) must be integers") from None

    def gt_info(self, scene_id: int, im_id: int) -> list[dict]:
        """``scene_gt_info.json`` entries of one image (bop_toolkit ``calc_gt_info``), in ``gt`` order."""
        path = self.scene_dir(scene_id) / "scene_gt_info.json"
        infos = self._scene_json(int(scene_id), "scene_gt_info.json").get(int(im_id))
        if infos is None:
            raise FormatError(path, f"no entry for image {im_id}")
        return infos

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self._scene_json(int(scene_id), "scene_camera.json"))

    def camera(self, scene_id: int, im_id: int) -> Camera:
        path = self.scene_dir(scene_id) / "scene_camera.json"
        cams = self._scene_json(int(scene_id), "scene_camera.json")
        if int(im_id) not in cams:
            raise InputError(f"{path}: no camera for image {im_id}")
        e = cams[int(im_id)]
        w, h = self._image_size(scene_id, im_id)
        try:
            return Camera(np.asarray(e["cam_K"], dtype=np.float64), w, h)
        except KeyError:
            raise FormatError(path, f"image {im_id}: missing 'cam_K'") from None
        except InputError as ex:
            raise FormatError(path, f"image {im_id}: {ex}") from None

    def depth_scale(self, scene_id: int, im_id: int) -> float:
        return float(self._scene_json(int(scene_id), "scene_camera.json")[int(im_id)].get("depth_scale", 1.0))

    def _image_size(self, scene_id: int, im_id: int) -> tuple[int, int]:
        cam_path = self.root / "camera.json"
        if cam_path.exists():
            c = read_json(cam_path)
            if "width" in c and "height" in c:
                return int(c["width"]), int(c["height"])
        rgb = self.image_path(scene_id, im_id, "rgb")
        if rgb.exists():
            im = read_image(rgb, "unchanged")
            return im.shape[1], im.shape[0]
        raise InputError(f"{self.root}: image size unknown (no camera.json and no rgb image for {scene_id}/{im_id})")

    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        path = self.scene_dir(scene_id) / "scene_gt.json"
        scene_gt = self._scene_json(int(scene_id), "scene_gt.json")
        info_path = self.scene_dir(scene_id) / "scene_gt_info.json"
        infos = self._scene_json(int(scene_id), "scene_gt_info.json").get(int(im_id)) if info_path.exists() else None
        out = []
        for i, e in enumerate(scene_gt.get(int(im_id), [])):
            where = f"image {im_id}, instance {i}: "
            if "obj_id" not in e:
                raise FormatError(path, f"{where}missing 'obj_id'")
            info = infos[i] if infos is not None and i < len(infos) else None
            out.append(GtInstance(int(e["obj_id"]), pose_from_bop(e, path, where), i, info))
        return out

    def targets(self, name: str = "test_targets_bop19.json") -> list[Target]:
        """Evaluation targets; without a targets file every annotated (image, object) is a target."""
        path = self.root / name
        if path.exists():
            raw = read_json(path)
            if not isinstance(raw, list):
                raise FormatError(path, "expected a list of targets")
            out = []
            for i, t in enumerate(raw):
                try:
                    out.append(Target(int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]), int(t["inst_count"])))
                except (KeyError, TypeError, ValueError) as e:
                    raise FormatError(path, f"target {i} is malformed ({e})") from None
            return out
        out = []
        for sid in self.scene_ids():
            for im in self.image_ids(sid):
                counts: dict[int, int] = {}
                for g in self.gt(sid, im):
                    counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
                out += [Target(sid, im, o, c) for o, c in sorted(counts.items())]
        return out

    def rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        return read_image(self.image_path(scene_id, im_id, "rgb"), "color")

    def has_depth(self, scene_id: int, im_id: int) -> bool:
        return self.image_path(scene_id, im_id, "depth").exists()

    def depth(self, scene_id: int, im_id: int) -> np.ndarray | None:
        """Depth in mm (float32) or None when the image has no depth file."""
        p = self.image_path(scene_id, im_id, "depth")
        if not p.exists():
            return None
        return read_depth(p, self.depth_scale(scene_id, im_id))


class BopSceneWriter:
    """Accumulate one scene's annotations and write the three JSON files atomically (``flush``)."""

    def __init__(self, split_dir, scene_id: int):
        self.dir = Path(split_dir) / f"{int(scene_id):06d}"
        self.scene_gt: dict[str, list] = {}
        self.scene_camera: dict[str, dict] = {}
        self.scene_gt_info: dict[str, list] = {}
        for name, attr in (("scene_gt.json", "scene_gt"), ("scene_camera.json", "scene_camera"),
                           ("scene_gt_info.json", "scene_gt_info")):
            p = self.dir / name
            if p.exists():  # resume
                setattr(self, attr, read_json(p))

    def add_image(self, im_id: int, camera: Camera, instances: list[tuple[int, Pose]], gt_info: list[dict] | None = None,
                  depth_scale: float = 1.0) -> None:
        key = str(int(im_id))
        self.scene_camera[key] = {"cam_K": [float(x) for x in camera.K.reshape(-1)], "depth_scale": float(depth_scale)}
        self.scene_gt[key] = [{**pose_to_bop(p), "obj_id": int(o)} for o, p in instances]
        if gt_info is not None:
            self.scene_gt_info[key] = gt_info

    def flush(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        srt = lambda d: {k: d[k] for k in sorted(d, key=int)}  # noqa: E731
        write_json_atomic(self.dir / "scene_gt.json", srt(self.scene_gt))
        write_json_atomic(self.dir / "scene_camera.json", srt(self.scene_camera))
        if self.scene_gt_info:
            write_json_atomic(self.dir / "scene_gt_info.json", srt(self.scene_gt_info))
