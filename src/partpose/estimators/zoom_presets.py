"""Presets ``rgb-keypoint-zoom`` and ``rgb-keypoint-zoom+refine``: detector boxes -> full-resolution zoom-in crops ->
keypoint voting + PnP (``estimators/keypoint_zoom.py``, docs/keypoint.md "Zoom-in crops").

No zoom-in weights are shipped yet: without ``--weights`` the factory raises an ``InputError`` that names the
missing file and how to make one. Torch is imported only when the stage is built (listing presets stays cheap).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.estimators.pipeline import Pipeline, register_preset
from partpose.estimators.presets import KeypointStage, KeypointStageConfig, _Lazy, _path, refined

#: Same path as ``keypoint_zoom.DEFAULT_ZOOM_WEIGHTS`` (kept here so that listing presets imports no torch).
DEFAULT_ZOOM_WEIGHTS = Path(__file__).resolve().parents[1] / "assets" / "weights" / "keypointnet_zoom_lmo.pt"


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
        from partpose.estimators.keypoint import VotingConfig
        from partpose.estimators.keypoint_zoom import ZoomKeypointEstimator

        voting = self.config.voting or VotingConfig()
        if self._network is not None:
            return ZoomKeypointEstimator(self._network, self._keypoints or {}, None, voting)
        return ZoomKeypointEstimator.from_weights(self.config.weights, None, voting)

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        return self.get().estimate(observation, catalog, detections)


def zoom_weights(weights) -> Path:
    """The weights file to use: ``weights``, else the shipped default; an ``InputError`` naming the file when it
    does not exist."""
    from partpose.errors import InputError

    p = _path(weights)
    if p is None:
        if DEFAULT_ZOOM_WEIGHTS.exists():
            return DEFAULT_ZOOM_WEIGHTS
        raise InputError(f"rgb-keypoint-zoom: no zoom-in keypoint weights are shipped yet (missing "
                         f"{DEFAULT_ZOOM_WEIGHTS}); train them with `partpose train --config lite0_zoom ...` and pass "
                         "--weights RUN_DIR/weights_best.pt")
    if not p.is_file():
        raise InputError(f"rgb-keypoint-zoom: weights file {p} not found")
    return p


def rgb_keypoint_zoom(catalog, weights=None, detector_weights=None, network=None, keypoints=None, detector=None,
                      voting=None, boxes: str = "detector") -> Pipeline:
    """Boxes -> zoom-in crops -> keypoint voting + PnP. ``boxes``: ``detector`` (the part detector,
    ``estimators/detector.py``) or ``keypoint-net`` (the shipped keypoint network's class-map blobs);
    ``detector``: any ``base.Detector`` instead; ``network``/``keypoints``: a ready zoom network (tests)."""
    from partpose.errors import InputError

    if detector is not None:
        det = detector
    elif boxes == "detector":
        from partpose.estimators.detector import DetectorStageConfig, KeypointDetectorStage

        det = KeypointDetectorStage(DetectorStageConfig(_path(detector_weights)))
    elif boxes == "keypoint-net":
        det = KeypointStage(KeypointStageConfig(_path(detector_weights)))
    else:
        raise InputError(f"rgb-keypoint-zoom: boxes must be 'detector' or 'keypoint-net', got {boxes!r}")
    path = None if network is not None else zoom_weights(weights)
    stage = ZoomKeypointStage(ZoomStageConfig(path, voting), network, keypoints)
    return Pipeline(stage, detector=det, name="rgb-keypoint-zoom")


register_preset("rgb-keypoint-zoom", rgb_keypoint_zoom, "RGB: part-detector boxes -> full-resolution zoom-in crops "
                "-> keypoint voting + PnP (no shipped weights yet: --weights)")
register_preset("rgb-keypoint-zoom+refine", refined(rgb_keypoint_zoom, edges=True), "rgb-keypoint-zoom, then region refinement "
                "and verification", known_answer="rgb-keypoint-zoom")
