"""View selection for masked registration: CAD depth templates rendered from a view sphere (x in-plane rotations)
and the observed crop are described by a normal-map descriptor; each template whose cosine similarity passes a
threshold votes for its viewpoint, the best-voted viewpoints give initial rotations (Algorithm 1, "object
discrimination and view selection", of "CAD-guided 6D pose estimation with deep learning in digital twin for
industrial collaborative robot manipulation"; that paper's DINOv2 descriptor is replaced by a classical one, a
learned encoder can replace ``NormalMapDescriptor``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat
from partpose.render.raycast import RaycastRenderer
from partpose.synth.sampling import inplane_rotation


def view_sphere(n: int) -> np.ndarray:
    """``n`` unit directions on a Fibonacci sphere (object-to-camera directions)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def normal_map(depth: np.ndarray, K: np.ndarray, u0: float = 0.0, v0: float = 0.0) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) from a depth crop whose top-left pixel is (u0, v0); 0 where invalid: the
    cross product of the central differences of the back-projected points, towards the camera
    (``scene_kernels.depth_normals``, compiled: 3x the numpy version's speed, the same floats)."""
    from partpose.estimators.coarse.registration.scene_kernels import depth_normals

    z = np.ascontiguousarray(depth, np.float64)
    return depth_normals(z, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(u0), float(v0))


class NormalMapDescriptor:
    """Classical view descriptor for Algorithm 1 when no network is trained: the normal map of the depth
    crop, square-resized to ``size`` x ``size`` (3 channels), flattened and L2-normalised."""

    def __init__(self, size: int = 24):
        self.size = size

    def __call__(self, depth_crop: np.ndarray, K: np.ndarray, u0: float, v0: float, mask_crop=None) -> np.ndarray:
        import cv2

        d = depth_crop.astype(np.float32)
        if mask_crop is not None:
            d = np.where(mask_crop, d, 0.0)
        n = normal_map(d, K, u0, v0).astype(np.float32)
        h, w = d.shape
        s = max(h, w)
        pad = np.zeros((s, s, 3), np.float32)
        pad[(s - h) // 2 : (s - h) // 2 + h, (s - w) // 2 : (s - w) // 2 + w] = n
        f = cv2.resize(pad, (self.size, self.size), interpolation=cv2.INTER_AREA).reshape(-1)
        return f / max(float(np.linalg.norm(f)), 1e-9)


@dataclass(frozen=True)
class ViewSelectionConfig:
    """Templates on a view sphere and cosine-similarity voting (Algorithm 1)."""

    n_views: int = 100  # viewpoints on the sphere
    n_inplane: int = 8  # in-plane rotations per viewpoint
    template_px: int = 48  # template render size (px); the object spans ~80 % of it
    threshold: float = 0.6  # a template votes for its viewpoint when its similarity exceeds this
    top_k: int = 6  # initial rotations returned


class ViewSelector:
    """Render CAD templates once per model; ``select(...)`` -> initial rotations (cam_from_obj R), best first."""

    def __init__(self, renderer: RaycastRenderer, config: ViewSelectionConfig = ViewSelectionConfig(),
                 descriptor: NormalMapDescriptor | None = None):
        self.renderer = renderer
        self.config = config
        self.descriptor = descriptor or NormalMapDescriptor()
        self._templates: dict = {}

    def templates(self, key, diameter: float):
        if key in self._templates:
            return self._templates[key]
        c = self.config
        px = c.template_px
        dist = 3.0 * diameter
        f = 0.8 * px * dist / diameter
        cam = Camera(np.array([[f, 0, (px - 1) / 2], [0, f, (px - 1) / 2], [0, 0, 1]]), px, px)
        Rs, descs, views = [], [], []
        for vi, d in enumerate(view_sphere(c.n_views)):
            up = (0, 0, 1) if abs(d[2]) < 0.95 else (0, 1, 0)
            R_wc = look_at_rotmat(d * dist, np.zeros(3), up)  # obj_from_cam
            R0 = R_wc.T
            for k in range(c.n_inplane):
                R = inplane_rotation(2 * np.pi * k / c.n_inplane) @ R0
                depth = self.renderer.render_depth(key, Pose(R, [0, 0, dist]), cam)
                descs.append(self.descriptor(depth, cam.K, 0, 0))
                Rs.append(R)
                views.append(vi)
        out = (np.asarray(Rs), np.asarray(descs, np.float32), np.asarray(views))
        self._templates[key] = out
        return out

    def select(self, key, diameter: float, depth: np.ndarray, mask: np.ndarray, camera: Camera,
               ranks: tuple[int, int] | None = None) -> list[np.ndarray]:
        """Initial rotations of the viewpoints ranked ``ranks[0]:ranks[1]`` (default ``0:top_k``)."""
        v, u = np.nonzero(mask & (depth > 0))
        if len(v) == 0:
            return []
        u0, v0, u1, v1 = u.min(), v.min(), u.max() + 1, v.max() + 1
        # square crop around the mask centre so that the scale matches the templates' framing
        z = float(np.median(depth[v, u]))
        side = int(np.ceil(diameter * camera.fx / (0.8 * z)))  # the templates frame the object at 80 %
        cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
        a0, b0 = int(round(cu - side / 2)), int(round(cv - side / 2))
        crop = np.zeros((side, side), np.float32)
        mc = np.zeros((side, side), bool)
        ya, yb = max(b0, 0), min(b0 + side, depth.shape[0])
        xa, xb = max(a0, 0), min(a0 + side, depth.shape[1])
        crop[ya - b0 : yb - b0, xa - a0 : xb - a0] = depth[ya:yb, xa:xb]
        mc[ya - b0 : yb - b0, xa - a0 : xb - a0] = mask[ya:yb, xa:xb]
        q = self.descriptor(crop, camera.K, a0, b0, mc)
        Rs, descs, views = self.templates(key, diameter)
        sim = descs @ q
        # voting (Algorithm 1): each template above threshold votes for its viewpoint; ties -> best similarity
        votes = np.bincount(views[sim > self.config.threshold], minlength=views.max() + 1)
        best_sim = np.full(views.max() + 1, -1.0)
        np.maximum.at(best_sim, views, sim)
        order = np.lexsort((-best_sim, -votes))
        out = []
        a, b = ranks if ranks is not None else (0, self.config.top_k)
        for vi in order[a:b]:
            j = np.flatnonzero(views == vi)
            out.append(Rs[j[np.argmax(sim[j])]])
        return out
