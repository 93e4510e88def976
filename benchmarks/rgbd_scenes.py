"""Synthetic RGB-D table scenes for ``bench_registration.py compare``: LM-O parts and the code-made shapes
(``partpose.synth.shapes``: thin bracket, tall bottle with a label bump, small nut, colourless housing) dropped on a
table by ``partpose synth --scene table`` (pybullet, domain-randomised RGB, distractor primitives that are not in
the catalog), in two sensor variants:

- ``kinect``: the generator's ``depth_noisy`` (axial noise growing with z^2, disparity quantisation, edge and blob
  dropouts; ``synth.randomize.sensor_depth``), registered to the colour camera;
- ``realsense``: from the clean depth, a RealSense-D4xx-like frame: the depth is seen by a depth camera 15 mm
  beside the colour camera with other intrinsics (x 0.92), holes where the IR stereo pair does not see a surface
  (the band beside every near edge, 50 mm baseline), the same sensor noise, then **reprojected to the colour
  camera** (z-buffered splatting, like ``rs2::align``), which opens holes where the colour camera sees what the
  depth camera did not.

Everything is a function of the seed; the data go to a cache folder (default ``/tmp/partpose-bench/scenes-<key>``),
made once, never committed.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class SceneSetConfig:
    """The synthetic scene set: ``n_scenes`` images (``views_per_scene`` camera views per physics arrangement of
    ``parts_per_scene`` distinct catalog parts and ``distractors`` (min, max) primitives), every
    ``realsense_every``-th one (1-based odd ones by default) in the RealSense-like variant."""

    n_scenes: int = 24
    seed: int = 0
    parts_per_scene: int = 5
    views_per_scene: int = 2
    distractors: tuple[int, int] = (2, 4)
    realsense_every: int = 2  # scene i is "realsense" when i % realsense_every == 1


@dataclass(frozen=True)
class RealSenseConfig:
    """RealSense-like depth: depth camera ``depth_from_colour_x_mm`` beside the colour camera, focal lengths x
    ``depth_focal_scale``; IR stereo baseline ``stereo_baseline_mm`` (occlusion band); shadows only where the
    disparity jump exceeds ``min_jump_px``."""

    depth_from_colour_x_mm: float = 15.0
    depth_focal_scale: float = 0.92
    stereo_baseline_mm: float = 50.0
    min_jump_px: float = 1.0


@dataclass
class SceneFrame:
    """One benchmark frame: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 mm in the colour camera, ``gts``
    [(obj_id, cam_from_obj, visib_fract)]."""

    name: str
    variant: str
    rgb: np.ndarray
    depth: np.ndarray
    camera: Camera
    gts: list[tuple[int, Pose, float]]


def shapes_module():
    """``partpose.synth.shapes``, or this checkout's copy of it when the imported partpose (another checkout, via
    PYTHONPATH) has none."""
    try:
        from partpose.synth import shapes
    except ImportError:
        import importlib.util
        import sys

        path = Path(__file__).resolve().parents[1] / "src" / "partpose" / "synth" / "shapes.py"
        spec = importlib.util.spec_from_file_location("partpose_bench_shapes", path)
        shapes = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = shapes
        spec.loader.exec_module(shapes)
    return shapes


def _key(cfg: SceneSetConfig, models_dir: Path) -> str:
    names = sorted(p.name for p in Path(models_dir).glob("obj_*.ply"))
    return hashlib.sha1(json.dumps([asdict(cfg), names]).encode()).hexdigest()[:10]


def mixed_models(out_dir, lmo_models) -> Path:
    """A BOP models folder: LM-O's meshes (symlinks) + the code-made shapes 101-104 (made once)."""
    write_models = shapes_module().write_models

    out = Path(out_dir)
    if not (out / "models_info.json").exists():
        write_models(out, link_from=lmo_models)
    return out


def make_scene_set(cache: Path, lmo_models: Path, cfg: SceneSetConfig = SceneSetConfig()) -> Path:
    """Generate (or reuse) the scene set under ``cache``; returns the BOP dataset root (``models/`` inside)."""
    from partpose.synth.engine import SynthSettings, generate

    models = mixed_models(Path(cache) / "models", lmo_models)
    root = Path(cache) / f"scenes-{_key(cfg, models)}"
    settings = SynthSettings(scene="table", seed=cfg.seed, views_per_scene=cfg.views_per_scene,
                             parts_per_scene=cfg.parts_per_scene, distractors=cfg.distractors, depth_noise=True,
                             rgb_ext=".png")
    done = root / "train_synth"
    n_have = len(list(done.glob("*/rgb/*.png"))) if done.is_dir() else 0
    if n_have < cfg.n_scenes:
        generate(models, root, cfg.n_scenes, settings, workers=1, progress=False)
    return root


