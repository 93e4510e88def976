"""Detector stage and seed 000's pose estimator on it: the keypoint detector (``models/detector.py``) gives per part
a box, a score and K surface keypoints; EPnP on the keypoints gives ``cam_from_obj`` (seed 000: YOLOv7 keypoints +
EPnP). The boxes also feed the dense and keypoint networks' zoom-in crops (``presets.py``).

Inference resamples exactly as training does (``train/detect_data.py``): one ``cv2.warpAffine`` scaling by
``input_scale`` with INTER_LINEAR and the pixel-centre convention, so that network pixel u = s * camera pixel u.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.estimators.base import Detection2D, Observation, PoseEstimates


@dataclass(frozen=True)
class DetectorStageConfig:
    """``weights``: detector file (None: the shipped LM-O detector); ``top_k``: peaks kept per part;
    ``min_score``: heatmap peak below which nothing is reported; ``pnp_reproj_px``: EPnP-RANSAC inlier threshold
    (camera pixels); ``colour_rerank``: exponent a of the colour re-ranking, score = peak x BC^a over the best
    ``rerank_candidates`` peaks per part (0: off; parts without vertex colours keep their peak score)."""

    weights: Path | None = None
    top_k: int = 1
    min_score: float = 0.05
    pnp_reproj_px: float = 12.0
    colour_rerank: float = 1.0  # the plain product of the two likelihoods; LM-O dev top-box recall 0.246 -> 0.311
    # (a = 2: 0.324, 4: 0.341; docs/detect.md). The heatmap fires on clutter of the right shape: its top peak
    # for the ape is elsewhere in 83 % of the images while one of its 10 best peaks is on the ape in 86 %
    rerank_candidates: int = 10
    rerank_bins: int = 8


def chromaticity_histogram(rgb: np.ndarray, bins: int = 8, min_sum: float = 60.0) -> np.ndarray:
    """(N, 3) RGB (0-255) -> (bins, bins) normalised histogram of the chromaticity (r, g) / (r + g + b), dark
    pixels (r + g + b < ``min_sum``) left out (their chromaticity is noise), half a count of prior per bin.
    Brightness-free, so rendered vertex colours and a camera's pixels compare despite lighting."""
    x = np.asarray(rgb, np.float64).reshape(-1, 3)
    tot = x.sum(1)
    ok = tot > min_sum
    h, _, _ = np.histogram2d(x[ok, 0] / tot[ok], x[ok, 1] / tot[ok], bins=bins, range=[[0, 1], [0, 1]])
    h += 0.5
    return h / h.sum()


def colour_agreement(rgb: np.ndarray, box_xyxy, model_hist: np.ndarray) -> float:
    """Bhattacharyya coefficient in [0, 1] between the chromaticity of the box's central half (w/2 x h/2: mostly
    the part, little background) and the CAD model's surface colours (``model_hist``)."""
    H, W = rgb.shape[:2]
    x0, y0, x1, y1 = box_xyxy
    cx, cy, qw, qh = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 4, (y1 - y0) / 4
    xa, xb = int(max(round(cx - qw), 0)), int(min(round(cx + qw) + 1, W))
    ya, yb = int(max(round(cy - qh), 0)), int(min(round(cy + qh) + 1, H))
    if xb <= xa or yb <= ya:
        return 0.0
    bins = model_hist.shape[0]
    return float(np.sum(np.sqrt(chromaticity_histogram(rgb[ya:yb, xa:xb], bins) * model_hist)))


DEFAULT_DETECTOR_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "weights" / "detector_lmo.pt"


def default_weights_path() -> Path:
    """The shipped LM-O detector (``docs/detect.md``)."""
    return DEFAULT_DETECTOR_WEIGHTS


