"""Masked registration: one CAD-to-depth registration per instance mask, after Shape-NMS (mask-IoU NMS, Sec. 3.1
and Eq. 1 of "CAD-guided 6D pose estimation with deep learning in digital twin for industrial collaborative robot
manipulation").

Per mask (mm, camera frame): the masked depth is back-projected and voxelised (FPFH); hypotheses come from
``FpfhRansac`` and from view selection (``views.ViewSelector``, that paper's Algorithm 1); they are pre-scored by
rendered-vs-observed depth, the best refined by point-to-plane ICP against the model points visible at the
hypothesis, and scored again (``DepthScorer``). A poor best fit triggers stage 2 (lower-ranked views and 180-degree
flips, wider ICP) and then stage 3 (more RANSAC seeds with many more iterations). The reported score is
``masked_confidence``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.estimators.coarse.registration.models import ModelStore, Pipeline
from partpose.estimators.coarse.registration.points import FeatureConfig, make_point_set, remove_outliers
from partpose.estimators.coarse.registration.scoring import DepthScoreConfig, masked_confidence, score_extras
from partpose.estimators.coarse.registration.strategies import FpfhRansac, FpfhRansacConfig, IcpConfig
from partpose.estimators.coarse.registration.views import ViewSelectionConfig, ViewSelector
from partpose.estimators.common.depth import CloudConfig, check_mask, depth_to_cloud
from partpose.geometry.pose import Pose, half_turns_about


@dataclass(frozen=True)
class MaskedConfig:
    """Registration of masked instances."""

    score: DepthScoreConfig = DepthScoreConfig()  # hypothesis scoring
    ransac: FpfhRansacConfig = FpfhRansacConfig(max_iterations=10000)  # global registration per mask
    ransac_restarts: int = 1  # RANSAC runs (different seeds) per mask
    views: ViewSelectionConfig = ViewSelectionConfig()  # Algorithm 1
    use_view_selection: bool = True  # add view-selection hypotheses
    nms_iou: float = 0.5  # Shape-NMS threshold on mask IoU
    refine_top: int = 3  # hypotheses (after a pre-score) refined by ICP
    icp_occlusion: bool = True  # ICP leaves out model points hidden behind observed occluders
    fit_power: float = 2.0  # the reported score is fit ** this x occlusion-aware coverage (masked_confidence)
    retry_fit: float = 0.95  # a best fit below this (or a score below retry_score) is "poor" ...
    retry_score: float = 0.0
    retry_views: int = 14  # ... and triggers stage 2: the next view-selection ranks and 180-degree flips of the
    retry_refine: int = 5  # best pose, the best this many refined; still poor -> stage 3:
    retry_ransac: int = 2  # this many more RANSAC seeds
    retry_ransac_iterations: int = 100000  # of this many iterations each; not for a target of fewer than
    retry_ransac_min_points: int = 100  # this many voxels (tiny / hopeless instances: 1 of 5 right on the synthetic
    # benchmark, and that one from a stage-2 flip)
    retry_icp: IcpConfig = IcpConfig(distances_factor=(6.0, 2.5, 1.0), iterations=(20, 20, 20))  # wider basin


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    union = np.count_nonzero(a | b)
    return inter / union if union else 0.0


def shape_nms(masks, scores, iou_threshold: float = 0.5, top_n: int | None = None) -> list[int]:
    """Shape-NMS (Eq. 1 of the paper above): greedy NMS on mask IoU. Returns the kept indices, best score first."""
    masks = [np.asarray(m, dtype=bool) for m in masks]
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(masks) != len(scores):
        raise InputError(f"shape_nms: {len(masks)} masks but {len(scores)} scores")
    order = list(np.argsort(-scores, kind="stable"))
    keep: list[int] = []
    for i in order:
        if all(mask_iou(masks[i], masks[j]) <= iou_threshold for j in keep):
            keep.append(int(i))
            if top_n is not None and len(keep) >= top_n:
                break
    return keep


def mask_detections(masks, obj_ids, scores=None) -> list[Detection2D]:
    """Instance masks (H, W) bool with one obj_id each (and optional scores) -> ``Detection2D`` with the masks'
    bounding boxes (px)."""
    masks, obj_ids = list(masks), list(obj_ids)
    if len(obj_ids) != len(masks):
        raise InputError(f"{len(masks)} masks need as many obj_ids, got {len(obj_ids)}")
    scores = [1.0] * len(masks) if scores is None else list(scores)
    out = []
    for mk, oid, s in zip(masks, obj_ids, scores):
        v, u = np.nonzero(np.asarray(mk))
        box = (u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1) if len(v) else (0, 0, 0, 0)
        out.append(Detection2D(int(oid), box, float(s), np.asarray(mk)))
    return out


def flips(pose: Pose, model) -> list[Pose]:
    """``pose`` turned by 180 degrees about each object axis through the model's bounding-box centre (the
    usual wrong ICP basins of elongated or flat parts)."""
    v = np.asarray(model.vertices, np.float64)
    return half_turns_about(pose, (v.min(axis=0) + v.max(axis=0)) / 2)


class MaskedPipeline(Pipeline):
    """``estimate(observation, detections)``: Shape-NMS per object, then ``estimate_one`` per kept mask."""

    def __init__(self, models: ModelStore, config: MaskedConfig = MaskedConfig(), cloud: CloudConfig = CloudConfig()):
        super().__init__(models, config, cloud)
        self.views = ViewSelector(models.renderer, config.views)

    def estimate(self, observation: Observation, detections: list[Detection2D]) -> PoseEstimates:
        """Detections with masks (full-image (H, W) bool) -> one estimate per mask kept by Shape-NMS (in detection
        order); ``extras['detection_score']`` keeps the detection's score."""
        depth = observation.require_depth("masked registration")
        masks = [check_mask(d.mask, depth, name=f"mask {i} (obj {d.obj_id})") for i, d in enumerate(detections)]
        scores = np.array([d.score for d in detections], np.float64)
        keep: list[int] = []
        for oid in sorted({d.obj_id for d in detections}):  # NMS per object class
            ii = [i for i, d in enumerate(detections) if d.obj_id == oid]
            keep += [ii[k] for k in shape_nms([masks[i] for i in ii], scores[ii], self.config.nms_iou)]
        out = PoseEstimates()
        for i in sorted(keep):
            one = self.estimate_one(observation, detections[i].obj_id, masks[i])
            one.extras[0]["detection_score"] = float(scores[i])
            out.extend(one)
        return out

    def estimate_one(self, observation: Observation, obj_id: int, mask: np.ndarray) -> PoseEstimates:
        """The best pose of ``obj_id`` for one instance ``mask`` (H, W) bool; extras: ``stage`` (1-3),
        ``n_target`` (target voxels), ``select_score`` (the selection value; the score is ``masked_confidence``)."""
        t0 = time.perf_counter()
        c = self.config
        depth, camera = observation.require_depth("masked registration"), observation.camera
        md = self.models.with_features(obj_id)
        m, vox = md.model, md.voxel_mm
        mask = check_mask(mask, depth, name=f"mask of object {obj_id}")
        pcd = depth_to_cloud(depth, camera, mask, replace(self.cloud, normal_radius_mm=2.5 * vox), normals=False)
        pts = remove_outliers(np.asarray(pcd.points), m.diameter)
        target = make_point_set(pts, None, FeatureConfig(vox))
        if len(target) < 6:
            raise InputError(f"mask of object {obj_id}: too few depth points ({len(target)}) to register")
        centre = pts.mean(axis=0)
        inits = self._ransac_inits(md.point_set, target, vox, range(c.ransac_restarts))
        if c.use_view_selection:
            inits += self._view_inits(obj_id, observation, mask, centre, (0, c.views.top_k))
        cands = self._refine_ranked(obj_id, inits, target, observation, mask, c.refine_top)
        best = max(cands, key=lambda q: q[1].score)
        stage = 1

        def poor(b):
            return b[1].fit < c.retry_fit or b[1].score < c.retry_score

        if poor(best):
            # poor first fit, stage 2 (cheap): lower-ranked views and 180-degree flips of the best, wider ICP
            stage = 2
            more = [(p, "flip") for p in flips(best[0], m)]
            if c.use_view_selection:
                more += self._view_inits(obj_id, observation, mask, centre, (c.views.top_k, c.views.top_k + c.retry_views))
            cands += self._refine_ranked(obj_id, more, target, observation, mask, c.retry_refine, c.retry_icp)
            best = max(cands, key=lambda q: q[1].score)
        if poor(best) and c.retry_ransac > 0 and len(target) >= c.retry_ransac_min_points:
            # stage 3 (expensive): more RANSAC seeds with many more iterations
            stage = 3
            seeds = range(c.ransac_restarts, c.ransac_restarts + c.retry_ransac)
            more = self._ransac_inits(md.point_set, target, vox, seeds, c.retry_ransac_iterations)
            cands += self._refine_ranked(obj_id, more, target, observation, mask, len(more), c.retry_icp)
            best = max(cands, key=lambda q: q[1].score)
        pose, ds, hypothesis = best
        ex = dict(score_extras(ds), time=time.perf_counter() - t0, source="registration", mode="masked",
                  hypothesis=hypothesis, stage=stage, n_target=len(target), select_score=float(ds.score))
        return PoseEstimates([pose], [int(obj_id)], [masked_confidence(ds, c.fit_power)], [ex])

    def _ransac_inits(self, model_ps, target, vox, seeds, iterations: int | None = None) -> list:
        cfg = self.config.ransac
        cfg = cfg if iterations is None else replace(cfg, max_iterations=iterations)
        base = cfg.seed or 0
        return [(FpfhRansac(replace(cfg, seed=base + k)).run(model_ps, target, vox).transformation, "ransac")
                for k in seeds]

    def _view_inits(self, obj_id, observation: Observation, mask, centre, ranks) -> list:
        """View-selection rotations; translation puts the template's visible-surface centroid on the observed one."""
        md = self.models.get(obj_id)
        d = md.model.diameter
        out = []
        for R in self.views.select(obj_id, d, observation.depth, mask, observation.camera, ranks):
            vis = self.models.visible_points(obj_id, Pose(R, centre + np.array([0, 0, 0.3 * d])), observation.camera,
                                             md.voxel_mm)
            off = R @ vis.points.mean(axis=0) if vis is not None and len(vis) else np.zeros(3)
            out.append((Pose(R, centre - off), "view"))
        return out

    def _score(self, obj_id, pose, observation: Observation, mask):
        d = self.models.get(obj_id).model.diameter
        return self.scorer.score(obj_id, pose, observation.depth, observation.camera, d, mask)

    def _refine_ranked(self, obj_id, inits, target, observation: Observation, mask, top: int,
                       icp: IcpConfig | None = None) -> list:
        """Pre-score ``inits`` by rendered depth, ICP-refine the best ``top``, score them again."""
        md = self.models.get(obj_id)
        occ = observation.depth if self.config.icp_occlusion else None
        tau = self.config.score.tau(md.model.diameter)
        pre = sorted(inits, key=lambda q: -self._score(obj_id, q[0], observation, mask).score)
        out = []
        for p, src in pre[:top]:
            p = self.models.refine(obj_id, p, target, observation.camera, md.voxel_mm, icp, occ, tau)
            out.append((p, self._score(obj_id, p, observation, mask), src))
        return out
