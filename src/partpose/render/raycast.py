"""CPU depth rendering by ray casting (Open3D ``RaycastingScene``): many small depth-only renders inside a region
of interest, on machines without a GPU -- the registration estimator scores hypotheses and renders CAD view
templates with it; the synthetic depth scenes (``partpose.synth.depth_scenes``) render their ground truth with it.

The EGL renderer (``partpose.render.Renderer``) renders full frames with RGB; this one follows the same ideal
pinhole / pixel-centre convention: pixel (u, v) looks along ``K^-1 [u, v, 1]``, depth is z in mm, 0 = background.
"""

from __future__ import annotations

import numpy as np

from partpose.geometry.camera import Camera, project
from partpose.geometry.pose import Pose


def _rays(K: np.ndarray, u0: int, v0: int, w: int, h: int, stride: int = 1) -> np.ndarray:
    u, v = np.meshgrid(np.arange(u0, u0 + w, stride, dtype=np.float64), np.arange(v0, v0 + h, stride, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)  # (h, w, 3), z = 1 so ray parameter = depth


class RaycastRenderer:
    """Depth of one or several CAD models (``partpose.data.catalog.ObjectModel``, mm, object frame) seen by an
    ideal pinhole camera."""

    MEMO = 4  # renders kept by ``render_depth_roi``

    def __init__(self, max_faces: int | None = None):
        self.max_faces = max_faces  # decimate meshes above this (fast scoring); None = exact meshes
        self._meshes: dict = {}
        self._models: dict = {}
        self._scenes: dict = {}
        self._samples: dict = {}
        self._last: dict = {}  # the latest few ``render_depth_roi`` results by their exact arguments

    def add_model(self, model, key=None) -> None:
        """Register ``model`` under ``key`` (default ``model.obj_id``); a key already present is kept."""
        key = model.obj_id if key is None else key
        if key in self._meshes:
            return
        if self.max_faces is not None and len(model.faces) > self.max_faces:
            model = model.decimated(self.max_faces)
        self._models[key] = model
        self._meshes[key] = (np.asarray(model.vertices, np.float32), np.asarray(model.faces, np.uint32))

    def _scene(self, key):
        import open3d as o3d

        if key not in self._scenes:
            v, f = self._meshes[key]
            s = o3d.t.geometry.RaycastingScene()
            s.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
            self._scenes[key] = s
        return self._scenes[key]

    def roi(self, key, pose: Pose, camera: Camera, margin: int = 2) -> tuple[int, int, int, int] | None:
        """Pixel box (u0, v0, w, h) covering the projected model, clipped to the image; None when off-image."""
        v, _ = self._meshes[key]
        p = pose.apply(v[:: max(1, len(v) // 2000)])
        if np.any(p[:, 2] <= 1e-3):
            return 0, 0, camera.width, camera.height
        uv = project(p, camera.K)
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - margin
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + margin
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, camera.width - 1), min(v1, camera.height - 1)
        if u1 < u0 or v1 < v0:
            return None
        return int(u0), int(v0), int(u1 - u0 + 1), int(v1 - v0 + 1)

    def surface_samples(self, key, n: int = 2000) -> np.ndarray:
        """``n`` area-weighted surface points (object frame, mm) of the (decimated) model, seed 0; cached."""
        if (key, n) not in self._samples:
            self._samples[(key, n)] = self._models[key].sample_surface(n, seed=0)[0]
        return self._samples[(key, n)]

    def in_image_fraction(self, key, pose: Pose, camera: Camera) -> float:
        """Fraction of the model's surface (area-weighted samples) in front of the camera and inside the image."""
        p = pose.apply(self.surface_samples(key))
        front = p[:, 2] > 1e-3
        uv = project(np.where(front[:, None], p, (0.0, 0.0, 1.0)), camera.K)
        inside = (front & (uv[:, 0] >= -0.5) & (uv[:, 1] >= -0.5) & (uv[:, 0] < camera.width - 0.5)
                  & (uv[:, 1] < camera.height - 0.5))
        return float(inside.mean())

    def render_depth_roi(self, key, pose: Pose, camera: Camera, roi=None, stride: int = 1):
        """Depth (h, w) float32 of one model inside ``roi`` = (u0, v0, w, h) (default: its projected box),
        every ``stride``-th pixel (shape ``ceil(h / stride), ceil(w / stride)``).
        Returns (depth, roi); depth is None when the model is off-image. The depth is read-only: the latest
        ``MEMO`` renders are kept and handed out again for the same arguments (the mask-free score and its colour
        agreement render each hypothesis once between them, not twice)."""
        memo = (key, pose.R.tobytes(), pose.t.tobytes(), camera.K.tobytes(), camera.width, camera.height,
                None if roi is None else tuple(roi), stride)
        if memo in self._last:
            return self._last[memo]
        out = self._render_depth_roi(key, pose, camera, roi, stride)
        if out[0] is not None:
            out[0].flags.writeable = False
        if len(self._last) >= self.MEMO:
            self._last.pop(next(iter(self._last)))
        self._last[memo] = out
        return out

    def _render_depth_roi(self, key, pose: Pose, camera: Camera, roi, stride: int):
        import open3d as o3d

        roi = self.roi(key, pose, camera) if roi is None else roi
        if roi is None:
            return None, None
        u0, v0, w, h = roi
        d_cam = _rays(camera.K, u0, v0, w, h, stride)
        hh, ww = d_cam.shape[:2]
        d_cam = d_cam.reshape(-1, 3)
        Rt = pose.R.T
        d_obj = d_cam @ Rt.T  # R^T d
        o_obj = -Rt @ pose.t
        rays = np.concatenate([np.broadcast_to(o_obj, d_obj.shape), d_obj], axis=1).astype(np.float32)
        hit = self._scene(key).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        depth = np.where(np.isfinite(hit), hit, 0.0).astype(np.float32).reshape(hh, ww)
        return depth, roi

    def render_depth(self, key, pose: Pose, camera: Camera) -> np.ndarray:
        """Full-frame depth (H, W) of one model."""
        out = np.zeros((camera.height, camera.width), np.float32)
        d, roi = self.render_depth_roi(key, pose, camera)
        if d is not None:
            u0, v0, w, h = roi
            out[v0 : v0 + h, u0 : u0 + w] = d
        return out

    def render_scene(self, items, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Several models at once: ``items`` = [(key, cam_from_obj), ...] -> depth (H, W) float32 mm and
        instance map (H, W) int16 (index into ``items``, -1 = background)."""
        import open3d as o3d

        s = o3d.t.geometry.RaycastingScene()
        ids = []
        for key, pose in items:
            v, f = self._meshes[key]
            vc = pose.apply(v).astype(np.float32)
            ids.append(s.add_triangles(o3d.core.Tensor(vc), o3d.core.Tensor(f)))
        d = _rays(camera.K, 0, 0, camera.width, camera.height).reshape(-1, 3)
        rays = np.concatenate([np.zeros_like(d), d], axis=1).astype(np.float32)
        ans = s.cast_rays(o3d.core.Tensor(rays))
        hit = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        ok = np.isfinite(hit)
        depth = np.where(ok, hit, 0.0).astype(np.float32).reshape(camera.height, camera.width)
        lut = {g: i for i, g in enumerate(ids)}
        inst = np.full(gid.shape, -1, np.int16)
        for g, i in lut.items():
            inst[ok & (gid == g)] = i
        return depth, inst.reshape(camera.height, camera.width)
