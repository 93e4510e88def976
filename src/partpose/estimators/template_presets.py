"""Presets of the training-free template search (``estimators/template_search.py``, docs/template.md):

``rgb-template+refine``: keypoint-network boxes -> the ``top_k`` distinct template poses per box as one hypothesis group ->
region refinement of each -> the verifier keeps the best of each group. (No unrefined preset: a contour alone
cannot tell a pose from its mirror-like twin seen from the other side -- on a clean render of the L part the best
template is 178 deg off while the GT's scores 0.996 vs 0.992 -- so the single best template is no answer; the
refiner and the verifier must choose among several.) ``rgb-template-detector+refine``: the same on the part
detector's boxes; ``rgb-template-both+refine``: on the boxes of both (each box its own group; where the two
disagree, the verifier's confidence chooses).

Boxes: the shipped keypoint network's class-map blobs (``boxes="keypoint-net"``, as ``rgb-dense``), the part
detector (``boxes="detector"``) or any ``base.Detector`` (``detector=``). The search, the refiner and the verifier
share one viewpoint-model cache. Registered through ``pipeline.PRESET_MODULES``.
"""

from __future__ import annotations

from partpose.estimators.pipeline import Pipeline, register_preset
from partpose.estimators.presets import KeypointStage, KeypointStageConfig, _path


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
        from partpose.estimators.detector import DetectorStageConfig, KeypointDetectorStage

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
    from partpose.estimators.refine import RefineConfig, RegionRefiner
    from partpose.estimators.template_search import TemplateSearch, TemplateSearchConfig
    from partpose.estimators.verify import PoseVerifier, VerifyConfig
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
    """``rgb-template+refine`` on the part detector's boxes (``estimators/detector.py``)."""
    pipe = rgb_template_refined(catalog, weights=weights, boxes=boxes, **overrides)
    pipe.name = "rgb-template-detector+refine"
    return pipe


def rgb_template_both_refined(catalog, weights=None, boxes: str = "both", **overrides) -> Pipeline:
    """``rgb-template+refine`` on the boxes of both shipped box networks (``UnionDetector``)."""
    pipe = rgb_template_refined(catalog, weights=weights, boxes=boxes, **overrides)
    pipe.name = "rgb-template-both+refine"
    return pipe


register_preset("rgb-template+refine", rgb_template_refined, "RGB: keypoint-network boxes -> template search, "
                "top-k distinct rotations per box -> region refinement -> the verifier picks",
                known_answer="rgb-template")
register_preset("rgb-template-detector+refine", rgb_template_detector_refined, "RGB: part-detector boxes -> template "
                "search, top-k distinct rotations per box -> region refinement -> the verifier picks",
                known_answer="rgb-template")
register_preset("rgb-template-both+refine", rgb_template_both_refined, "RGB: keypoint-network and part-detector "
                "boxes -> template search per box -> region refinement -> the verifier picks per box",
                known_answer="rgb-template")
