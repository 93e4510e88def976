"""The presets' stage adapters: each wraps one coarse stage or detector (``estimators/coarse``, ``estimators/detect``)
behind the ``base`` protocols for a preset (``factories.py``).

Each stage is a small strategy object with a frozen config that builds its estimator on first use (weights are
read then, not when the pipeline is made), so that listing or making a pipeline is cheap.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

from partpose.estimators.base import Detection2D, Observation, PoseEstimates

#: Where shipped zoom-in keypoint weights go (none yet: ``factories.zoom_weights`` says so); torch-free here.
DEFAULT_ZOOM_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "weights" / "keypointnet_zoom_lmo.pt"


class _Lazy(ABC):
    """Builds ``self._build()`` once, thread-safe (the service runs several workers)."""

    def __init__(self):
        self._obj = None
        self._lock = threading.Lock()

    def get(self):
        if self._obj is None:
            with self._lock:
                if self._obj is None:
                    self._obj = self._build()
        return self._obj

    @abstractmethod
    def _build(self):
        """The stage's estimator (loads weights, builds models)."""


# ------------------------------------------------------------------------------------------------- RGB stages
@dataclass(frozen=True)
class KeypointStageConfig:
    """``weights``: keypoint-network file (None: the shipped LM-O model); ``voting``: RANSAC voting and PnP."""

    weights: Path | None = None
    voting: object = None  # keypoint.VotingConfig (None: its defaults); typed loosely to keep torch imports lazy


class KeypointStage(_Lazy):
    """Coarse stage and detector: the keypoint-voting network (PVNet, "PVNet: Pixel-wise Voting Network for 6DoF
    Pose Estimation"). ``network`` + ``keypoints`` (obj_id -> (K, 3) mm): a ready model instead of weights."""

    def __init__(self, config: KeypointStageConfig = KeypointStageConfig(), network=None, keypoints=None):
        super().__init__()
        self.config = config
        self._network, self._keypoints = network, keypoints

    def _build(self):
        from partpose.estimators.coarse.keypoint import KeypointPoseEstimator, VotingConfig

        voting = self.config.voting or VotingConfig()
        if self._network is not None:
            return KeypointPoseEstimator(self._network, self._keypoints or {}, voting)
        return KeypointPoseEstimator.from_weights(self.config.weights, voting)

    @property
    def estimator(self):
        return self.get()

    def detect(self, observation: Observation, catalog=None) -> list[Detection2D]:
        return self.get().detect(observation, catalog)

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        return self.get().estimate(observation, catalog, detections)


@dataclass(frozen=True)
class DenseStageConfig:
    """``weights``: dense-network file (None: the shipped LM-O model); ``dense``: ``dense.DenseConfig``."""

    weights: Path | None = None
    dense: object = None


class DenseStage(_Lazy):
    """Coarse stage: dense correspondences on detector crops (``dense.DensePoseEstimator``, no detector of its own:
    the pipeline's detector gives the boxes). ``network``: a ready model instead of weights."""

    def __init__(self, config: DenseStageConfig = DenseStageConfig(), network=None):
        super().__init__()
        self.config = config
        self._network = network

    def _build(self):
        from partpose.estimators.coarse.dense import DenseConfig, DensePoseEstimator

        cfg = self.config.dense or DenseConfig()
        if self._network is not None:
            return DensePoseEstimator(self._network, None, cfg)
        from partpose.estimators.coarse.dense import DEFAULT_DENSE_WEIGHTS
        from partpose.models.dense import load_dense_weights

        model, _ = load_dense_weights(self.config.weights or DEFAULT_DENSE_WEIGHTS)
        return DensePoseEstimator(model, None, cfg)

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        return self.get().estimate(observation, catalog, detections)


# ----------------------------------------------------------------------------------------------- depth stage
@dataclass(frozen=True)
class RegistrationStageConfig:
    """``registration``: ``registration.RegistrationConfig`` (None: its defaults)."""

    registration: object = None


class RegistrationStage(_Lazy):
    """Coarse stage from depth: CAD-model registration (``registration.RegistrationEstimator``: mask-free PPF + ICP,
    or per detection mask when the detections carry masks), built for the preset's catalog; a catalog given to
    ``estimate`` that is a subset of it (e.g. a frame's targets) restricts the search and keeps the caches."""

    def __init__(self, catalog, config: RegistrationStageConfig = RegistrationStageConfig()):
        super().__init__()
        self.catalog = catalog
        self.config = config

    def _build(self):
        from partpose.estimators.coarse.registration import RegistrationConfig, RegistrationEstimator

        return RegistrationEstimator(self.catalog, self.config.registration or RegistrationConfig())

    def prepare(self, catalog=None) -> None:
        """``RegistrationEstimator.prepare``: every part's tables and the compiled loops, before the first frame."""
        self.get().prepare(catalog)

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        observation.require_depth("the registration estimator")
        return self.get().estimate(observation, catalog, detections)


@dataclass(frozen=True)
class ZoomStageConfig:
    """``weights``: zoom-in keypoint-network file (``partpose train --config lite0_zoom``); ``voting``:
    ``keypoint.VotingConfig`` (None: its defaults)."""

    weights: Path | None = None
    voting: object = None


class ZoomKeypointStage(_Lazy):
    """Coarse stage: keypoint voting on zoom-in crops of the pipeline detector's boxes. ``network`` +
    ``keypoints`` (obj_id -> (K, 3) mm): a ready model instead of weights."""

    def __init__(self, config: ZoomStageConfig = ZoomStageConfig(), network=None, keypoints=None):
        super().__init__()
        self.config = config
        self._network, self._keypoints = network, keypoints

    def _build(self):
        from partpose.estimators.coarse.keypoint import VotingConfig
        from partpose.estimators.coarse.keypoint_zoom import ZoomKeypointEstimator

        voting = self.config.voting or VotingConfig()
        if self._network is not None:
            return ZoomKeypointEstimator(self._network, self._keypoints or {}, None, voting)
        return ZoomKeypointEstimator.from_weights(self.config.weights, None, voting)

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        return self.get().estimate(observation, catalog, detections)


# ------------------------------------------------------------------------------------------------- boxes
class UnionDetector:
    """The boxes of several detectors (``base.Detector``), a box of the same object overlapping an earlier one by
    more than ``max_iou`` left out. Each box becomes its own hypothesis group downstream; the verifier's confidence
    then chooses between the detectors where they disagree."""

    def __init__(self, detectors, max_iou: float = 0.7):
        self.detectors, self.max_iou = tuple(detectors), float(max_iou)

    def detect(self, observation, catalog=None):
        out = []
        for d in self.detectors:
            for det in d.detect(observation, catalog):
                if all(o.obj_id != det.obj_id or box_iou(o.box_xywh, det.box_xywh) <= self.max_iou for o in out):
                    out.append(det)
        return out


def box_iou(a, b) -> float:
    """Intersection over union of two (x, y, w, h) boxes."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def _path(p) -> Path | None:
    return None if p in (None, "") else Path(p)
