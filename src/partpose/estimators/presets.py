"""The built-in presets and their stages: ``rgb-keypoint``, ``rgb-dense``, ``rgbd-registration``.

Each stage is a small strategy object with a frozen config that builds its estimator on first use (weights are
read then, not when the pipeline is made), so that listing or making a pipeline is cheap.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.estimators.pipeline import Pipeline, register_preset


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
        from partpose.estimators.keypoint import KeypointPoseEstimator, VotingConfig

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
        from partpose.estimators.dense import DenseConfig, DensePoseEstimator

        cfg = self.config.dense or DenseConfig()
        if self._network is not None:
            return DensePoseEstimator(self._network, None, cfg)
        from partpose.estimators.dense import DEFAULT_DENSE_WEIGHTS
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
        from partpose.estimators.registration import RegistrationConfig, RegistrationEstimator

        return RegistrationEstimator(self.catalog, self.config.registration or RegistrationConfig())

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        observation.require_depth("the registration estimator")
        return self.get().estimate(observation, catalog, detections)


# ------------------------------------------------------------------------------------------------- factories
def rgb_keypoint(catalog, weights=None, network=None, keypoints=None, voting=None) -> Pipeline:
    """Keypoint voting + PnP from RGB. ``network``/``keypoints``: a ready model (tests); ``voting``: VotingConfig."""
    stage = KeypointStage(KeypointStageConfig(_path(weights), voting), network, keypoints)
    return Pipeline(stage, name="rgb-keypoint")


def rgb_dense(catalog, weights=None, detector_weights=None, network=None, detector=None, dense=None,
              boxes: str = "keypoint-net") -> Pipeline:
    """Boxes -> dense correspondences -> Patch-PnP (or PnP-RANSAC with ``dense.pose='pnp'``). ``boxes``:
    ``keypoint-net`` (the keypoint network's class-map blobs) or ``detector`` (the part detector,
    ``estimators/detector.py``); ``detector``: any ``base.Detector`` instead; ``network``: a ready dense model."""
    if detector is not None:
        det = detector
    elif boxes == "detector":
        from partpose.estimators.detector import DetectorStageConfig, KeypointDetectorStage

        det = KeypointDetectorStage(DetectorStageConfig(_path(detector_weights)))
    elif boxes == "keypoint-net":
        det = KeypointStage(KeypointStageConfig(_path(detector_weights)))
    else:
        from partpose.errors import InputError

        raise InputError(f"rgb-dense: boxes must be 'keypoint-net' or 'detector', got {boxes!r}")
    return Pipeline(DenseStage(DenseStageConfig(_path(weights), dense), network), detector=det, name="rgb-dense")


def yolo_keypoints(catalog, weights=None, model=None, keypoints=None, stage=None) -> Pipeline:
    """Seed 000's system: the part detector's boxes and K surface keypoints -> EPnP. ``weights``: detector file
    (None: shipped); ``model``/``keypoints``: a ready network (tests); ``stage``: DetectorStageConfig."""
    from partpose.estimators.detector import DetectorStageConfig, KeypointDetectorStage

    cfg = stage or DetectorStageConfig()
    if weights is not None:
        from dataclasses import replace

        cfg = replace(cfg, weights=_path(weights))
    det = KeypointDetectorStage(cfg, model, keypoints)
    return Pipeline(det, detector=det, name="yolo-keypoints")


def rgbd_registration(catalog, weights=None, registration=None) -> Pipeline:
    """CAD registration on depth (no network; ``weights`` must be None); ``registration``: RegistrationConfig."""
    if weights is not None:
        from partpose.errors import InputError

        raise InputError("rgbd-registration uses no network weights: drop --weights")
    return Pipeline(RegistrationStage(catalog, RegistrationStageConfig(registration)), name="rgbd-registration")


def _path(p) -> Path | None:
    return None if p in (None, "") else Path(p)


register_preset("rgb-keypoint", rgb_keypoint, "RGB: keypoint-voting network + PnP (shipped LM-O weights)")
register_preset("rgb-dense", rgb_dense, "RGB: keypoint-network boxes + dense-correspondence network (Patch-PnP)")
register_preset("yolo-keypoints", yolo_keypoints, "RGB: part detector with surface keypoints + EPnP (seed 000)")
register_preset("rgbd-registration", rgbd_registration, "RGB-D: CAD-model registration on depth (PPF + ICP), no "
                "network", needs_depth=True, needs_rgb=False)


# ------------------------------------------------------------------------------------------- refined presets
def refined(base: Callable[..., Pipeline], edges: bool = False) -> Callable[..., Pipeline]:
    """``base``'s pipeline followed by the region/depth refiner and the verifier. Extra overrides: ``refine``
    (RefineConfig), ``verify`` (VerifyConfig); the rest go to ``base``. ``edges``: the default refiner adds the
    edge term (``refine.EDGE_OPTION``) -- for the RGB-only presets, whose network poses start far off: on the LM-O
    basin it converges from farther (ADD(-S) 0.1 d at 20 deg 0.082 -> 0.157) and the verifier's confident poses
    are right more often (precision 0.87 -> 0.96), at a small loss near the GT (docs/refine.md)."""

    def factory(catalog, weights=None, refine=None, verify=None, **overrides) -> Pipeline:
        import sys

        from partpose.estimators.refine import EDGE_OPTION, RefineConfig, RegionRefiner
        from partpose.estimators.verify import PoseVerifier, VerifyConfig
        from partpose.render.viewpoints import ViewpointCache

        refine = refine or (RefineConfig(**EDGE_OPTION) if edges else RefineConfig())
        verify = verify or VerifyConfig()

        def log(msg: str) -> None:  # a first use builds a part's viewpoint model (seconds): say so
            print(f"[partpose] {msg} (cached; `partpose info MODELS --views` builds them ahead)", file=sys.stderr)

        views = ViewpointCache(refine.viewpoints, log=log) if refine.viewpoints == verify.viewpoints else None
        pipe = base(catalog, weights=weights, **overrides)
        pipe.refiners = (*pipe.refiners, RegionRefiner(refine, log=log, views=views))
        pipe.verifier = PoseVerifier(verify, log=log, views=views)
        return pipe

    factory.__doc__ = f"{base.__name__} + RegionRefiner + PoseVerifier."
    return factory


register_preset("rgb-keypoint+refine", refined(rgb_keypoint, edges=True), "rgb-keypoint, then region refinement and "
                "verification", known_answer="rgb-keypoint")
register_preset("yolo-keypoints+refine", refined(yolo_keypoints, edges=True), "yolo-keypoints, then region refinement and "
                "verification", known_answer="yolo-keypoints")
register_preset("rgb-dense+refine", refined(rgb_dense, edges=True), "rgb-dense, then region refinement and verification",
                known_answer="rgb-dense")
register_preset("rgbd-registration+refine", refined(rgbd_registration), "rgbd-registration, then region + depth "
                "refinement and verification", needs_depth=True, needs_rgb=False, known_answer="rgbd-registration")