def _splat(uv: np.ndarray, z: np.ndarray, w: int, h: int, rel_tol: float = 0.015) -> np.ndarray:
    """Z-buffer (H, W) of points at pixel coordinates ``uv`` (N, 2, float) with depth ``z`` (N,), each written
    to the 2 x 2 pixels around it (no cracks when the footprint grows a little): the front surface is the nearest
    value, and the pixel gets the mean of the values within ``rel_tol`` x z of it (the plain minimum would pull
    a slanted surface ~1 px towards the camera, -5 mm at 1.5 m); 0 = empty."""
    us, vs, zs = [], [], []
    u0, v0 = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)  # pixel p: uv in [p-1, p+1)
    for du in (0, 1):
        for dv in (0, 1):
            u, v = u0 + du, v0 + dv
            ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            us.append(u[ok])
            vs.append(v[ok])
            zs.append(z[ok])
    idx = np.concatenate(vs) * w + np.concatenate(us)
    zz = np.concatenate(zs).astype(np.float64)
    front = np.full(h * w, np.inf)
    np.minimum.at(front, idx, zz)
    near = zz <= front[idx] * (1.0 + rel_tol)
    acc = np.bincount(idx[near], zz[near], minlength=h * w)
    cnt = np.bincount(idx[near], minlength=h * w)
    out = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)
    return out.reshape(h, w).astype(np.float32)


def _project(depth: np.ndarray, cam_from: Camera, to_from_from: np.ndarray, cam_to: Camera) -> np.ndarray:
    """Depth image (mm) of camera ``cam_from`` re-rendered in camera ``cam_to`` (``to_from_from`` 4x4, mm)."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    x = (u + 0.0 - cam_from.K[0, 2]) * z / cam_from.K[0, 0]
    y = (v + 0.0 - cam_from.K[1, 2]) * z / cam_from.K[1, 1]
    p = np.c_[x, y, z] @ to_from_from[:3, :3].T + to_from_from[:3, 3]
    front = p[:, 2] > 1.0
    p = p[front]
    uv = np.c_[cam_to.K[0, 0] * p[:, 0] / p[:, 2] + cam_to.K[0, 2], cam_to.K[1, 1] * p[:, 1] / p[:, 2] + cam_to.K[1, 2]]
    return _splat(uv, p[:, 2], cam_to.width, cam_to.height)


def stereo_occlusion(depth: np.ndarray, fx: float, baseline_mm: float, min_jump_px: float = 1.0) -> np.ndarray:
    """(H, W) bool: pixels of the left IR camera's ``depth`` (mm) that the right camera (``baseline_mm`` to +x)
    cannot see: a pixel is hidden when a nearer pixel to its right lands at or left of it in the right image
    (running minimum of u - disparity from the right)."""
    h, w = depth.shape
    disp = np.where(depth > 0, fx * baseline_mm / np.maximum(depth, 1.0), 0.0)
    ur = np.arange(w)[None, :] - disp  # right-image column
    ur = np.where(depth > 0, ur, np.inf)
    run = np.minimum.accumulate(ur[:, ::-1], axis=1)[:, ::-1]  # min over u' >= u
    right_min = np.concatenate([run[:, 1:], np.full((h, 1), np.inf)], axis=1)  # min over u' > u
    return (depth > 0) & (ur > right_min + min_jump_px)


def realsense_depth(depth_clean: np.ndarray, camera: Camera, rng: np.random.Generator,
                    cfg: RealSenseConfig = RealSenseConfig()) -> np.ndarray:
    """RealSense-like depth (H, W) mm in the colour ``camera`` from a clean depth rendered in that camera."""
    from partpose.synth.randomize import sensor_depth

    K = camera.K.copy()
    K[0, 0] *= cfg.depth_focal_scale
    K[1, 1] *= cfg.depth_focal_scale
    dcam = Camera(K, camera.width, camera.height)
    depth_from_colour = np.eye(4)
    depth_from_colour[0, 3] = -cfg.depth_from_colour_x_mm  # depth camera at +x of the colour camera
    d = _project(depth_clean, camera, depth_from_colour, dcam)
    d = np.where(stereo_occlusion(d, K[0, 0], cfg.stereo_baseline_mm, cfg.min_jump_px), 0.0, d).astype(np.float32)
    d = sensor_depth(d, rng)
    return _project(d, dcam, np.linalg.inv(depth_from_colour), camera)


def load_frames(root: Path, cfg: SceneSetConfig = SceneSetConfig(), min_visib: float = 0.0) -> list[SceneFrame]:
    """The first ``cfg.n_scenes`` images of the set at ``root`` (``make_scene_set``), variants as in ``cfg``."""
    from partpose.data.bop import BopDataset
    from partpose.data.io import read_depth
    from partpose.synth.sampling import image_rng

    ds = BopDataset(root, "train_synth")
    out: list[SceneFrame] = []
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            i = len(out)
            if i >= cfg.n_scenes:
                return out
            cam = ds.camera(sid, im)
            variant = "realsense" if cfg.realsense_every and i % cfg.realsense_every == 1 else "kinect"
            if variant == "kinect":
                depth = read_depth(ds.image_path(sid, im, "depth_noisy"), ds.depth_scale(sid, im))
            else:
                clean = read_depth(ds.image_path(sid, im, "depth"), ds.depth_scale(sid, im))
                depth = realsense_depth(clean, cam, image_rng(cfg.seed, i, 1001))
            gts = [(g.obj_id, g.cam_from_obj, float((g.info or {}).get("visib_fract", 1.0))) for g in ds.gt(sid, im)]
            out.append(SceneFrame(f"synth {i:02d}", variant, ds.rgb(sid, im), depth.astype(np.float32), cam,
                                  [g for g in gts if g[2] >= min_visib]))
    return out
