"""Mask-free registration: no instance masks, one instance of each object searched in the scene.

The dominant plane (the table: a RANSAC start refined by annealed Tukey IRLS, ``scene.dominant_plane``) is removed
and the search region is the points above it and over its footprint. Per object: point-pair-feature voting (``ppf.PpfModel``, Drost et al., "Model Globally, Match Locally:
Efficient and Robust 3D Object Recognition") -> symmetry-aware pose clustering -> the heaviest clusters plus the
best pre-scored ones refined by occlusion-aware point-to-plane ICP -> a discriminative score: depth and normal
agreement x (1 - outline continuation) x colour agreement (with RGB) x table-support plausibility. All mm, camera
frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.coarse.registration.models import ModelStore, Pipeline
from partpose.estimators.coarse.registration.points import subset
from partpose.estimators.coarse.registration.ppf import PpfConfig, PpfModel, cached_table, cluster_poses
from partpose.estimators.coarse.registration.scene import Scene, dominant_plane
from partpose.estimators.coarse.registration.scoring import (
    ColourScorer,
    DepthScore,
    DepthScoreConfig,
    score_extras,
)
from partpose.estimators.coarse.registration.segments import (
    SegmentConfig,
    above_table_mask,
    candidate_segments,
    explained_pixels,
    point_labels,
    segment_image,
)
from partpose.estimators.common.depth import CloudConfig, depth_points
from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class MaskFreeConfig:
    """Mask-free search (table scenes)."""

    score: DepthScoreConfig = DepthScoreConfig(boundary_px=2, fit_power=2.0, outside_unexplained=True)  # the
    # mask-free score: outline continuation, fit squared, what projects outside the image is not confirmed
    contact: bool = True  # outline pixels at the part's base level (it touches the table there) are no continuation
    icp_occlusion: bool = True  # ICP leaves out model points hidden behind observed occluders
    plane_distance_mm: float = 8.0  # RANSAC plane inlier distance for the table
    plane_min_fraction: float = 0.2  # remove the plane only when it holds this fraction of points
    plane_height_frac_d: float = 1.2  # search points up to this x the largest diameter above the plane ...
    plane_margin_mm: float = 30.0  # ... and over the plane's footprint (this close to a plane point)
    use_colour: bool = True  # multiply the score by the colour agreement when RGB and model colours exist
    colour_tol: float = 0.08  # chromaticity distance (L1 of r, g) for a colour match
    support_sink_frac_d: float = 0.15  # support plausibility: lowest model point at most this x d below ...
    support_float_frac_d: float = 0.15  # ... and this x d above the table plane (0: not checked; stacked parts: 0)
    support_floor: float = 0.1  # ... the factor never drops below this (a wrong plane does not zero every score)
    ppf: PpfConfig = PpfConfig(dist_step_frac_d=0.07, model_voxel_frac_d=0.07)  # point-pair-feature voting
    scene_normal_radius_mm: float = 10.0  # scene normals for PPF from this neighbourhood (~30 points at 2 mm)
    refs: int = 1500  # scene reference points (random subset) voted with per object
    seed: int = 0  # seed of that random subset (with the obj_id) and of the table plane's RANSAC start
    clusters: int = 16  # heaviest pose clusters refined by ICP and scored ...
    prescore: int = 64  # ... plus, among this many heaviest, the ``prescore_top`` best by the (pre-ICP)
    prescore_top: int = 8  # score that are not already among them (thin / occluded parts get few votes)
    symmetric_clusters: bool = True  # pose clustering merges symmetric equivalents (models_info symmetries)
    icp_radius_frac_d: float = 0.8  # ICP target: scene points within this x d of the hypothesis' origin
    segments: SegmentConfig = SegmentConfig()  # second hypothesis source for weakly found objects (segments.py)
    hypotheses: int = 1  # estimates per object: the best and up to this - 1 distinct runners-up (extras["group"]
    # shared, for a refine + verify stage to choose from; without a verifier keep 1)
    hypotheses_min_ratio: float = 0.5  # runners-up scoring at least this x the best ...
    hypotheses_distinct_frac_d: float = 0.1  # ... and this x d or ``hypotheses_distinct_deg`` from every kept one
    hypotheses_distinct_deg: float = 20.0
    fast: bool = True  # projective ICP against the organised depth image and a render-free pre-score
    # (``projective.py``); only the ``rescore`` best refined hypotheses of each search get the rendered score.
    # False: Open3D ICP with a ray-cast visibility render per round, and every hypothesis rendered and scored
    rescore: int = 10
    polish: int = 0  # ... the best this many of them refined again by Open3D's ICP before the rendered score (3
    # until session 11: 0.35 s per real frame, 0.6 s per synthetic one; the same synthetic recall, on the real
    # frame the egg box found on one more of 8 seeds -- docs/registration.md "Robot time, session 11")
    icp_rounds: int = 1  # projective ICP: rounds, the seen points found again at the start of each (2 measured the
    # same on the LM-O frame, 3 seeds, and 12 synthetic scenes, at 1.3x the time)
    icp_points: int = 400  # projective ICP: at most this many of the seen model points (evenly thinned)
    icp_window_px: int = 12  # projective ICP: correspondence search window cap (px), searched ...
    icp_window_samples: int = 4  # ... at this many steps either side of the projected point


class MaskFreePipeline(Pipeline):
    """``estimate(observation, obj_ids)``: the best pose of each object in one table scene."""

    def __init__(self, models: ModelStore, config: MaskFreeConfig = MaskFreeConfig(), cloud: CloudConfig = CloudConfig()):
        super().__init__(models, config, cloud)
        self.colour = ColourScorer(models.renderer, config.score, config.colour_tol)
        self._ppf: dict[int, PpfModel] = {}

    def estimate(self, observation: Observation, obj_ids) -> PoseEstimates:
        ids = [int(o) for o in obj_ids]
        out = PoseEstimates()
        if not ids:
            return out
        observation.require_depth("mask-free registration")
        height = self.config.plane_height_frac_d * max(self.models.catalog[o].diameter for o in ids)
        scene = self.scene(observation, height)
        best, took, every = {}, {}, {}
        for oid in ids:
            t0 = time.perf_counter()
            every[oid] = self.candidates(observation, oid, scene)
            best[oid] = max(every[oid], key=lambda q: q[1].score) if every[oid] else None
            took[oid] = time.perf_counter() - t0
        if self.config.segments.enabled:
            self._segment_pass(observation, scene, ids, best, took, every)
        for g, oid in enumerate(ids):
            one = self._result(oid, best[oid], took[oid])
            if self.config.hypotheses > 1:
                one.extras[0]["group"] = g
                for p, ds, tag in self.runners_up(oid, best[oid], every[oid]):
                    one.append(oid, p, float(ds.score), dict(score_extras(ds), time=0.0, source="registration",
                                                            mode="maskfree", hypothesis=tag, group=g, runner_up=True))
            out.extend(one)
        return out

    def runners_up(self, obj_id: int, best, cands) -> list:
        """Up to ``hypotheses`` - 1 candidates other than ``best``, best score first, each scoring at least
        ``hypotheses_min_ratio`` x the best and distinct (``hypotheses_distinct_*``) from the ones kept before."""
        c = self.config
        if best is None:
            return []
        d = self.models.catalog[obj_id].diameter
        cos_r = np.cos(np.radians(c.hypotheses_distinct_deg))
        kept, out = [best[0]], []
        for q in sorted(cands, key=lambda q: -q[1].score):
            if len(out) >= c.hypotheses - 1 or q[1].score < c.hypotheses_min_ratio * best[1].score:
                break
            if any(np.linalg.norm(q[0].t - k.t) < c.hypotheses_distinct_frac_d * d
                   and (np.trace(q[0].R.T @ k.R) - 1) / 2 > cos_r for k in kept):
                continue
            kept.append(q[0])
            out.append(q)
        return out

    def estimate_one(self, observation: Observation, obj_id: int, scene: Scene) -> PoseEstimates:
        """``candidates``; the best-scoring pose with its score (identity with score 0 when there is none). No
        segment pass (that needs the other objects' results: ``estimate``)."""
        t0 = time.perf_counter()
        cands = self.candidates(observation, obj_id, scene)
        best = max(cands, key=lambda q: q[1].score) if cands else None
        return self._result(obj_id, best, time.perf_counter() - t0)

    @staticmethod
    def _result(obj_id: int, best, took_s: float) -> PoseEstimates:
        pose, ds, hypothesis = best if best is not None else (Pose.identity(), None, "")
        ex = dict(score_extras(ds), time=took_s, source="registration", mode="maskfree", hypothesis=hypothesis)
        return PoseEstimates([pose], [int(obj_id)], [0.0 if ds is None else float(ds.score)], [ex])

    def _segment_pass(self, observation: Observation, scene: Scene, ids, best: dict, took: dict, every: dict) -> None:
        """For each object whose best score is below ``segments.below_score``: PPF voting per image segment
        (``segments.py``) in the segments that the well-found objects' poses do not explain; a better-scoring
        segment hypothesis (``hypothesis`` "segment") replaces the object's best. Updates ``best``, ``took`` and
        ``every`` (the candidates per object)."""
        sc = self.config.segments
        score = {o: (best[o][1].score if best[o] is not None else 0.0) for o in ids}
        weak = [o for o in ids if score[o] < sc.below_score]
        if not weak or len(scene.points) < 10:
            return
        t0 = time.perf_counter()
        cam, depth = observation.camera, observation.depth
        labels = segment_image(observation, above_table_mask(scene.points, cam, depth.shape), sc)
        strong = [o for o in ids if score[o] >= sc.explain_score]
        explained = explained_pixels(self.models.renderer, [(o, best[o][0]) for o in strong], depth, cam,
                                     [self.config.score.tau(self.models.catalog[o].diameter) for o in strong])
        shared = (time.perf_counter() - t0) / len(weak)
        for oid in weak:
            t1 = time.perf_counter()
            cands = self.segment_candidates(observation, oid, scene, labels, explained)
            every[oid] = every[oid] + cands
            if cands:
                top = max(cands, key=lambda q: q[1].score)
                if top[1].score > score[oid]:
                    best[oid] = top
            took[oid] += shared + time.perf_counter() - t1

    def segment_candidates(self, observation: Observation, obj_id: int, scene: Scene, labels: np.ndarray,
                           explained: np.ndarray | None = None) -> list[tuple[Pose, DepthScore, str]]:
        """PPF voting inside each ``candidate_segments`` segment of ``labels`` (H, W) int (pairs within the
        segment), its ``segments.clusters`` heaviest clusters refined and scored (``refine_and_score``)."""
        c, sc = self.config, self.config.segments
        m = self.models.get(obj_id).model
        pm = self.ppf_model(obj_id)
        sv = scene.voxelised(c.ppf.model_voxel_frac_d * m.diameter)
        lab = point_labels(sv.points, labels, observation.camera)
        syms = m.symmetries[:: max(1, len(m.symmetries) // 36)] if c.symmetric_clusters and m.symmetric else None
        poses = []
        for k, idx in enumerate(candidate_segments(sv.points, lab, labels, explained, m.diameter, sc)):
            rng = np.random.default_rng(obj_id + 7919 * c.seed + 104729 * k)
            hyps = self._in_front(pm.match_arrays(sv.points[idx], sv.normals[idx], sc.max_refs, rng))
            poses += [p for p, _ in cluster_poses(hyps, m.diameter, max_clusters=sc.clusters, symmetries=syms)]
        return self.refine_and_score(observation, obj_id, scene, poses, "segment")

    def _in_front(self, hyps):
        """``match_arrays`` output without the poses nearer than the depth cloud's ``min_depth_mm``."""
        R, t, v = hyps
        keep = t[:, 2] > self.cloud.min_depth_mm
        return R[keep], t[keep], v[keep]

    def scene(self, observation: Observation, max_height_mm: float | None = None) -> Scene:
        """The search region: the depth pixels (back-projected, ``common.depth.depth_points``) without the dominant plane (the
        table): points on the camera side of it only and, with ``max_height_mm``, at most that far above it and over
        the plane's footprint (within ``plane_margin_mm`` of a plane point) -- parts rest on the table; walls and
        clutter beyond it are not searched. Without a plane (fewer than ``plane_min_fraction`` inliers): every point.
        (Until session 12 the cloud was voxelised at 2 mm first: 0.25 s for 7 % fewer points on the LM-O frame.)"""
        from scipy.spatial import cKDTree

        c = self.config
        pts, pix = depth_points(observation.require_depth("mask-free registration"), observation.camera,
                                config=self.cloud)
        plane, inl = dominant_plane(pts, c.plane_distance_mm, seed=c.seed)
        found = None
        if len(inl) >= c.plane_min_fraction * len(pts):
            n, d = plane
            if d < 0:  # signed distance positive on the camera side (camera at origin: n.0 + d = d)
                n, d = -n, -d
            found = (n, d)
            s = pts @ n + d
            keep = s > c.plane_distance_mm
            if max_height_mm is not None:
                keep &= s < max_height_mm
                onplane = pts[np.asarray(inl)][::4]
                foot = pts[keep] - s[keep, None] * n  # projections onto the plane
                near = cKDTree(onplane).query(foot, distance_upper_bound=c.plane_margin_mm, workers=-1)[0]
                sel = np.flatnonzero(keep)
                keep[sel[~np.isfinite(near)]] = False
            pts, pix = pts[keep], pix[keep]
        return Scene(observation, pts, found, pix, c.scene_normal_radius_mm)

    def ppf_model(self, obj_id: int) -> PpfModel:
        """The PPF table of ``obj_id``: its surface samples at ``ppf.model_voxel_frac_d`` x d."""
        if obj_id not in self._ppf:
            md = self.models.get(obj_id)
            self._ppf[obj_id] = cached_table(md.model, md.surface_points, md.surface_normals, self.config.ppf)
        return self._ppf[obj_id]

    def score(self, obj_id: int, pose: Pose, observation: Observation, normals: np.ndarray | None = None,
              plane=None) -> DepthScore:
        """Depth (+ ``normals``: observed normal map agreement) x (1 - outline continuation) x colour agreement
        (when RGB is given) x support plausibility (with the table ``plane``): a pose pasted onto some other
        surface of the scene scores low."""
        md = self.models.get(obj_id)
        m = md.model
        contact = None
        if plane is not None and self.config.contact:
            contact = (plane[0], plane[1], float((pose.apply(md.eval_points) @ plane[0]).min() + plane[1]))
        ds = self.scorer.score(obj_id, pose, observation.depth, observation.camera, m.diameter, None, normals, contact)
        col = (self.colour.score(obj_id, m, pose, observation.image, observation.depth, observation.camera)
               if self.config.use_colour else None)
        if col is not None:
            ds = replace(ds, score=ds.score * col, colour=col)
        if plane is not None:
            sup = self.support_plausibility(obj_id, pose, plane)
            ds = replace(ds, score=ds.score * sup, support=sup)
        return ds

    def support_plausibility(self, obj_id: int, pose: Pose, plane) -> float:
        """1 when the part rests on the table ``plane`` = (n, d): its lowest point within ``support_sink_frac_d``
        x d below and ``support_float_frac_d`` x d above the plane; falls off as exp(-(excess / (0.1 d))^2)
        beyond, down to ``support_floor`` (a part cannot sink into the table; in a table scene it does not float
        either). A limit of 0 is not checked."""
        c = self.config
        md = self.models.get(obj_id)
        d_mm = md.model.diameter
        n, d = plane
        low = float((pose.apply(md.eval_points) @ n).min() + d)
        ex = 0.0
        if c.support_sink_frac_d > 0:
            ex = max(ex, -low - c.support_sink_frac_d * d_mm)
        if c.support_float_frac_d > 0:
            ex = max(ex, low - c.support_float_frac_d * d_mm)
        return float(max(np.exp(-((ex / (0.1 * d_mm)) ** 2)), c.support_floor))

    def candidates(self, observation: Observation, obj_id: int, scene: Scene) -> list[tuple[Pose, DepthScore, str]]:
        """PPF voting over the search region -> pose clusters -> ICP on the heaviest (and the best pre-scored) ->
        score. Returns every refined hypothesis as (cam_from_obj, DepthScore, "ppf"), unsorted."""
        c = self.config
        md = self.models.get(obj_id)
        m = md.model
        if len(scene.points) < 10:
            return []
        pm = self.ppf_model(obj_id)
        scene_v = scene.voxelised(c.ppf.model_voxel_frac_d * m.diameter)
        nrm, plane = scene.normals, scene.plane
        hyps = self._in_front(pm.match_arrays(scene_v.points, scene_v.normals, c.refs,
                                              np.random.default_rng(obj_id + 7919 * c.seed)))
        syms = m.symmetries[:: max(1, len(m.symmetries) // 36)] if c.symmetric_clusters and m.symmetric else None
        clusters = cluster_poses(hyps, m.diameter, max_clusters=max(c.clusters, c.prescore), symmetries=syms)
        if c.prescore > c.clusters and c.prescore_top > 0:
            # the heaviest by votes plus the best of the next ones by the (pre-ICP) score
            rest = clusters[c.clusters :]
            pre = (self.point_scores(scene, obj_id, [q[0] for q in rest]) if c.fast else
                   [self.score(obj_id, q[0], observation, nrm, plane).score for q in rest])
            order = np.argsort(-np.asarray(pre), kind="stable")[: c.prescore_top]
            clusters = clusters[: c.clusters] + [rest[k] for k in order]
        else:
            clusters = clusters[: c.clusters]
        if not clusters:
            return []
        cands = self.refine_and_score(observation, obj_id, scene, [p for p, _ in clusters], "ppf")
        if not cands:
            p = clusters[0][0]
            cands.append((p, self.score(obj_id, p, observation, scene.normals, scene.plane), "ppf"))
        return cands

    def seen(self, scene: Scene, obj_id: int, pose: Pose, occlusion_tau_mm: float = 0.0) -> np.ndarray:
        """Indices of the model's ICP points (``point_set``) the camera sees at ``pose`` (``projective.visible``:
        a z-buffer of the points at the point spacing; the self-occlusion tolerance of ``ModelStore.visible_points``)
        and, with ``occlusion_tau_mm`` > 0, not hidden behind a nearer observed surface."""
        from partpose.estimators.coarse.registration.projective import visible

        md = self.models.get(obj_id)
        K = scene.observation.camera.K
        z = max(float(pose.t[2]), 100.0)
        cell = max(1.5 * md.voxel_mm * K[0, 0] / z, 1.0)
        vis = visible(md.point_set.points, md.point_set.normals, pose.R, pose.t, scene.depth64, K[0, 0], K[1, 1],
                      K[0, 2], K[1, 2], cell, max(2 * md.voxel_mm, 0.02 * md.model.diameter), occlusion_tau_mm)
        return np.flatnonzero(vis)

    def point_scores(self, scene: Scene, obj_id: int, poses) -> list[float]:
        """Render-free pre-score of each pose: fit^2 x coverage (``DepthScorer``'s, normals included, without rendering)
        of the model's ICP points seen at it (``projective.visible``, as ``seen``) against the observed depth, x the
        table support plausibility -- all poses in one compiled call (``projective.point_scores``)."""
        from partpose.estimators.coarse.registration.projective import point_scores

        if not poses:
            return []
        md = self.models.get(obj_id)
        c = self.config
        K = scene.observation.camera.K
        Rs = np.ascontiguousarray(np.stack([p.R for p in poses]), np.float64)
        ts = np.ascontiguousarray(np.stack([p.t for p in poses]), np.float64)
        cells = np.array([max(1.5 * md.voxel_mm * K[0, 0] / max(float(p.t[2]), 100.0), 1.0) for p in poses])
        got = point_scores(md.point_set.points, md.point_set.normals, Rs, ts, scene.depth64, scene.normals64,
                           K[0, 0], K[1, 1], K[0, 2], K[1, 2], cells, max(2 * md.voxel_mm, 0.02 * md.model.diameter),
                           c.score.tau(md.model.diameter), float(np.cos(np.radians(c.score.normal_deg))))
        out = []
        for p, (inl, viol, seen) in zip(poses, got, strict=True):
            if seen == 0:
                out.append(0.0)
                continue
            s = (inl / max(inl + viol, 1)) ** c.score.fit_power * inl / seen
            out.append(s * self.support_plausibility(obj_id, p, scene.plane) if scene.plane is not None else s)
        return out

    def refine_fast(self, observation: Observation, obj_id: int, scene: Scene, poses) -> list[tuple[Pose, float]]:
        """Each pose refined by projective ICP (``projective.icp_batch``, the hypotheses in parallel threads:
        ``icp_rounds`` rounds of the ``model.icp`` stages, the seen points found at the start of each round) against
        the search region's observed points within ``icp_radius_frac_d`` x d of its origin; occlusion-aware with
        ``icp_occlusion``. Returns (pose, its ``point_scores``) for every pose (a round with fewer than 6 pairs leaves
        it as it was, and ends its refinement)."""
        from partpose.estimators.coarse.registration.projective import icp_batch

        c, mc = self.config, self.models.config
        md = self.models.get(obj_id)
        m, vox = md.model, md.voxel_mm
        P, Nm = md.point_set.points, md.point_set.normals
        K = observation.camera.K
        tau = c.score.tau(m.diameter)
        dists = np.asarray(mc.icp.distances_factor, np.float64) * vox
        iters = np.asarray(mc.icp.iterations, np.int64)
        cur = [(p.R, p.t) for p in poses]
        live = list(range(len(poses)))
        for _ in range(c.icp_rounds):
            sel, idxs = [], []
            for k in live:
                idx = self.seen(scene, obj_id, Pose(*cur[k]), tau if c.icp_occlusion else 0.0)
                if len(idx) >= 6:
                    sel.append(k)
                    idxs.append(idx[:: -(-len(idx) // c.icp_points)])  # evenly thinned to at most icp_points
            if not sel:
                break
            start = np.concatenate([[0], np.cumsum([len(i) for i in idxs])]).astype(np.int64)
            allidx = np.concatenate(idxs)
            zs = np.array([max(poses[k].t[2], 100.0) for k in sel])
            win = np.minimum(np.ceil(dists[None] * K[0, 0] / zs[:, None]), c.icp_window_px).astype(np.int64)
            step = np.maximum(win // max(c.icp_window_samples, 1), 1).astype(np.int64)
            R, t, n = icp_batch(P[allidx], Nm[allidx], start, np.stack([cur[k][0] for k in sel]),
                                np.stack([cur[k][1] for k in sel]), scene.organised, scene.normals64, K[0, 0],
                                K[1, 1], K[0, 2], K[1, 2], np.stack([poses[k].t for k in sel]),
                                c.icp_radius_frac_d * m.diameter, dists, iters, mc.icp.tukey_factor, win, step)
            live = []
            for j, k in enumerate(sel):
                if n[j] >= 6:  # too few pairs: the pose as it was before this round, and no further round
                    cur[k] = (R[j], t[j])
                    live.append(k)
        done = [Pose(R, t).orthonormalized() for R, t in cur]
        return list(zip(done, self.point_scores(scene, obj_id, done), strict=True))

    def refine_and_score(self, observation: Observation, obj_id: int, scene: Scene, poses, tag: str
                         ) -> list[tuple[Pose, DepthScore, str]]:
        """Each pose ICP-refined (occlusion-aware with ``icp_occlusion``) against the search-region points within
        ``icp_radius_frac_d`` x d of it (poses with fewer than 10 such points are skipped), then scored. ``fast``:
        projective ICP (``refine_fast``); the ``rescore`` best by the point score go on, the ``polish`` best of them
        refined again by Open3D's ICP (``refine_points``), and only those are rendered and scored."""
        c = self.config
        if not c.fast:
            return [(p, self.score(obj_id, p, observation, scene.normals, scene.plane), tag)
                    for p in self.refine_points(observation, obj_id, scene, poses)]
        done = [p for p, _ in sorted(self.refine_fast(observation, obj_id, scene, poses), key=lambda q: -q[1])]
        done = done[: c.rescore]
        done = self.refine_points(observation, obj_id, scene, done[: c.polish], keep=True) + done[c.polish :]
        return [(p, self.score(obj_id, p, observation, scene.normals, scene.plane), tag) for p in done]

    def refine_points(self, observation: Observation, obj_id: int, scene: Scene, poses, keep: bool = False
                      ) -> list[Pose]:
        """Each pose refined by ``ModelStore.refine`` (Open3D point-to-plane ICP, a visibility render per round)
        against the search region's voxelised points within ``icp_radius_frac_d`` x d of it; poses with fewer than
        10 such points are left out (``keep``: returned as they are)."""
        from scipy.spatial import cKDTree

        c = self.config
        if not poses:  # (before the voxelisation: polish 0 asks for none)
            return []
        md = self.models.get(obj_id)
        m, vox = md.model, md.voxel_mm
        scene_icp = scene.voxelised(vox)
        if len(scene_icp.points) < 10:
            return list(poses) if keep else []
        tree = cKDTree(scene_icp.points)
        occ = observation.depth if c.icp_occlusion else None
        tau = c.score.tau(m.diameter)
        out = []
        for p in poses:
            idx = tree.query_ball_point(p.t, c.icp_radius_frac_d * m.diameter)
            if len(idx) < 10:
                if keep:
                    out.append(p)
                continue
            out.append(self.models.refine(obj_id, p, subset(scene_icp, idx), observation.camera, vox, None, occ, tau))
        return out
