"""Zoom-in keypoint voting (issue 14): the PVNet-style network on full-resolution crops around each detection.

detections (the part detector's boxes, or the keypoint network's class-map blobs) -> one square crop per box, cut
from the FULL-resolution image with ``cv2.warpAffine`` (INTER_LINEAR) and resized to the network's ``crop_size`` ->
class map + unit vectors at stride 4 of the crop -> RANSAC voting in crop pixels -> keypoints (and their 2x2
covariances) mapped back through the inverse affine to full-resolution pixels -> PnP there ("PVNet: Pixel-wise
Voting Network for 6DoF Pose Estimation"; the zoom-in of CDPN / GDR-Net).

Pixel-centre convention everywhere (as ``models.dense.crop_affine``): pixel ``i`` covers ``[i - 0.5, i + 0.5]``;
output cell ``j`` of a stride-``s`` map covers crop pixels ``[s j - 0.5, s (j + 1) - 0.5]``, centre ``s j + (s - 1)
/ 2``. Training (``train/zoom_data.py``) builds its affine with :func:`zoom_affine` and its targets on the same grid,
so what the network learns is what inference reads back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from partpose.estimators.base import Detection2D, Observation, PoseEstimates


# ----------------------------------------------------------------------------------------------------- geometry
def zoom_box(box_xyxy, pad_scale: float, min_side_px: float = 0.0) -> tuple[float, float, float]:
    """Detection box (x0, y0, x1, y1) px -> square crop (cx, cy, side) px, ``side = max(pad_scale * max(w, h),
    min_side_px)`` (a floor so that a degenerate box is not magnified without bound)."""
    x0, y0, x1, y1 = (float(b) for b in box_xyxy)
    side = max(pad_scale * max(x1 - x0, y1 - y0), float(min_side_px), 1.0)
    return ((x0 + x1) / 2, (y0 + y1) / 2, side)


def zoom_affine(box, crop_wh: tuple[int, int], angle_deg: float = 0.0) -> np.ndarray:
    """2x3 similarity ``crop_from_full``: the square ``box`` = (cx, cy, side) (full-resolution px) onto the
    ``crop_wh`` = (W, H) crop, its side onto ``min(W, H)``, rotated by ``angle_deg`` (OpenCV's sign, training jitter
    only) about the box centre, which goes to the crop centre ``(W / 2 - 0.5, H / 2 - 0.5)``. Equals
    ``models.dense.crop_affine(box, S)`` for a square S x S crop and no rotation."""
    import cv2

    cx, cy, side = (float(b) for b in box)
    w, h = int(crop_wh[0]), int(crop_wh[1])
    A = cv2.getRotationMatrix2D((cx, cy), float(angle_deg), min(w, h) / side)
    A[:, 2] += np.array([w / 2 - 0.5 - cx, h / 2 - 0.5 - cy])
    return A


def invert_affine(A: np.ndarray) -> np.ndarray:
    """Inverse of a 2x3 affine map."""
    L = np.linalg.inv(A[:, :2])
    return np.concatenate([L, -L @ A[:, 2:3]], 1)


def cells_to_crop(ix, iy, stride: int):
    """Output-cell indices (column ``ix``, row ``iy``) -> crop pixel coordinates of the cell centres."""
    return ix * stride + (stride - 1) / 2, iy * stride + (stride - 1) / 2


def grid_from_full(A: np.ndarray, stride: int) -> np.ndarray:
    """2x3 map full-resolution px -> output-grid coordinates (cell ``j``'s centre at ``j``) for ``crop_from_full``
    ``A``: crop px ``u`` -> ``(u + 0.5) / stride - 0.5`` (the inverse of :func:`cells_to_crop`)."""
    G = A / stride
    G[:, 2] += 0.5 / stride - 0.5
    return G


def points_to_full(A: np.ndarray, uv_crop: np.ndarray, cov_crop: np.ndarray | None = None):
    """Crop-pixel points (N, 2) (and their (N, 2, 2) covariances, px^2) -> full-resolution px through the inverse
    of ``crop_from_full`` ``A`` (covariances as ``L C L^T``, ``L`` the inverse's linear part)."""
    inv = invert_affine(np.asarray(A, np.float64))
    L = inv[:, :2]
    uv = np.asarray(uv_crop, np.float64) @ L.T + inv[:, 2]
    if cov_crop is None:
        return uv
    return uv, L @ np.asarray(cov_crop, np.float64) @ L.T


# ---------------------------------------------------------------------------------------------------- estimator
@dataclass(frozen=True)
class ZoomCrop:
    """One detection's crop: ``box`` (cx, cy, side) full-res px, ``crop_from_full`` 2x3."""

    detection: Detection2D
    box: tuple[float, float, float]
    crop_from_full: np.ndarray


class ZoomKeypointEstimator:
    """A ``PoseEstimator``: ``estimate(observation, catalog=None, detections=None) -> PoseEstimates``.

    ``model``: a ``KeypointNet`` trained with ``config.zoom`` (its ``crop_size``, ``zoom_pad_scale``,
    ``zoom_min_side_px`` and ``out_stride`` define the crops); ``keypoints``: obj_id -> (K, 3) mm; ``detector``: a
    ``base.Detector`` used when ``estimate`` gets no detections; ``voting``: ``keypoint.VotingConfig`` (its
    ``max_instances`` caps the detections per object, best score first). ``extras``: ``source`` ``"keypoint-zoom"``,
    ``keypoints_2d`` / ``keypoint_cov`` in full-resolution px, ``box`` the crop (cx, cy, side), ``det_box_xywh``."""

    source = "keypoint-zoom"

    def __init__(self, model, keypoints: dict[int, np.ndarray], detector=None, voting=None):
        from partpose.estimators.coarse.keypoint import VotingConfig

        self.model = model.eval()
        self.keypoints = {int(k): np.asarray(v, dtype=np.float64) for k, v in keypoints.items()}
        self.detector = detector
        self.voting = voting or VotingConfig()

    @classmethod
    def from_weights(cls, path, detector=None, voting=None) -> ZoomKeypointEstimator:
        from partpose.errors import InputError
        from partpose.models.pvnet import load_weights

        model, payload = load_weights(path)
        if not model.config.zoom:
            raise InputError(f"{path}: a whole-image keypoint network (trained without zoom-in crops); use it with "
                             "--method rgb-keypoint, or train one with --config lite0_zoom")
        return cls(model, {int(k): np.asarray(v) for k, v in payload["keypoints"].items()}, detector, voting)

    @property
    def device(self):
        return next(self.model.parameters()).device

    def plan(self, detections: list[Detection2D]) -> list[ZoomCrop]:
        """The crop of every detection (no jitter: training jitters around this)."""
        c = self.model.config
        out = []
        for d in detections:
            box = zoom_box(d.box_xyxy, c.zoom_pad_scale, c.zoom_min_side_px)
            out.append(ZoomCrop(d, box, zoom_affine(box, c.crop_size)))
        return out

    def crops(self, image: np.ndarray, plan: list[ZoomCrop]) -> torch.Tensor:
        """(B, 3, H, W) float tensor of the crops (INTER_LINEAR, zero border, as in training)."""
        import cv2

        w, h = self.model.config.crop_size
        out = [cv2.warpAffine(image, z.crop_from_full, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0) for z in plan]
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float()

    @torch.no_grad()
    def network(self, crops: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> softmax probs (B, 1 + n_obj, h, w), vectors (B, n_obj, K, 2, h, w) on the crops' output grids."""
        x = crops.to(self.device).contiguous(memory_format=torch.channels_last)
        out = self.model(x)
        return out["seg"].float().softmax(1), out["vec"].float()

    def vote(self, probs: torch.Tensor, vec: torch.Tensor, z: ZoomCrop, k: int = 0):
        """One crop's outputs (``probs`` (1 + n_obj, h, w), ``vec`` (n_obj, K, 2, h, w)) -> (mean (K, 2), cov
        (K, 2, 2) full-res px, inlier ratios (K,), mask confidence, n_pixels), or None when the detection's class
        has fewer than ``min_pixels`` cells."""
        from partpose.estimators.coarse.keypoint import object_generator
        from partpose.estimators.coarse.voting import ransac_vote

        vc = self.voting
        oid = z.detection.obj_id
        ci = self.model.obj_ids.index(oid)
        conf, label = probs.max(0)
        iy, ix = ((label == ci + 1) & (conf >= vc.min_prob)).nonzero(as_tuple=True)
        if iy.numel() < max(vc.min_pixels, 2):
            return None
        gen = object_generator(probs.device, vc.seed, oid, k)
        if iy.numel() > vc.max_pixels:
            keep = torch.randperm(iy.numel(), generator=gen, device=iy.device)[: vc.max_pixels]
            iy, ix = iy[keep], ix[keep]
        u, v = cells_to_crop(ix.float(), iy.float(), self.model.config.out_stride)
        pix = torch.stack([u, v], 1)
        dirs = vec[ci][:, :, iy, ix].permute(0, 2, 1)  # (K, N, 2), crop frame
        r = ransac_vote(pix, dirs, n_hyp=vc.n_hyp, cos_thresh=vc.cos_thresh,
                        generator=object_generator(probs.device, vc.seed + 1, oid, k))
        mean, cov = points_to_full(z.crop_from_full, r.mean.cpu().numpy(), r.cov.cpu().numpy())
        return mean, cov, r.inlier_ratio.cpu().numpy(), float(conf[iy, ix].mean()), int(iy.numel())

    def _select(self, detections, catalog) -> list[Detection2D]:
        known = set(self.model.obj_ids)
        per: dict[int, int] = {}
        kept = []
        for d in sorted(detections, key=lambda d: -d.score):
            if d.obj_id not in known or d.obj_id not in self.keypoints or (catalog is not None
                                                                            and d.obj_id not in catalog):
                continue
            per[d.obj_id] = per.get(d.obj_id, 0) + 1
            if per[d.obj_id] <= self.voting.max_instances:
                kept.append(d)
        return kept

    @torch.no_grad()
    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        from partpose.estimators.common.pnp import solve_pnp

        t0 = time.perf_counter()
        image = observation.require_rgb("the zoom-in keypoint estimator")
        if detections is None:
            if self.detector is None:
                from partpose.errors import InputError

                raise InputError("the zoom-in keypoint estimator needs a detector or detections (Detection2D list)")
            detections = self.detector.detect(observation, catalog)
        plan = self.plan(self._select(detections, catalog))
        res = PoseEstimates()
        t1 = time.perf_counter()
        timings = {"detect": t1 - t0, "network": 0.0, "voting": 0.0, "pnp": 0.0}
        if plan:
            probs, vec = self.network(self.crops(image, plan))
            t2 = time.perf_counter()
            timings["network"] = t2 - t1
            cam = observation.camera
            seen: dict[int, int] = {}
            for b, z in enumerate(plan):
                oid = z.detection.obj_id
                seen[oid] = seen.get(oid, -1) + 1
                ta = time.perf_counter()
                got = self.vote(probs[b], vec[b], z, seen[oid])
                tb = time.perf_counter()
                timings["voting"] += tb - ta
                if got is None:
                    continue
                mean, cov, inl_ratio, mask_conf, n_pix = got
                vc = self.voting
                pose, info = solve_pnp(self.keypoints[oid], mean, cam.K, cov=cov, dist=cam.dist, method=vc.pnp,
                                       reproj_px=vc.pnp_reproj_px, refine=vc.refine)
                timings["pnp"] += time.perf_counter() - tb
                if pose is None:
                    continue
                det_score = min(max(z.detection.score, 0.0), 1.0)
                score = det_score * mask_conf * float(inl_ratio.mean()) * len(info["inliers"]) / len(mean)
                res.append(oid, pose, score, {
                    "source": self.source, "keypoints_2d": mean, "keypoint_cov": cov, "inlier_ratio": inl_ratio,
                    "mask_conf": mask_conf, "n_pixels": n_pix, "pnp_inliers": info["inliers"],
                    "reproj_px": info["reproj_px"], "box": tuple(z.box), "det_box_xywh": z.detection.box_xywh,
                    "det_score": det_score, "cell_px": float(z.box[2] * self.model.config.out_stride
                                                             / min(self.model.config.crop_size))})
        timings["total"] = time.perf_counter() - t0
        res.timings = timings
        return res

