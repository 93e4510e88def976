"""The built-in presets' factories: ``factory(catalog, weights=None, **overrides) -> Pipeline``, each pipeline
built from the stages of ``stages.py`` and ``estimators/{detect,coarse,refine,verify}``; ``registry.py`` names them.

Template search (docs/template.md): boxes -> the ``top_k`` distinct template poses per box as one hypothesis group ->
region refinement of each -> the verifier keeps the best of each group. (No unrefined preset: a contour alone cannot
tell a pose from its mirror-like twin seen from the other side -- on a clean render of the L part the best template is
178 deg off while the GT's scores 0.996 vs 0.992 -- so the single best template is no answer; the refiner and the
verifier must choose among several.) The search, the refiner and the verifier share one viewpoint-model cache.
Zoom-in keypoints (docs/keypoint.md "Zoom-in crops"): no weights are shipped yet; without ``--weights`` the factory
raises an ``InputError`` that names the missing file and how to make one.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from partpose.estimators.pipeline import Pipeline
from partpose.estimators.presets.stages import (
    DEFAULT_ZOOM_WEIGHTS,
    DenseStage,
    DenseStageConfig,
    KeypointStage,
    KeypointStageConfig,
    RegistrationStage,
    RegistrationStageConfig,
    UnionDetector,
    ZoomKeypointStage,
    ZoomStageConfig,
    _path,
)


def rgb_keypoint(catalog, weights=None, network=None, keypoints=None, voting=None) -> Pipeline:
    """Keypoint voting + PnP from RGB. ``network``/``keypoints``: a ready model (tests); ``voting``: VotingConfig."""
    stage = KeypointStage(KeypointStageConfig(_path(weights), voting), network, keypoints)
    return Pipeline(stage, name="rgb-keypoint")


def _boxes(preset: str, boxes: str, detector=None, detector_weights=None):
    """The box stage of an RGB preset: ``detector`` (any ``base.Detector``) when given, else ``boxes`` =
    ``keypoint-net`` (the keypoint network's class-map blobs) or ``detector`` (the part detector)."""
    if detector is not None:
        return detector
    if boxes == "detector":
        from partpose.estimators.detect.detector import DetectorStageConfig, KeypointDetectorStage

        return KeypointDetectorStage(DetectorStageConfig(_path(detector_weights)))
    if boxes == "keypoint-net":
        return KeypointStage(KeypointStageConfig(_path(detector_weights)))
    from partpose.errors import InputError

    raise InputError(f"{preset}: boxes must be 'keypoint-net' or 'detector', got {boxes!r}")


def rgb_dense(catalog, weights=None, detector_weights=None, network=None, detector=None, dense=None,
              boxes: str = "keypoint-net") -> Pipeline:
    """Boxes -> dense correspondences -> Patch-PnP (or PnP-RANSAC with ``dense.pose='pnp'``). ``boxes``:
    ``keypoint-net`` (the keypoint network's class-map blobs) or ``detector`` (the part detector,
    ``estimators/detect/detector.py``); ``detector``: any ``base.Detector`` instead; ``network``: a ready dense model."""
    det = _boxes("rgb-dense", boxes, detector, detector_weights)
    return Pipeline(DenseStage(DenseStageConfig(_path(weights), dense), network), detector=det, name="rgb-dense")


def yolo_keypoints(catalog, weights=None, model=None, keypoints=None, stage=None) -> Pipeline:
    """Seed 000's system: the part detector's boxes and K surface keypoints -> EPnP. ``weights``: detector file
    (None: shipped); ``model``/``keypoints``: a ready network (tests); ``stage``: DetectorStageConfig."""
    from partpose.estimators.detect.detector import DetectorStageConfig, KeypointDetectorStage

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






#: The RGB-D preset's verifier options (``VerifyConfig``): the near-symmetric half-turns of each best pose are its
#: rivals, under the exclusive rule (``verify/rivals.py``) -- with depth the confidences saturate, and the product
#: rule would refuse a right pose whose flip scores 0.97 beside its 0.99.
RGBD_VERIFY = {"flip_rivals": True, "rival_rule": "exclusive"}


def refined(base: Callable[..., Pipeline], edges: bool = False,
            verify_options: dict | None = None) -> Callable[..., Pipeline]:
    """``base``'s pipeline followed by the region/depth refiner and the verifier. Extra overrides: ``refine``
    (RefineConfig), ``verify`` (VerifyConfig); the rest go to ``base``. ``edges``: the default refiner adds the
    edge term (``refine.EDGE_OPTION``) -- for the RGB-only presets, whose network poses start far off: on the LM-O
    basin it converges from farther (ADD(-S) 0.1 d at 20 deg 0.082 -> 0.157) and the verifier's confident poses
    are right more often (precision 0.87 -> 0.96), at a small loss near the GT (docs/refine.md). ``verify_options``:
    the default ``VerifyConfig``'s fields that differ (``RGBD_VERIFY``)."""

    def factory(catalog, weights=None, refine=None, verify=None, **overrides) -> Pipeline:
        import sys

        from partpose.estimators.refine.region import EDGE_OPTION, RefineConfig, RegionRefiner
        from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig
        from partpose.render.viewpoints import ViewpointCache

        refine = refine or (RefineConfig(**EDGE_OPTION) if edges else RefineConfig())
        verify = verify or VerifyConfig(**(verify_options or {}))

        def log(msg: str) -> None:  # a part without a cached viewpoint model: say so, and how to build it ahead
            print(f"[partpose] {msg} (`partpose info MODELS --views` builds and caches them ahead)", file=sys.stderr)

        # lazy: a part without a cache file gets its views rendered as the refiner asks for them (a first predict
        # of a new part needs a few of the 2000: ~0.1 s, not a 3-5 s build); a service's prepare builds them all
        views = (ViewpointCache(refine.viewpoints, log=log, lazy=True) if refine.viewpoints == verify.viewpoints
                 else None)
        pipe = base(catalog, weights=weights, **overrides)
        pipe.refiners = (*pipe.refiners, RegionRefiner(refine, log=log, views=views))
        pipe.verifier = PoseVerifier(verify, log=log, views=views)
        return pipe

    factory.__doc__ = f"{base.__name__} + RegionRefiner + PoseVerifier."
    return factory


# ------------------------------------------------------------------------------------------- template search
def _detector(boxes: str, detector_weights, detector, who: str):
    from partpose.errors import InputError

    if detector is not None:
        return detector
    if boxes == "both":  # one weights file cannot serve two networks
        if detector_weights is not None:
            raise InputError(f"{who}: boxes='both' uses the two shipped box networks; drop the detector weights")
        return UnionDetector([_detector("keypoint-net", None, None, who), _detector("detector", None, None, who)])
    if boxes == "keypoint-net":
        return KeypointStage(KeypointStageConfig(_path(detector_weights)))
    if boxes == "detector":
        from partpose.estimators.detect.detector import DetectorStageConfig, KeypointDetectorStage

        return KeypointDetectorStage(DetectorStageConfig(_path(detector_weights)))
    raise InputError(f"{who}: boxes must be 'keypoint-net', 'detector' or 'both', got {boxes!r}")


def _log(msg: str) -> None:
    import sys

    print(f"[partpose] {msg} (cached; `partpose info MODELS --views` builds them ahead)", file=sys.stderr)


def rgb_template_refined(catalog, weights=None, detector_weights=None, detector=None, boxes: str = "keypoint-net",
                         search=None, refine=None, verify=None) -> Pipeline:
    """Boxes -> template search (``search``: TemplateSearchConfig) -> RegionRefiner (``refine``: RefineConfig) ->
    PoseVerifier (``verify``: VerifyConfig), one viewpoint-model cache for the three when their viewpoint
    configs agree."""
    from partpose.errors import InputError
    from partpose.estimators.coarse.template import TemplateSearch, TemplateSearchConfig
    from partpose.estimators.refine.region import RefineConfig, RegionRefiner
    from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig
    from partpose.render.viewpoints import ViewpointCache

    if weights is not None:
        raise InputError("rgb-template+refine has no network of its own: use --detector-weights for the boxes' "
                         "network")
    search = search or TemplateSearchConfig()
    # by default the refiner and the verifier read the search's viewpoint models (one cache, one build)
    refine = refine or RefineConfig(viewpoints=search.viewpoints)
    verify = verify or VerifyConfig(viewpoints=search.viewpoints)
    det = _detector(boxes, detector_weights, detector, "rgb-template+refine")
    views = ViewpointCache(search.viewpoints, log=_log)
    same = lambda vp: views if vp == search.viewpoints else None  # noqa: E731
    return Pipeline(TemplateSearch(search, log=_log, views=views), detector=det,
                    refiners=(RegionRefiner(refine, log=_log, views=same(refine.viewpoints)),),
                    verifier=PoseVerifier(verify, log=_log, views=same(verify.viewpoints)), name="rgb-template+refine")


def rgb_template_detector_refined(catalog, weights=None, boxes: str = "detector", **overrides) -> Pipeline:
    """``rgb-template+refine`` on the part detector's boxes (``estimators/detect/detector.py``)."""
    pipe = rgb_template_refined(catalog, weights=weights, boxes=boxes, **overrides)
    pipe.name = "rgb-template-detector+refine"
    return pipe


def rgb_template_both_refined(catalog, weights=None, boxes: str = "both", **overrides) -> Pipeline:
    """``rgb-template+refine`` on the boxes of both shipped box networks (``UnionDetector``)."""
    pipe = rgb_template_refined(catalog, weights=weights, boxes=boxes, **overrides)
    pipe.name = "rgb-template-both+refine"
    return pipe


# ----------------------------------------------------------------------------------------- zoom-in keypoints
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
    ``estimators/detect/detector.py``) or ``keypoint-net`` (the shipped keypoint network's class-map blobs);
    ``detector``: any ``base.Detector`` instead; ``network``/``keypoints``: a ready zoom network (tests)."""
    det = _boxes("rgb-keypoint-zoom", boxes, detector, detector_weights)
    path = None if network is not None else zoom_weights(weights)
    stage = ZoomKeypointStage(ZoomStageConfig(path, voting), network, keypoints)
    return Pipeline(stage, detector=det, name="rgb-keypoint-zoom")
