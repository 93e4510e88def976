"""Small synthetic depth table scenes (seconds, CPU only) for testing and benchmarking depth-based estimators: CAD
models at known poses resting on a plane, depth by ray casting (``partpose.render.raycast``), Gaussian depth
noise whose sigma grows with z^2 like a structured-light / stereo sensor (Khoshelham and Elberink, "Accuracy and
Resolution of Kinect Depth Data for Indoor Mapping Applications"), random dropouts and dropouts along depth
discontinuities; visible masks and visibility fractions from the instance map. Full BOP datasets come from
``partpose synth``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat
from partpose.render.raycast import RaycastRenderer
from partpose.synth.sampling import random_rotation

LMO_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class NoiseConfig:
    """Depth sensor noise."""

    sigma_mm: float = 1.0  # Gaussian sigma at 1 m (mm); scales with (z / 1 m)^2
    dropout: float = 0.02  # fraction of pixels randomly lost
    edge_dropout: float = 0.5  # probability of losing a pixel on a depth discontinuity (> 10 mm jump)


@dataclass
class SynthScene:
    depth: np.ndarray  # (H, W) float32 mm, noisy
    camera: Camera
    obj_ids: list[int]
    poses: list[Pose]  # cam_from_obj per instance
    masks: list[np.ndarray]  # visible masks (H, W) bool
    visib: list[float]  # visible / unoccluded pixels per instance


def table_plane(size_mm: float = 2000.0) -> ObjectModel:
    """A square table (2 triangles, ``size_mm`` wide) in its own frame's z = 0 plane, normal +z."""
    h = size_mm / 2
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    return ObjectModel(0, v, np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.tile([[0, 0, 1]], (4, 1)).astype(np.float32),
                       info=compute_model_info(v))


def make_scene(models, rng, n_objects: int = 4, camera: Camera | None = None, distance_mm: float = 700.0,
               spread_mm: float = 120.0, noise: NoiseConfig = NoiseConfig(), renderer: RaycastRenderer | None = None,
               tilt_deg: float = 30.0) -> SynthScene:
    """Objects (random picks from ``models``, random rotations) resting roughly on a table plane seen from
    ``distance_mm`` with a camera tilted by ``tilt_deg``; objects may touch and occlude each other."""
    camera = camera or Camera(LMO_K, 640, 480)
    r = renderer or RaycastRenderer()
    r.add_model(table_plane(), "plane")
    for m in models:
        r.add_model(m, m.obj_id)
    # world: table z = 0; camera looking at the origin from a tilted direction
    tilt = np.radians(tilt_deg)
    az = rng.uniform(0, 2 * np.pi)
    eye = distance_mm * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    R_wc = look_at_rotmat(eye, np.zeros(3), (0, 0, 1) if tilt > 0.05 else (0, 1, 0))
    world_from_cam = Pose(R_wc, eye)
    cam_from_world = world_from_cam.inverse()
    items = [("plane", cam_from_world)]
    obj_ids, poses = [], []
    for _ in range(n_objects):
        m = models[rng.integers(len(models))]
        R = random_rotation(rng)
        lowest = float((m.vertices @ R.T)[:, 2].min())
        t = np.array([rng.uniform(-spread_mm, spread_mm), rng.uniform(-spread_mm, spread_mm), -lowest + 0.5])
        p = cam_from_world @ Pose(R, t)
        items.append((m.obj_id, p))
        obj_ids.append(m.obj_id)
        poses.append(p)
    depth, inst = r.render_scene(items, camera)
    masks, visib = [], []
    for i, (oid, p) in enumerate(zip(obj_ids, poses)):
        mk = inst == i + 1
        alone = r.render_depth(oid, p, camera) > 0
        masks.append(mk)
        visib.append(float(mk.sum()) / max(int(alone.sum()), 1))
    depth = add_noise(depth, rng, noise)
    return SynthScene(depth, camera, obj_ids, poses, masks, visib)


def add_noise(depth: np.ndarray, rng, noise: NoiseConfig) -> np.ndarray:
    """``depth`` (H, W) mm with ``noise``: Gaussian sigma_mm x (z / 1 m)^2, random and depth-edge dropouts (0)."""
    import cv2

    d = depth.astype(np.float64)
    valid = d > 0
    sigma = noise.sigma_mm * (d / 1000.0) ** 2
    out = np.where(valid, d + rng.normal(size=d.shape) * sigma, 0.0)
    drop = rng.random(d.shape) < noise.dropout
    if noise.edge_dropout > 0:
        dil = cv2.dilate(depth.astype(np.float32), np.ones((3, 3), np.uint8))
        ero = cv2.erode(np.where(valid, depth, 1e6).astype(np.float32), np.ones((3, 3), np.uint8))
        edge = (dil - ero) > 10.0
        drop |= edge & (rng.random(d.shape) < noise.edge_dropout)
    out[drop] = 0.0
    return out.astype(np.float32)
