"""Training samples for the keypoint detector (``models/detector.py``) from BOP synthetic data.

Same geometric map as the keypoint network's crops (one affine camera pixel -> network pixel, pixel-centre
convention, INTER_LINEAR), the same one the detector uses at inference (a pure scaling by ``input_scale``), so
that training and inference resample alike. Visible boxes come from the warped visible-instance map (exact after
the affine and after random-erasing occluders); keypoints are the model's 3D keypoints projected with the GT pose
and moved through the affine. Mosaic (4 images in the quadrants of one crop, YOLOv4) with probability
``mosaic_p``.
"""

from __future__ import annotations

import math

import numpy as np

from partpose.models.detector import DetectorConfig
from partpose.models.detector_head import draw_targets
from partpose.train.data import AugmentConfig, KeypointTrainSet, photometric

MIN_VISIBLE_PX = 24  # network-input pixels of an instance left in a crop below which it is no target


class DetectTrainSet(KeypointTrainSet):
    """``__getitem__`` -> ``image`` (3, h, w) uint8 and the ``draw_targets`` arrays."""

    def __init__(self, root, obj_ids, keypoints, cfg: DetectorConfig, split="train_synth",
                 augment: AugmentConfig | None = None, seed: int = 0, items=None, mosaic_p: float = 0.3):
        super().__init__(root, obj_ids, keypoints, cfg.input_scale, cfg.crop_size, cfg.out_stride, split=split,
                         augment=augment, seed=seed, items=items)
        self.cfg = cfg
        self.mosaic_p = mosaic_p

    def _view(self, sid: int, im: int, rng: np.random.Generator, out_wh: tuple[int, int], scale_mul: float):
        """One affine view of an image into an ``out_wh`` canvas -> (image, inst map, per-instance 2D keypoints,
        class per instance). Instances are numbered 1..N in the returned map."""
        import cv2

        from partpose.geometry.camera import project_points

        rgb, cam, gts, inst = self._load(sid, im)
        a = self.aug
        H, W = rgb.shape[:2]
        cw, ch = out_wh
        s = self.input_scale * scale_mul
        if a.enabled:
            lo, hi = a.scale_range
            s *= math.exp(rng.uniform(math.log(lo), math.log(hi)))
        ang = rng.uniform(-a.rotation_deg, a.rotation_deg) if a.enabled else 0.0
        ys, xs = np.nonzero(inst > 0) if a.enabled and rng.random() < a.object_centred else ((), ())
        if len(xs):  # crop centred near a random object pixel (parts cluster; empty crops teach little)
            j = int(rng.integers(len(xs)))
            c = np.array([xs[j], ys[j]], float) + rng.uniform(-0.3, 0.3, 2) * np.array([cw, ch]) / s
        elif a.enabled:  # anywhere such that the crop mostly overlaps the image
            c = np.array([rng.uniform(0.25, 0.75) * W, rng.uniform(0.25, 0.75) * H])
        else:
            c = np.array([W / 2, H / 2])
        R = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), float(ang), float(s))
        R[:, 2] += np.array([cw / 2 - 0.5, ch / 2 - 0.5]) - c
        img = cv2.warpAffine(rgb, R, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        inst_c = cv2.warpAffine(inst, R, (cw, ch), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        inside = cv2.warpAffine(np.ones((H, W), np.uint8), R, (cw, ch), flags=cv2.INTER_NEAREST)
        kps, cls = [], []
        for g in gts:
            uv = project_points(self.keypoints[g.obj_id], g.cam_from_obj, cam)
            kps.append(uv @ R[:, :2].T + R[:, 2])
            cls.append(self.cls_of[g.obj_id] - 1)
        return img, inst_c, inside > 0, kps, cls

    def _sample(self, sid: int, im: int, rng: np.random.Generator) -> dict:
        cw, ch = self.cfg.crop_size
        a = self.aug
        if a.enabled and rng.random() < self.mosaic_p and len(self.items) >= 4:
            # mosaic: four images at half scale in the quadrants around a random centre
            mx, my = int(rng.uniform(0.3, 0.7) * cw), int(rng.uniform(0.3, 0.7) * ch)
            img = np.zeros((ch, cw, 3), np.uint8)
            inst = np.zeros((ch, cw), np.int16)
            inside = np.zeros((ch, cw), bool)
            kps, cls = [], []
            quads = [(0, 0, mx, my), (mx, 0, cw, my), (0, my, mx, ch), (mx, my, cw, ch)]
            keys = [(sid, im)] + [self.items[int(j)] for j in rng.integers(len(self.items), size=3)]
            for (x0, y0, x1, y1), (s2, i2) in zip(quads, keys, strict=True):
                if x1 - x0 < 8 or y1 - y0 < 8:
                    continue
                v_img, v_inst, v_in, v_kps, v_cls = self._view(s2, i2, rng, (x1 - x0, y1 - y0), 0.5)
                img[y0:y1, x0:x1] = v_img
                inside[y0:y1, x0:x1] = v_in
                off = len(kps)
                inst[y0:y1, x0:x1] = np.where(v_inst > 0, v_inst + off, 0)
                kps += [k + [x0, y0] for k in v_kps]
                cls += v_cls
        else:
            img, inst, inside, kps, cls = self._view(sid, im, rng, (cw, ch), 1.0)
        if a.enabled:
            img, erased = photometric(img, inst > 0, inside, a, rng)
            for x0, y0, ew, eh in erased:  # occluders: their pixels are no longer visible
                inst[y0:y0 + eh, x0:x0 + ew] = 0
        boxes, keep_cls, keep_kps = [], [], []
        for k in range(len(kps)):
            ys, xs = np.nonzero(inst == k + 1)
            if len(xs) < MIN_VISIBLE_PX:
                continue
            boxes.append([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])  # edges; centres at ints
            keep_cls.append(cls[k])
            keep_kps.append(kps[k])
        st = self.cfg.out_stride
        t = draw_targets(self.cfg, len(self.obj_ids), (ch // st, cw // st),
                         np.asarray(boxes, np.float64).reshape(-1, 4), np.asarray(keep_cls, np.int64),
                         np.asarray(keep_kps, np.float64).reshape(len(keep_kps), -1, 2))
        return {"image": np.ascontiguousarray(img.transpose(2, 0, 1)), **t}
