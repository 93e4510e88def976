"""Dense-correspondence estimator after OA-Pose ("Occlusion-aware amodal 6D object pose estimation") and
GDR-Net's Patch-PnP ("GDR-Net: Geometry-Guided Direct Regression Network for Monocular 6D Object Pose Estimation").

detections (the keypoint network's instance masks, or boxes given by the caller) -> square zoomed-in crops ->
:class:`partpose.models.dense.DenseCorrNet` -> pose by either

- ``pose="pnp"``: EPnP-RANSAC (OpenCV) + LM refinement on the dense 2D-3D correspondences of the amodal mask
  (every cell the network believes covers the object, hidden or not, with its predicted model coordinates), or
- ``pose="patch"``: the learned Patch-PnP head (allocentric R6d + SITE translation).

Score = detection confidence x mean visible-mask probability (x PnP inlier fraction for ``pnp``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.geometry.pose import Pose

#: Dense weights shipped beside the keypoint model (8 LM-O objects, trained on partpose renders only).
DEFAULT_DENSE_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "weights" / "densenet_lmo.pt"


@dataclass(frozen=True)
class DenseConfig:
    pose: str = "patch"  # "patch": the Patch-PnP head (best at the shipped budget); "pnp": PnP-RANSAC on the XYZ maps
    mask_thresh: float = 0.5  # a cell is a correspondence when its amodal-mask probability is above this
    pnp_reproj_px: float = 0.0  # RANSAC inlier threshold in pixels (0: 1.5 output cells, scales with the crop)
    pnp_iterations: int = 150
    min_cells: int = 6
    max_detections: int = 3  # per object and image (the detector's max_instances also applies)
    seed: int = 0


def crop_box(box_xyxy, pad_scale: float) -> tuple[float, float, float]:
    """Detection box (x0, y0, x1, y1) -> square crop (cx, cy, side) with ``side = pad_scale * max(w, h)``."""
    x0, y0, x1, y1 = (float(b) for b in box_xyxy)
    return ((x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0, 1.0) * pad_scale)


def dense_pnp(uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, reproj_px: float, iterations: int = 150,
              seed: int = 0) -> tuple[Pose | None, np.ndarray]:
    """2D-3D correspondences ``uv`` (N, 2) px, ``xyz`` (N, 3) mm -> (``cam_from_obj`` or None, inlier indices):
    EPnP inside RANSAC, then Levenberg-Marquardt on the inliers (OpenCV)."""
    import cv2

    if len(uv) < 6:
        return None, np.zeros(0, int)
    cv2.setRNGSeed(seed)
    pts3 = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 1, 3)
    pts2 = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(pts3, pts2, K, None, flags=cv2.SOLVEPNP_EPNP,
                                             reprojectionError=float(reproj_px), iterationsCount=int(iterations),
                                             confidence=0.999)
    if not ok or inl is None or len(inl) < 6:
        return None, np.zeros(0, int)
    inl = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(pts3[inl], pts2[inl], K, None, rvec, tvec)
    if not np.all(np.isfinite(tvec)) or tvec[2, 0] <= 0:
        return None, np.zeros(0, int)
    return Pose.from_rvec_tvec(rvec.reshape(3), tvec.reshape(3)), inl


class DensePoseEstimator:
    """A ``PoseEstimator``: ``estimate(observation, catalog=None, detections=None) -> PoseEstimates``.

    ``detector``: a ``base.Detector`` (``detect(observation, catalog) -> list[Detection2D]``, e.g. the keypoint
    estimator); ``detections`` passed to :meth:`estimate` replace it (boxes from another detector or the user).
    Each estimate's ``extras``: ``source`` ``"dense"``, ``box`` the square crop (cx, cy, side) px, ``det_box_xywh``."""

    source = "dense"

    def __init__(self, model, detector=None, config: DenseConfig | None = None):
        self.model = model.eval()
        self.detector = detector
        self.config = config or DenseConfig()

    @classmethod
    def from_weights(cls, path=None, detector_weights=None, config: DenseConfig | None = None) -> DensePoseEstimator:
        from partpose.estimators.coarse.keypoint import KeypointPoseEstimator
        from partpose.models.dense import load_dense_weights

        model, _ = load_dense_weights(path or DEFAULT_DENSE_WEIGHTS)
        return cls(model, KeypointPoseEstimator.from_weights(detector_weights), config)

    @property
    def device(self):
        return next(self.model.parameters()).device

    def crops(self, image: np.ndarray, boxes: list[tuple[float, float, float]]) -> torch.Tensor:
        """Square crops (cx, cy, side) -> (B, 3, S, S) float tensor."""
        import cv2

        from partpose.models.dense import crop_affine

        S = self.model.config.input_size
        out = [cv2.warpAffine(image, crop_affine(b, S), (S, S), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0) for b in boxes]
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float()

    @torch.no_grad()
    def network(self, image: np.ndarray, camera, dets: list[Detection2D]) -> tuple[dict, torch.Tensor, torch.Tensor,
                                                                                  torch.Tensor]:
        m = self.model
        boxes = [crop_box(d.box_xyxy, m.config.pad_scale) for d in dets]
        dev = self.device
        x = self.crops(image, boxes).to(dev)
        oi = torch.tensor([m.index_of(d.obj_id) for d in dets], device=dev)
        box = torch.tensor(boxes, dtype=torch.float32, device=dev)
        K = torch.as_tensor(np.asarray(camera.K, np.float32), device=dev).expand(len(dets), 3, 3)
        return m(x, oi, box, K), oi, box, K

    @torch.no_grad()
    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        from partpose.models.dense import cell_pixels

        c = self.config
        t0 = time.perf_counter()
        cam = observation.camera
        image = observation.require_rgb("the dense estimator")
        if detections is None:
            if self.detector is None:
                from partpose.errors import InputError

                raise InputError("the dense estimator needs a detector or detections (a list of Detection2D)")
            detections = self.detector.detect(observation, catalog)
        known = set(self.model.obj_ids)
        dets = [d for d in detections if d.obj_id in known and (catalog is None or d.obj_id in catalog)]
        per: dict[int, int] = {}
        kept = []
        for d in sorted(dets, key=lambda d: -d.score):
            per[d.obj_id] = per.get(d.obj_id, 0) + 1
            if per[d.obj_id] <= c.max_detections:
                kept.append(d)
        res = PoseEstimates()
        t1 = time.perf_counter()
        if not kept:
            res.timings = {"detect": t1 - t0, "network": 0.0, "pose": 0.0, "total": t1 - t0}
            return res
        out, oi, box, K = self.network(image, cam, kept)
        t2 = time.perf_counter()
        m = self.model
        n = m.config.out_size
        pv = torch.sigmoid(out["mask_vis"]).cpu().numpy()
        pa = torch.sigmoid(out["mask_amo"]).cpu().numpy()
        xyz = m.denormalise_xyz(out["xyz_amo"], oi).cpu().numpy()  # (B, 3, n, n) mm
        pix = cell_pixels(box, n).cpu().numpy()
        Rp, tp = m.decode_pose(out, oi, box, K)
        Rp, tp = Rp.cpu().numpy(), tp.cpu().numpy()
        Kn = np.asarray(cam.K, np.float64)
        for b, d in enumerate(kept):
            sel = pa[b] > c.mask_thresh
            vis = pv[b] > c.mask_thresh
            mask_conf = float(pv[b][vis].mean()) if vis.any() else 0.0
            det_score = d.score
            extra = {"source": self.source, "box": tuple(float(v) for v in box[b].tolist()),
                     "det_box_xywh": d.box_xywh, "n_cells": int(sel.sum()), "mask_conf": mask_conf,
                     "det_score": det_score}
            if c.pose == "patch":
                pose = Pose(Rp[b].astype(np.float64), tp[b].astype(np.float64))
                score = det_score * mask_conf
            elif c.pose == "pnp":
                if sel.sum() < c.min_cells:
                    continue
                uv = pix[b][:, sel].T
                X = xyz[b][:, sel].T
                thr = c.pnp_reproj_px or 1.5 * float(box[b, 2]) / n
                pose, inl = dense_pnp(uv, X, Kn, thr, c.pnp_iterations, c.seed)
                if pose is None:
                    continue
                score = det_score * mask_conf * len(inl) / len(uv)
                extra["pnp_inliers"] = int(len(inl))
            else:
                raise ValueError(f"unknown pose mode {c.pose!r}: pnp or patch")
            res.append(d.obj_id, pose, score, extra)
        res.timings = {"detect": t1 - t0, "network": t2 - t1, "pose": time.perf_counter() - t2,
                       "total": time.perf_counter() - t0}
        return res