def network_input(rgb: np.ndarray, input_scale: float) -> np.ndarray:
    """(H, W, 3) uint8 camera image -> (3, h, w) uint8 network input, h = round(H * s) (pixel-centre scaling)."""
    import cv2

    H, W = rgb.shape[:2]
    w, h = max(int(round(W * input_scale)), 32), max(int(round(H * input_scale)), 32)
    A = np.array([[input_scale, 0.0, 0.0], [0.0, input_scale, 0.0]])  # pixel centres: u_net = s * u_cam
    out = cv2.warpAffine(rgb, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def run_detector(model, rgb: np.ndarray, top_k: int = 1, min_score: float = 0.05):
    """One image through the network -> list of ``RawDetection`` (camera pixels). ``model`` in eval mode."""
    import torch

    from partpose.models.detector_head import decode

    x = torch.from_numpy(network_input(rgb, model.cfg.input_scale))[None].float()
    dev = next(model.parameters()).device
    with torch.no_grad():
        out = model(x.to(dev))
    return decode(out, model.cfg, top_k=top_k, min_score=min_score)[0]


def _to_detection(raw, obj_id: int, width: int, height: int) -> Detection2D | None:
    x0, y0, x1, y1 = raw.box_xyxy  # continuous edges, pixel centres at integers (as deveval.gt_detections)
    x0, y0 = max(x0, -0.5), max(y0, -0.5)
    x1, y1 = min(x1, width - 0.5), min(y1, height - 0.5)
    if x1 <= x0 or y1 <= y0:
        return None
    return Detection2D.from_xyxy(obj_id, (x0, y0, x1, y1), raw.score, keypoints_2d=raw.keypoints_xy,
                                 detector="keypoint-detector")


class KeypointDetectorStage:
    """``base.Detector`` (boxes + keypoints of the catalog's parts) and ``base.PoseEstimator`` (EPnP on the
    keypoints, "EPnP: An Accurate O(n) Solution to the PnP Problem"). ``model``: a ready network (tests)."""

    def __init__(self, config: DetectorStageConfig = DetectorStageConfig(), model=None, keypoints=None):
        import threading

        self.config = config
        self._model = model
        self._keypoints = keypoints
        self._lock = threading.Lock()
        self._colour_hist: dict[tuple[int, int], np.ndarray | None] = {}

    @property
    def model(self):
        if self._model is None:
            with self._lock:
                if self._model is None:
                    from partpose.models.detector import load_detector_weights

                    self._model = load_detector_weights(self.config.weights or default_weights_path())
        return self._model

    def _kp3d(self, obj_id: int, catalog) -> np.ndarray:
        if self._keypoints is not None and obj_id in self._keypoints:
            return np.asarray(self._keypoints[obj_id], np.float64)
        meta = getattr(self.model, "meta", {}) or {}
        if "keypoints" in meta and str(obj_id) in meta["keypoints"]:
            return np.asarray(meta["keypoints"][str(obj_id)], np.float64)
        return np.asarray(catalog[obj_id].keypoints, np.float64)

    def _model_hist(self, obj_id: int, catalog) -> np.ndarray | None:
        """The chromaticity histogram of ``obj_id``'s CAD surface colours (area-uniform samples), or None."""
        key = (id(catalog), obj_id)
        if key not in self._colour_hist:
            m = catalog[obj_id] if catalog is not None and obj_id in catalog else None
            got = m.sample_surface_colors(4000, seed=0) if m is not None else None
            self._colour_hist[key] = None if got is None else chromaticity_histogram(got[1], self.config.rerank_bins)
        return self._colour_hist[key]

    def detect(self, observation: Observation, catalog=None) -> list[Detection2D]:
        """Up to ``top_k`` boxes per part, best first; with ``colour_rerank`` the best ``rerank_candidates`` peaks
        per part are re-scored by colour agreement with the CAD model (``extras``: ``peak_score``, ``colour``)."""
        rgb = observation.require_rgb("the keypoint detector")
        m = self.model
        c = self.config
        wanted = set(catalog.obj_ids) if catalog is not None else set(m.obj_ids)
        H, W = rgb.shape[:2]
        rerank = c.colour_rerank > 0 and catalog is not None
        per_part: dict[int, list[Detection2D]] = {}
        for raw in run_detector(m, rgb, max(c.top_k, c.rerank_candidates) if rerank else c.top_k, c.min_score):
            oid = m.obj_ids[raw.channel]
            if oid not in wanted:
                continue
            d = _to_detection(raw, oid, W, H)
            if d is None:
                continue
            hist = self._model_hist(oid, catalog) if rerank else None
            if hist is not None:
                bc = colour_agreement(rgb, d.box_xyxy, hist)
                d = Detection2D(oid, d.box_xywh, d.score * bc ** c.colour_rerank, d.mask,
                                {**d.extras, "peak_score": d.score, "colour": bc})
            per_part.setdefault(oid, []).append(d)
        dets = [d for ds_ in per_part.values() for d in sorted(ds_, key=lambda d: -d.score)[:c.top_k]]
        return sorted(dets, key=lambda d: -d.score)

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        from partpose.estimators.common.pnp import solve_pnp

        t0 = time.perf_counter()
        dets = self.detect(observation, catalog) if detections is None else detections
        t1 = time.perf_counter()
        est = PoseEstimates()
        K = observation.camera.K
        for d in dets:
            kp2d = d.extras.get("keypoints_2d")
            if kp2d is None:
                continue
            kp3d = self._kp3d(d.obj_id, catalog)
            pose, info = solve_pnp(kp3d, kp2d, K, dist=observation.camera.dist, method="epnp",
                                   reproj_px=self.config.pnp_reproj_px)
            if pose is None:
                continue
            est.append(d.obj_id, pose, d.score, {"box_xywh": d.box_xywh, "keypoints_2d": np.asarray(kp2d).tolist(),
                                                 "pnp_inliers": int(len(info["inliers"])),
                                                 "reproj_px": info["reproj_px"], "source": "yolo-keypoints"})
        est.timings.update({"detect": t1 - t0, "pnp": time.perf_counter() - t1})
        return est
