"""A fake zoom-in keypoint network (pipeline_cases.case_rgb_keypoint_zoom, test_keypoint_zoom.py): the ideal outputs
for a known pose on each crop it is given. Where each crop came from is either read out of the crop's pixels (the
observation is a :func:`coordinate_image`: the outputs are right only for the crop that was really cut) or given by
``crop_from_full()`` (a black image: the refiner's colour statistics see nothing to pull at)."""

from __future__ import annotations

import numpy as np
import torch

from partpose.geometry.camera import Camera, project_points
from partpose.geometry.pose import Pose


def coordinate_image(camera: Camera) -> np.ndarray:
    """(H, W, 3) uint8: R = x, G = y scaled to 0..255 over the image, B = 200 (marks pixels inside the image).
    R and G are dithered (uniform noise before rounding), so that a least-squares fit over many pixels is not biased
    by the 2.5-px quantisation steps."""
    H, W = camera.height, camera.width
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    dither = np.random.default_rng(0).uniform(-0.5, 0.5, (2, H, W))
    return np.stack([np.round(255 * xs / (W - 1) + dither[0]), np.round(255 * ys / (H - 1) + dither[1]),
                     np.full_like(xs, 200)], -1).clip(0, 255).astype(np.uint8)


class FakeZoomKeypointNet(torch.nn.Module):
    """Per crop: fits the affine crop px -> full px from the coordinate image's R/G values (least squares over the
    crop's in-image pixels), then outputs the class of ``obj_id`` inside a ``radius_px`` disc around the projected
    centre and unit vectors (crop axes) to the projected keypoints, at stride 4. ``crop_from_full``: None (fit
    from the pixels) or a callable returning the batch's 2x3 ``crop_from_full`` maps."""

    def __init__(self, obj_id: int, kp3d: np.ndarray, pose: Pose, camera: Camera, crop: int = 96,
                 radius_px: float = 30.0, crop_from_full=None):
        super().__init__()
        from partpose.models.pvnet import KeypointNetConfig

        self.config = KeypointNetConfig(pretrained=False, zoom=True, crop_size=(crop, crop), input_scale=1.0)
        self.obj_ids = [obj_id]
        self.uv = project_points(kp3d, pose, camera)
        self.camera = camera
        self.radius_px = radius_px
        self.crop_from_full = crop_from_full
        self.p = torch.nn.Parameter(torch.zeros(1))

    def _full_from_crop(self, img: np.ndarray) -> np.ndarray:
        H, W = self.camera.height, self.camera.width
        inside = img[2] > 100
        inside[[0, -1], :] = inside[:, [0, -1]] = False  # edge pixels mix with the zero border
        vs, us = np.nonzero(inside)
        X = np.stack([us, vs, np.ones_like(us)], 1).astype(np.float64)
        full = np.stack([img[0][inside] * (W - 1) / 255.0, img[1][inside] * (H - 1) / 255.0], 1)
        return np.linalg.lstsq(X, full, rcond=None)[0].T  # (2, 3)

    def forward(self, x):
        b, _, h, w = x.shape
        st = self.config.out_stride
        oh, ow = h // st, w // st
        seg = torch.full((b, 2, oh, ow), -10.0)
        vec = torch.zeros(b, 1, len(self.uv), 2, oh, ow)
        gy, gx = np.mgrid[0:oh, 0:ow].astype(np.float64)
        cu, cv = gx * st + (st - 1) / 2, gy * st + (st - 1) / 2  # cell centres, crop px
        given = None if self.crop_from_full is None else list(self.crop_from_full())
        for i in range(b):
            if given is None:
                F = self._full_from_crop(x[i].numpy())
            else:
                from partpose.estimators.coarse.keypoint_zoom import invert_affine

                F = invert_affine(given[i])
            fu = F[0, 0] * cu + F[0, 1] * cv + F[0, 2]
            fv = F[1, 0] * cu + F[1, 1] * cv + F[1, 2]
            m = np.hypot(fu - self.uv[-1, 0], fv - self.uv[-1, 1]) < self.radius_px
            seg[i, 0][torch.from_numpy(~m)] = 10.0
            seg[i, 1][torch.from_numpy(m)] = 10.0
            L = np.linalg.inv(F[:, :2])
            kc = (self.uv - F[:, 2]) @ L.T  # keypoints in crop px
            d = np.stack([kc[:, 0, None, None] - cu, kc[:, 1, None, None] - cv], 1)
            vec[i, 0] = torch.from_numpy(d / np.linalg.norm(d, axis=1, keepdims=True))
        return {"seg": seg, "vec": vec}
