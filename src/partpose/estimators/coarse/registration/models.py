"""Per-model data shared by the masked and mask-free pipelines: surface samples, the FPFH point set, the ray-cast
mesh, the model points visible from a pose, and ICP against them. All mm; poses are ``cam_from_obj``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.estimators.coarse.registration.points import FeatureConfig, PointSet, cloud, fpfh_features, make_point_set
from partpose.estimators.coarse.registration.scoring import DepthScorer
from partpose.estimators.coarse.registration.strategies import Icp, IcpConfig
from partpose.estimators.common.depth import CloudConfig
from partpose.geometry.camera import Camera, project
from partpose.geometry.pose import Pose
from partpose.render.raycast import RaycastRenderer


@dataclass(frozen=True)
class ModelConfig:
    """CAD model preparation and the ICP refinement both pipelines use."""

    voxel_frac_d: float = 0.04  # voxel = this fraction of the model diameter ...
    voxel_min_mm: float = 2.5  # ... clamped to [min, max] mm
    voxel_max_mm: float = 8.0
    surface_points: int = 20000  # surface samples of the CAD model before downsampling
    render_max_faces: int | None = 6000  # CAD meshes decimated to this for scoring renders (None: exact)
    icp: IcpConfig = IcpConfig()  # refinement
    refine_rounds: int = 2  # ICP rounds, each re-rendering the visible model points


@dataclass(frozen=True)
class ModelData:
    """One prepared model: the ObjectModel, its voxel (mm), the downsampled FPFH ``point_set``, the raw surface
    samples (N, 3) and their normals, and ~1000 of them for pose distances (``eval_points``)."""

    model: object
    voxel_mm: float
    point_set: PointSet
    surface_points: np.ndarray
    surface_normals: np.ndarray

    @property
    def eval_points(self) -> np.ndarray:
        return self.surface_points[:: max(1, len(self.surface_points) // 1000)]


class ModelStore:
    """``catalog`` models prepared once (``get``), with the ray caster that renders them (key: obj_id)."""

    def __init__(self, catalog, config: ModelConfig = ModelConfig()):
        self.catalog = catalog
        self.config = config
        self.renderer = RaycastRenderer(max_faces=config.render_max_faces)
        self._data: dict[int, ModelData] = {}

    def voxel(self, diameter: float) -> float:
        """Voxel (mm) for a model of ``diameter`` mm."""
        c = self.config
        return float(np.clip(c.voxel_frac_d * diameter, c.voxel_min_mm, c.voxel_max_mm))

    def get(self, obj_id: int) -> ModelData:
        if obj_id not in self._data:
            m = self.catalog[obj_id]
            self.renderer.add_model(m, obj_id)
            vox = self.voxel(m.diameter)
            pts, nrm = m.sample_surface(self.config.surface_points, seed=0)
            # FPFH features only when a masked registration asks (``with_features``): the mask-free search never does
            ps = make_point_set(pts, nrm, FeatureConfig(vox), fpfh=False)
            self._data[obj_id] = ModelData(m, vox, ps, pts, nrm)
        return self._data[obj_id]

    def with_features(self, obj_id: int) -> ModelData:
        """``get`` with the point set's FPFH features computed (once)."""
        md = self.get(obj_id)
        if md.point_set.fpfh is None and len(md.point_set):
            md.point_set.fpfh = fpfh_features(md.point_set.pcd, FeatureConfig(md.voxel_mm))
        return md

    def visible_points(self, obj_id: int, pose: Pose, camera: Camera, voxel: float, depth: np.ndarray | None = None,
                       tau_mm: float = 0.0) -> PointSet | None:
        """The model points (object frame, with normals) seen from the camera at ``pose``: front-facing and not
        self-occluded in the rendered depth -- the rendered-view cloud of the view-selection paper's Algorithm 1.
        With the observed ``depth`` (H, W) mm, points behind a nearer observed surface (an occluder, by more than
        ``tau_mm``) are left out too, so that ICP does not pull the model onto the occluder. None: < 6 points."""
        md = self.get(obj_id)
        st = 2
        d, roi = self.renderer.render_depth_roi(obj_id, pose, camera, stride=st)
        if d is None or not np.any(d > 0):
            return None
        P, N = md.point_set.points, md.point_set.normals
        pc = pose.apply(P)
        front = np.einsum("ij,ij->i", N @ pose.R.T, pc) < 0
        uv = project(pc, camera.K)
        u0, v0, w, h = roi
        iu = np.clip(np.round((uv[:, 0] - u0) / st).astype(int), 0, d.shape[1] - 1)
        iv = np.clip(np.round((uv[:, 1] - v0) / st).astype(int), 0, d.shape[0] - 1)
        rd = d[iv, iu]
        vis = front & (rd > 0) & (pc[:, 2] <= rd + max(2 * voxel, 0.02 * md.model.diameter))
        if depth is not None:
            u = np.clip(np.round(uv[:, 0]).astype(int), 0, camera.width - 1)
            v = np.clip(np.round(uv[:, 1]).astype(int), 0, camera.height - 1)
            zo = depth[v, u]
            occ = vis & (zo > 0) & (zo < pc[:, 2] - tau_mm)
            if np.count_nonzero(vis & ~occ) >= max(6, 0.2 * np.count_nonzero(vis)):
                vis &= ~occ
        idx = np.flatnonzero(vis)
        if len(idx) < 6:
            return None
        return PointSet(cloud(P[idx], N[idx]))

    def refine(self, obj_id: int, init: Pose, target: PointSet, camera: Camera, voxel: float,
               icp: IcpConfig | None = None, depth: np.ndarray | None = None, tau_mm: float = 0.0) -> Pose:
        """``refine_rounds`` point-to-plane ICP rounds against ``target`` (camera frame), each with the model points
        visible at the current pose (and, with the observed ``depth``, not hidden behind it: occlusion-aware)."""
        run = Icp(icp or self.config.icp)
        pose = init
        for _ in range(self.config.refine_rounds):
            src = self.visible_points(obj_id, pose, camera, voxel, depth, tau_mm)
            if src is None or len(src) < 6:
                break
            pose = run.run(src, target, pose, voxel).transformation
        return pose


class Pipeline:
    """What the masked and mask-free pipelines share: the ``models`` store, their ``config`` (with a ``score``
    DepthScoreConfig), the depth back-projection config ``cloud`` and a ``scorer`` (DepthScorer)."""

    def __init__(self, models: ModelStore, config, cloud: CloudConfig = CloudConfig()):
        self.models = models
        self.config = config
        self.cloud = cloud
        self.scorer = DepthScorer(models.renderer, config.score)
