"""Training samples from BOP-format synthetic data (``partpose synth``): crops of the rescaled image with online
augmentation, and the network's targets (class map + unit vectors to the keypoints) at the output stride.

Geometric augmentation is one affine map (scale, in-plane rotation, shift) applied to the image; the targets are
computed by warping the instance map with the same map straight to the output resolution and by moving the
projected keypoints through it, so they stay exact. Photometric: colour jitter, blur, noise, random-erasing
occluders (their pixels become background) and background swap (procedural textures behind the objects).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    scale_range: tuple[float, float] = (0.7, 1.5)  # times the model's input_scale
    rotation_deg: float = 25.0
    object_centred: float = 0.85  # probability that the crop is centred (with jitter) on an object
    color_jitter: float = 0.35
    blur_p: float = 0.3
    noise_p: float = 0.4
    erase_p: float = 0.5
    background_p: float = 0.3
    enabled: bool = True


def list_images(root, split: str = "train_synth") -> list[tuple[int, int]]:
    from partpose.data.bop import BopDataset

    ds = BopDataset(root, split)
    return [(sid, im) for sid in ds.scene_ids() if (ds.scene_dir(sid) / "scene_gt.json").exists()
            for im in ds.image_ids(sid)]


def _procedural_background(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    import cv2

    kind = rng.integers(3)
    if kind == 0:  # smooth colour field
        small = rng.integers(0, 256, (rng.integers(2, 8), rng.integers(2, 8), 3), dtype=np.uint8)
        bg = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    elif kind == 1:  # noise texture
        small = rng.integers(0, 256, (max(h // int(rng.integers(2, 16)), 1), max(w // int(rng.integers(2, 16)), 1), 3),
                             dtype=np.uint8)
        bg = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    else:  # flat colour with random rectangles / lines (clutter)
        bg = np.empty((h, w, 3), np.uint8)
        bg[:] = rng.integers(0, 256, 3)
        for _ in range(int(rng.integers(3, 15))):
            c = tuple(int(x) for x in rng.integers(0, 256, 3))
            p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            p2 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            if rng.random() < 0.5:
                cv2.rectangle(bg, p1, p2, c, -1)
            else:
                cv2.line(bg, p1, p2, c, int(rng.integers(1, 8)))
    return bg


def photometric(img: np.ndarray, fg: np.ndarray, inside: np.ndarray, a: AugmentConfig, rng: np.random.Generator):
    """Online photometric augmentation of a crop (shared by the keypoint and dense training sets).

    ``img`` (h, w, 3) uint8 crop; ``fg`` (h, w) bool object pixels (kept when the background is swapped);
    ``inside`` (h, w) bool pixels that came from the source image (the rest is filled). -> (augmented uint8 image,
    list of random-erasing rectangles ``(x0, y0, w, h)`` in crop pixels: occluders the caller must remove from the
    visible targets)."""
    import cv2

    ch, cw = img.shape[:2]
    if rng.random() < a.background_p:
        bg = _procedural_background(ch, cw, rng)
        fgm = cv2.dilate(fg.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        img = np.where(fgm[..., None], img, bg)
    elif not inside.all():  # fill the border outside the source image
        img = img.copy()
        img[~inside] = rng.integers(0, 256, 3, dtype=np.uint8)
    img = img.astype(np.float32)
    j = a.color_jitter
    img = img * rng.uniform(1 - j, 1 + j) + rng.uniform(-40 * j, 40 * j)  # contrast / brightness
    img = img * rng.uniform(1 - j / 2, 1 + j / 2, 3)  # colour balance
    gray = img.mean(axis=2, keepdims=True)
    img = gray + (img - gray) * rng.uniform(1 - j, 1 + j)  # saturation
    if rng.random() < a.blur_p:
        kk = int(rng.choice([3, 5]))
        img = cv2.GaussianBlur(img, (kk, kk), 0)
    if rng.random() < a.noise_p:
        img = img + rng.normal(0, rng.uniform(2, 10), img.shape).astype(np.float32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    erased = []
    if rng.random() < a.erase_p:
        for _ in range(int(rng.integers(1, 4))):
            ew = int(rng.uniform(0.08, 0.3) * cw)
            eh = int(rng.uniform(0.08, 0.3) * ch)
            x0 = int(rng.integers(0, cw - ew))
            y0 = int(rng.integers(0, ch - eh))
            if rng.random() < 0.5:
                img[y0:y0 + eh, x0:x0 + ew] = rng.integers(0, 256, 3, dtype=np.uint8)
            else:
                img[y0:y0 + eh, x0:x0 + ew] = rng.integers(0, 256, (eh, ew, 3), dtype=np.uint8)
            erased.append((x0, y0, ew, eh))
    return img, erased


class KeypointTrainSet:
    """Map-style dataset. ``__getitem__(i)`` -> dict of numpy arrays: ``image`` (3, h, w) uint8, ``labels`` (h/s, w/s)
    int64 (0 background, c = 1 + index of the object in ``obj_ids``), ``vectors`` (K, 2, h/s, w/s) float32."""

    def __init__(self, root, obj_ids: list[int], keypoints: dict[int, np.ndarray], input_scale: float,
                 crop_size: tuple[int, int], out_stride: int = 4, split: str = "train_synth",
                 augment: AugmentConfig | None = None, seed: int = 0, items: list[tuple[int, int]] | None = None):
        from partpose.data.bop import BopDataset

        self.root = Path(root)
        self.ds = BopDataset(self.root, split)
        self.items = items if items is not None else list_images(self.root, split)
        if not self.items:
            from partpose.errors import InputError

            raise InputError(f"{self.root}/{split}: no annotated images")
        self.obj_ids = [int(o) for o in obj_ids]
        self.cls_of = {o: i + 1 for i, o in enumerate(self.obj_ids)}
        self.keypoints = {int(k): np.asarray(v, dtype=np.float64) for k, v in keypoints.items()}
        self.input_scale = float(input_scale)
        self.crop_w, self.crop_h = int(crop_size[0]), int(crop_size[1])
        self.stride = int(out_stride)
        self.aug = augment or AugmentConfig()
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _load_cached(self, sid: int, im: int):
        """``_load`` of the last image asked for again without decoding it (several crops per decoded image,
        ``crops_per_image``)."""
        key = (sid, im)
        if getattr(self, "_cache_key", None) != key:
            self._cache_key, self._cache = key, self._load(sid, im)
        return self._cache

    def _pick_visible(self, sid: int, im: int, gts, inst, min_visible_px: int, rng: np.random.Generator) -> int:
        """Index of a random GT instance with at least ``min_visible_px`` pixels in the instance map ``inst``."""
        counts = np.bincount(inst.ravel(), minlength=len(gts) + 1)[1:]
        ok = [k for k in range(len(gts)) if counts[k] >= min_visible_px]
        if not ok:
            raise ValueError(f"image {sid}/{im}: no instance with {min_visible_px} visible pixels")
        return int(ok[int(rng.integers(len(ok)))])

    def _load(self, sid: int, im: int):
        import cv2

        rgb = self.ds.rgb(sid, im)
        cam = self.ds.camera(sid, im)
        gts = self.ds.gt(sid, im)
        inst = np.zeros(rgb.shape[:2], np.int16)  # 1 + gt index, 0 = none
        kept = []
        for g in gts:
            if g.obj_id not in self.cls_of:
                continue
            p = self.ds.mask_path(sid, im, g.gt_index, visib=True)
            if not p.exists():
                continue
            m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if m is None:
                continue
            inst[m > 127] = len(kept) + 1
            kept.append(g)
        return rgb, cam, kept, inst

    def _refresh_if_unknown(self, sid: int, im: int) -> None:
        """Data still being written by ``partpose synth``: re-read the scene files when an image is new."""
        from partpose.data.bop import BopDataset

        try:
            known = im in self.ds._scene_json(int(sid), "scene_gt.json")
        except Exception:  # noqa: BLE001 - half-written json: retry with a fresh reader
            known = False
        if not known:
            self.ds = BopDataset(self.root, self.ds.split)

    def __getitem__(self, i) -> dict:
        """``i``: an index into ``items`` or a key ``(epoch, scene_id, im_id)`` (from a sampler that rescans)."""
        sub = 0
        if isinstance(i, (tuple, list)):
            epoch, sid, im = (int(x) for x in i[:3])
            sub = int(i[3]) if len(i) > 3 else 0
            self._refresh_if_unknown(sid, im)
        else:
            epoch = self.epoch
            sid, im = self.items[int(i) % len(self.items)]
        for attempt in range(5):
            try:
                return self._sample(sid, im, np.random.default_rng((self.seed, epoch, sid, im, sub, attempt)))
            except Exception:  # noqa: BLE001 - a file caught mid-write: use another image
                if attempt == 4:
                    raise
                sid, im = self.items[int(np.random.default_rng((epoch, sid, im)).integers(len(self.items)))]
        raise RuntimeError("unreachable")

    def _sample(self, sid: int, im: int, rng: np.random.Generator) -> dict:
        import cv2

        from partpose.geometry.camera import project_points

        rgb, cam, gts, inst = self._load_cached(sid, im)
        a = self.aug
        H, W = rgb.shape[:2]
        # --- geometric: one affine map full-res pixel -> crop pixel (pixel-centre convention) -----------------
        s = self.input_scale
        if a.enabled:
            lo, hi = a.scale_range
            s *= math.exp(rng.uniform(math.log(lo), math.log(hi)))
        ang = rng.uniform(-a.rotation_deg, a.rotation_deg) if a.enabled else 0.0
        # crop centre in full-res pixels
        if gts and (not a.enabled or rng.random() < a.object_centred):
            k = int(rng.integers(len(gts)))
            ys, xs = np.nonzero(inst == k + 1)
            if len(xs):
                c = np.array([xs.mean(), ys.mean()])
            else:
                c = np.array([W / 2, H / 2])
            if a.enabled:
                c = c + rng.uniform(-0.35, 0.35, 2) * np.array([self.crop_w, self.crop_h]) / s
        else:
            c = np.array([rng.uniform(0, W), rng.uniform(0, H)])
        R = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), float(ang), float(s))  # about c, scaled
        R[:, 2] += np.array([self.crop_w / 2 - 0.5, self.crop_h / 2 - 0.5]) - c  # c -> crop centre
        img = cv2.warpAffine(rgb, R, (self.crop_w, self.crop_h), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        st = self.stride
        Ro = R.copy()
        Ro[:, :] /= st
        Ro[:, 2] += (0.5 / st - 0.5)
        ow, oh = self.crop_w // st, self.crop_h // st
        inst_o = cv2.warpAffine(inst, Ro, (ow, oh), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
        valid = cv2.warpAffine(np.ones((H, W), np.uint8), Ro, (ow, oh), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # --- photometric ---------------------------------------------------------------------------------
        if a.enabled:
            inst_full = cv2.warpAffine(inst, R, (self.crop_w, self.crop_h), flags=cv2.INTER_NEAREST,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            inside = cv2.warpAffine(np.ones((H, W), np.uint8), R, (self.crop_w, self.crop_h), flags=cv2.INTER_NEAREST)
            img, erased = photometric(img, inst_full > 0, inside > 0, a, rng)
            for x0, y0, ew, eh in erased:  # random-erasing occluders: their pixels are background in the targets
                ox0, oy0 = int(math.ceil((x0 + 0.5) / st - 0.5)), int(math.ceil((y0 + 0.5) / st - 0.5))
                ox1, oy1 = int(math.floor((x0 + ew - 0.5) / st - 0.5)) + 1, int(
                    math.floor((y0 + eh - 0.5) / st - 0.5)) + 1
                inst_o[max(oy0, 0):max(oy1, 0), max(ox0, 0):max(ox1, 0)] = 0
        # --- targets --------------------------------------------------------------------------------------
        kpk = next(iter(self.keypoints.values())).shape[0]
        labels = np.zeros((oh, ow), np.int64)
        vectors = np.zeros((kpk, 2, oh, ow), np.float32)
        gy, gx = np.mgrid[0:oh, 0:ow].astype(np.float32)
        for k, g in enumerate(gts):
            m = inst_o == k + 1
            if not m.any():
                continue
            labels[m] = self.cls_of[g.obj_id]
            uv = project_points(self.keypoints[g.obj_id], g.cam_from_obj, cam)  # (K, 2) full-res
            uvo = uv @ Ro[:, :2].T + Ro[:, 2]  # output-map coordinates
            dx = uvo[:, 0, None] - gx[m][None]
            dy = uvo[:, 1, None] - gy[m][None]
            n = np.sqrt(dx * dx + dy * dy) + 1e-6
            vectors[:, 0][:, m] = dx / n
            vectors[:, 1][:, m] = dy / n
        labels[valid == 0] = 0
        return {"image": np.ascontiguousarray(img.transpose(2, 0, 1)), "labels": labels, "vectors": vectors}


def collate(batch: list[dict]):
    import torch

    return {k: torch.from_numpy(np.stack([b[k] for b in batch])) for k in batch[0]}
