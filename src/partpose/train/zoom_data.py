"""Zoom-in training samples for the keypoint network (issue 14; preset ``lite0_zoom``); their training task is
``train.tasks.ZoomKeypointTask``.

Per sample: one GT instance with enough visible pixels; its visible box (what a detector returns) -> the square
crop inference cuts (``keypoint_zoom.zoom_box``: side = ``zoom_pad_scale`` x the longer side), jittered as a
detector's box error would be (centre shift, side scale) plus a small in-plane rotation; one similarity
``crop_from_full`` (``keypoint_zoom.zoom_affine``) warps the FULL-resolution image (INTER_LINEAR, as inference), the
instance map (nearest, straight to the output grid) and the projected keypoints, so the targets stay exact.

Targets: only the chosen instance is foreground (its class; its unit vectors to its keypoints); every other pixel,
other objects included, is background -- the crop's object is the one at its centre, as in CDPN / GDR-Net, and a
second instance of the same part inside the crop gets no vectors that would pull the vote. Photometric
augmentation, random-erasing occluders and background swap are the whole-image set's (``data.photometric``).
"""

from __future__ import annotations

import math

import numpy as np

from partpose.train.data import AugmentConfig, KeypointTrainSet, photometric


def erase_cells(labels: np.ndarray, erased, stride: int) -> None:
    """Set to background (in place) the output cells whose centres lie inside the random-erasing rectangles
    ``(x0, y0, w, h)`` (crop px)."""
    for x0, y0, ew, eh in erased:
        ox0, oy0 = int(math.ceil((x0 + 0.5) / stride - 0.5)), int(math.ceil((y0 + 0.5) / stride - 0.5))
        ox1 = int(math.floor((x0 + ew - 0.5) / stride - 0.5)) + 1
        oy1 = int(math.floor((y0 + eh - 0.5) / stride - 0.5)) + 1
        labels[max(oy0, 0):max(oy1, 0), max(ox0, 0):max(ox1, 0)] = 0


class ZoomKeypointTrainSet(KeypointTrainSet):
    """``__getitem__`` -> dict of numpy arrays: ``image`` (3, H, W) uint8 crop (``config.crop_size`` = (W, H)),
    ``labels`` (H/s, W/s) int64 (0 background, 1 + object index for the crop's instance), ``vectors`` (K, 2, H/s,
    W/s) float32 unit vectors in crop axes, ``crop_from_full`` (2, 3) float64 the crop's similarity, ``obj_idx``
    int64, ``box`` (3,) the unjittered crop (cx, cy, side) px."""

    def __init__(self, root, obj_ids, keypoints, config, split: str = "train_synth",
                 augment: AugmentConfig | None = None, seed: int = 0, items=None, min_visible_px: int = 20):
        super().__init__(root, obj_ids, keypoints, 1.0, config.crop_size, config.out_stride, split=split,
                         augment=augment, seed=seed, items=items)
        self.cfg = config
        self.min_visible_px = int(min_visible_px)

    def crop_for(self, inst_mask: np.ndarray, rng: np.random.Generator | None):
        """Visible mask (H, W) bool of the instance -> (``box`` unjittered (cx, cy, side), jittered box, angle deg).
        ``rng`` None: no jitter."""
        from partpose.estimators.coarse.keypoint_zoom import zoom_box

        c = self.cfg
        ys, xs = np.nonzero(inst_mask)
        x0, x1, y0, y1 = xs.min() - 0.5, xs.max() + 0.5, ys.min() - 0.5, ys.max() + 0.5  # pixel edges
        box = zoom_box((x0, y0, x1, y1), c.zoom_pad_scale, c.zoom_min_side_px)
        if rng is None:
            return box, box, 0.0
        wh = np.array([x1 - x0, y1 - y0])
        cxy = np.array(box[:2]) + rng.uniform(-c.zoom_shift, c.zoom_shift, 2) * wh
        side = max(box[2] * rng.uniform(1 - c.zoom_scale, 1 + c.zoom_scale), c.zoom_min_side_px)
        return box, (float(cxy[0]), float(cxy[1]), float(side)), float(rng.uniform(-c.zoom_rot_deg, c.zoom_rot_deg))

    def _sample(self, sid: int, im: int, rng: np.random.Generator) -> dict:
        import cv2

        from partpose.estimators.coarse.keypoint_zoom import grid_from_full, zoom_affine
        from partpose.geometry.camera import project_points

        rgb, cam, gts, inst = self._load_cached(sid, im)
        k = self._pick_visible(sid, im, gts, inst, self.min_visible_px, rng)
        g = gts[k]
        a = self.aug
        box, jbox, angle = self.crop_for(inst == k + 1, rng if a.enabled else None)
        W, H = self.crop_w, self.crop_h
        A = zoom_affine(jbox, (W, H), angle)
        img = cv2.warpAffine(rgb, A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        st = self.stride
        G = grid_from_full(A, st)
        ow, oh = W // st, H // st
        inst_o = cv2.warpAffine(inst, G, (ow, oh), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
        labels = np.where(inst_o == k + 1, self.cls_of[g.obj_id], 0).astype(np.int64)
        if a.enabled:
            fg = cv2.warpAffine((inst > 0).astype(np.uint8), A, (W, H), flags=cv2.INTER_NEAREST) > 0
            inside = cv2.warpAffine(np.ones(rgb.shape[:2], np.uint8), A, (W, H), flags=cv2.INTER_NEAREST) > 0
            img, erased = photometric(img, fg, inside, a, rng)
            erase_cells(labels, erased, st)  # occluders: their cells are background
        kp = self.keypoints[g.obj_id]
        vectors = np.zeros((kp.shape[0], 2, oh, ow), np.float32)
        m = labels > 0
        if m.any():
            uvo = project_points(kp, g.cam_from_obj, cam) @ G[:, :2].T + G[:, 2]  # (K, 2) output-grid coords
            gy, gx = np.nonzero(m)
            dx, dy = uvo[:, 0, None] - gx[None], uvo[:, 1, None] - gy[None]
            n = np.sqrt(dx * dx + dy * dy) + 1e-9
            vectors[:, 0, gy, gx] = dx / n
            vectors[:, 1, gy, gx] = dy / n
        return {"image": np.ascontiguousarray(img.transpose(2, 0, 1)), "labels": labels, "vectors": vectors,
                "crop_from_full": A, "obj_idx": np.int64(self.obj_ids.index(g.obj_id)),
                "box": np.asarray(box, np.float64)}
