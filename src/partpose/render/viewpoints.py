"""Sparse viewpoint model of a CAD part: per view direction, contour points + normals and visible surface points +
normals, in the object frame. Built once by rendering the model from a sphere of views and cached on disk.

After "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World" (Stoiber et al., IJCV 2022):
the region term needs, for the current pose, points on the projected silhouette and their outward normals; they
are taken from the pre-rendered view closest to the current viewing direction instead of rendering every
iteration. "Iterative Corresponding Geometry" (Stoiber et al., CVPR 2022) adds visible surface points for the
depth term.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat

FORMAT_VERSION = 2


@dataclass(frozen=True)
class ViewpointConfig:
    """``n_views`` directions on a Fibonacci sphere; per view ``n_contour`` silhouette points and ``n_surface``
    visible surface points; rendered at ``image_px`` square with the object spanning ~80 % of it."""

    n_views: int = 2000
    distance_frac_d: float = 8.0  # camera distance: silhouettes as seen from a typical working distance
    n_contour: int = 200
    n_surface: int = 200
    image_px: int = 256
    surface_samples: int = 30000
    seed: int = 0
    n_interior: int = 0  # > 0: also this many interior edge points per view (creases, self-occlusion and
    # vertex-colour edges inside the silhouette; the refiner's optional interior edge term); 0: none (and the cache
    # key of the models without them is unchanged)
    interior_crease_deg: float = 35.0  # normal change across a crease (degrees, between pixels 2 px apart)
    interior_colour_canny: tuple[int, int] = (40, 90)  # Canny thresholds on the flat-lit vertex colours
    interior_depth_frac_d: float = 0.04  # a depth step between neighbouring pixels above this x d: an inner
    # occluding contour


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly on the sphere (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@dataclass(eq=False)
class SparseViewpointModel:
    """Arrays per view ``v`` (object frame, mm): ``view_dirs[v]`` unit vector from the object centre towards the
    camera; ``contour_pts/normals[v]`` (N, 3) silhouette points and outward normals (perpendicular to the view
    direction); ``fg_dist_mm/bg_dist_mm[v]`` (N,) how far the silhouette continues inside / the background
    outside along the normal before another contour (SRT3D's continuous distances; lines are cut there);
    ``surface_pts/normals[v]`` (M, 3) visible surface points and outward normals. ``centre`` (3,) the bounding-box
    centre, ``diameter_mm``. Optional (``ViewpointConfig.n_interior`` > 0): ``interior_pts/normals[v]`` (E, 3)
    points on the model's edges inside its silhouette and their directions across the edge (perpendicular to the
    view direction, sign arbitrary), ``interior_count[v]`` how many of the E are real (the rest repeat them)."""

    obj_id: int
    diameter_mm: float
    centre: np.ndarray
    view_dirs: np.ndarray
    contour_pts: np.ndarray
    contour_normals: np.ndarray
    fg_dist_mm: np.ndarray
    bg_dist_mm: np.ndarray
    surface_pts: np.ndarray
    surface_normals: np.ndarray
    build_s: float = 0.0
    interior_pts: np.ndarray | None = None
    interior_normals: np.ndarray | None = None
    interior_count: np.ndarray | None = None

    def closest_view(self, cam_from_obj: Pose) -> int:
        """Index of the view whose direction is closest to the direction from the object centre to the camera."""
        cam_in_obj = -cam_from_obj.R.T @ cam_from_obj.t - self.centre
        d = cam_in_obj / max(np.linalg.norm(cam_in_obj), 1e-9)
        return int(np.argmax(self.view_dirs @ d))

    def save(self, path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, version=FORMAT_VERSION, obj_id=self.obj_id, diameter_mm=self.diameter_mm,
                            centre=self.centre, view_dirs=self.view_dirs, contour_pts=self.contour_pts,
                            contour_normals=self.contour_normals, fg_dist_mm=self.fg_dist_mm,
                            bg_dist_mm=self.bg_dist_mm, surface_pts=self.surface_pts,
                            surface_normals=self.surface_normals, build_s=self.build_s,
                            **({} if self.interior_pts is None else {
                                "interior_pts": self.interior_pts, "interior_normals": self.interior_normals,
                                "interior_count": self.interior_count}))
        os.replace(tmp, path)  # atomic: a reader never sees half a file

    @classmethod
    def load(cls, path) -> SparseViewpointModel:
        with np.load(path) as z:
            if int(z["version"]) != FORMAT_VERSION:
                raise ValueError(f"{path}: viewpoint model format {int(z['version'])}, expected {FORMAT_VERSION}")
            inner = [z[k] if k in z.files else None for k in ("interior_pts", "interior_normals", "interior_count")]
            return cls(int(z["obj_id"]), float(z["diameter_mm"]), z["centre"], z["view_dirs"], z["contour_pts"],
                       z["contour_normals"], z["fg_dist_mm"], z["bg_dist_mm"], z["surface_pts"], z["surface_normals"],
                       float(z["build_s"]), *inner)


def _resample_closed(poly: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed polyline (K, 2) -> ``n`` points equally spaced by arc length and their unit tangents."""
    seg = np.roll(poly, -1, axis=0) - poly
    L = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    s = (np.arange(n) + 0.5) * cum[-1] / n
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(poly) - 1)
    a = (s - cum[k]) / np.maximum(L[k], 1e-9)
    pts = poly[k] + a[:, None] * seg[k]
    # tangent from a few points either side (pixel contours are jagged)
    step = max(cum[-1] / n, 1.0) * 1.5
    idx_f = np.clip(np.searchsorted(cum, (s + step) % cum[-1], side="right") - 1, 0, len(poly) - 1)
    idx_b = np.clip(np.searchsorted(cum, (s - step) % cum[-1], side="right") - 1, 0, len(poly) - 1)
    tan = poly[idx_f] - poly[idx_b]
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    return pts, tan


def build_viewpoint_model(model, config: ViewpointConfig = ViewpointConfig(), renderer=None,
                          progress=None) -> SparseViewpointModel:
    """Render ``model`` (``partpose.data.catalog.ObjectModel``) from ``config.n_views`` directions and extract
    contour and surface points per view. ``progress(done, total)`` is called every 100 views."""
    import cv2

    from partpose.render import Renderer
    from partpose.render.lighting import Lighting

    t0 = time.perf_counter()
    v = np.asarray(model.vertices, np.float64)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    diameter = float(model.diameter)
    S = config.image_px
    dist = config.distance_frac_d * diameter
    f = 0.8 * S * dist / diameter  # the object spans 80 % of the view
    cam = Camera(np.array([[f, 0, S / 2 - 0.5], [0, f, S / 2 - 0.5], [0, 0, 1.0]]), S, S)
    own = renderer is None
    r = Renderer(S, S) if own else renderer
    key = ("viewpoints", model.obj_id)
    if not r.has_model(key):
        r.add_model(model, key)
    pts_s, nrm_s = model.sample_surface(config.surface_samples, seed=config.seed)
    rng = np.random.default_rng(config.seed)
    dirs = fibonacci_sphere(config.n_views)
    V, N, M = len(dirs), config.n_contour, config.n_surface
    c_pts = np.zeros((V, N, 3), np.float32)
    c_nrm = np.zeros((V, N, 3), np.float32)
    fg_d = np.zeros((V, N), np.float32)
    bg_d = np.zeros((V, N), np.float32)
    march = np.arange(1, S)[None, :, None]  # px along the normal
    s_pts = np.zeros((V, M, 3), np.float32)
    s_nrm = np.zeros((V, M, 3), np.float32)
    E = config.n_interior
    flat = Lighting(ambient=1.0, lights=[])  # the vertex colours as they are
    rng_e = np.random.default_rng(config.seed + 1)  # its own draws: the contour and surface points stay the same
    i_pts, i_nrm, i_cnt = np.zeros((V, E, 3), np.float32), np.zeros((V, E, 3), np.float32), np.zeros(V, np.int32)
    K = cam.K
    for i, d in enumerate(dirs):
        eye = centre + d * dist
        up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.99 else (0.0, 1.0, 0.0)
        obj_from_cam_R = look_at_rotmat(eye, centre, up)
        cam_from_obj = Pose(obj_from_cam_R, eye).inverse()
        if E > 0:
            out = r.render([(key, cam_from_obj)], cam, masks=False, lights=flat)
            depth = out.depth
            pix_e, nrm_e = interior_edges(depth, out.rgb, f, diameter, E, config, rng_e)
            if len(pix_e):
                pi = np.round(pix_e).astype(int)
                # the nearer side of an edge (at an inner occluding contour the farther one is hidden)
                zmin = -cv2.dilate(np.where(depth > 0, -depth, -np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
                z = zmin[pi[:, 1], pi[:, 0]]
                xc = np.stack([(pix_e[:, 0] - K[0, 2]) * z / f, (pix_e[:, 1] - K[1, 2]) * z / f, z], axis=1)
                k = len(pix_e)
                sel = np.arange(E) % k
                i_pts[i] = (xc @ obj_from_cam_R.T + eye)[sel].astype(np.float32)
                i_nrm[i] = (np.concatenate([nrm_e, np.zeros((k, 1))], axis=1) @ obj_from_cam_R.T)[sel].astype(np.float32)
                i_cnt[i] = k
        else:
            depth = r.render_depth([(key, cam_from_obj)], cam)
        mask = (depth > 0).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if contours:
            poly = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
            pix, tan = _resample_closed(poly, N)
            nrm2 = np.stack([tan[:, 1], -tan[:, 0]], axis=1)
            # outward: the pixel 2 px along the normal must be background
            probe = np.round(pix + 2.0 * nrm2).astype(int)
            probe = np.clip(probe, 0, S - 1)
            inside = mask[probe[:, 1], probe[:, 0]] > 0
            if inside.mean() > 0.5:
                nrm2 = -nrm2
            pi = np.clip(np.round(pix).astype(int), 0, S - 1)
            z = depth[pi[:, 1], pi[:, 0]]
            # contour pixels of a grazing surface may read 0 after rounding: use the nearest depth inside
            if np.any(z <= 0):
                zz = cv2.dilate(np.where(depth > 0, depth, 0).astype(np.float32), np.ones((3, 3), np.uint8))
                z = np.where(z > 0, z, zz[pi[:, 1], pi[:, 0]])
            z = np.where(z > 0, z, dist)
            xc = np.stack([(pix[:, 0] - K[0, 2]) * z / f, (pix[:, 1] - K[1, 2]) * z / f, z], axis=1)
            R_oc = obj_from_cam_R
            c_pts[i] = (xc @ R_oc.T + eye).astype(np.float32)
            n3 = np.concatenate([nrm2, np.zeros((N, 1))], axis=1)
            c_nrm[i] = (n3 @ R_oc.T).astype(np.float32)
            # continuous distances: first pixel along -n that leaves the mask, along +n that enters it
            for sign, dst, want in ((-1.0, fg_d, 0), (1.0, bg_d, 1)):
                q = np.round(pix[:, None, :] + sign * march * nrm2[:, None, :]).astype(int)
                off = (q[..., 0] < 0) | (q[..., 0] >= S) | (q[..., 1] < 0) | (q[..., 1] >= S)
                val = mask[np.clip(q[..., 1], 0, S - 1), np.clip(q[..., 0], 0, S - 1)]
                hit = (val == want) & ~off
                first = np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, S)  # S: never (the image edge)
                dst[i] = first * z / f
        # visible surface samples: in front of the rendered depth and facing the camera
        pc = cam_from_obj.apply(pts_s)
        uv = pc[:, :2] / pc[:, 2:3] * f + K[0, 2]
        ui = np.round(uv).astype(int)
        ok = (ui[:, 0] >= 0) & (ui[:, 0] < S) & (ui[:, 1] >= 0) & (ui[:, 1] < S)
        zr = np.zeros(len(pc))
        zr[ok] = depth[ui[ok, 1], ui[ok, 0]]
        facing = (nrm_s @ cam_from_obj.R.T * pc).sum(axis=1) < 0
        vis = ok & (zr > 0) & (np.abs(pc[:, 2] - zr) < 0.01 * diameter + 0.5) & facing
        idx = np.flatnonzero(vis)
        if len(idx):
            pick = rng.choice(idx, M, replace=len(idx) < M)
            s_pts[i] = pts_s[pick]
            s_nrm[i] = nrm_s[pick]
        if progress is not None and (i + 1) % 100 == 0:
            progress(i + 1, V)
    if own:
        r.release()
    inner = (i_pts, i_nrm, i_cnt) if E > 0 else (None, None, None)
    return SparseViewpointModel(int(model.obj_id), diameter, centre, dirs.astype(np.float32), c_pts, c_nrm,
                                fg_d, bg_d, s_pts, s_nrm, time.perf_counter() - t0, *inner)


def interior_edges(depth: np.ndarray, rgb: np.ndarray, f: float, diameter: float, n: int, config: ViewpointConfig,
                   rng) -> tuple[np.ndarray, np.ndarray]:
    """Edge pixels inside the silhouette of one rendered view: inner occluding contours (depth steps), creases
    (normals from the depth image turning by more than ``interior_crease_deg``) and vertex-colour edges (Canny
    on the flat-lit colours, per channel); at least 3 px from the silhouette. -> up to ``n`` pixels (k, 2) drawn
    at random and their unit directions across the edge (k, 2), from the second moments of the edge pixels
    around each (edges that are not locally straight are left out)."""
    import cv2

    mask = depth > 0
    inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0  # >= 3 px inside
    z = np.where(mask, depth, 0).astype(np.float32)
    edge = np.zeros_like(mask)
    edge[:-1] |= np.abs(np.diff(z, axis=0)) > config.interior_depth_frac_d * diameter
    edge[:, :-1] |= np.abs(np.diff(z, axis=1)) > config.interior_depth_frac_d * diameter
    # normals of the depth image (camera frame, px units: z / f mm per px)
    zx = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    zy = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    s = np.maximum(z, 1e-6) / f
    nrm = np.stack([-zx, -zy, s], axis=-1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    cos_t = np.cos(np.radians(config.interior_crease_deg))
    crease = np.zeros_like(mask)
    crease[:-2] |= (nrm[:-2] * nrm[2:]).sum(-1) < cos_t
    crease[:, :-2] |= (nrm[:, :-2] * nrm[:, 2:]).sum(-1) < cos_t
    edge |= crease
    lo, hi = config.interior_colour_canny
    for ch in range(3):
        edge |= cv2.Canny(np.ascontiguousarray(rgb[..., ch]), lo, hi) > 0
    edge &= inner
    ys, xs = np.nonzero(edge)
    if len(xs) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    # local line direction: second moments of the edge pixels in a 7x7 window
    e = edge.astype(np.float32)
    yy, xx = np.mgrid[0 : e.shape[0], 0 : e.shape[1]].astype(np.float32)
    box = lambda a: cv2.boxFilter(a, -1, (7, 7), normalize=False)  # noqa: E731
    m0, mx, my = box(e), box(e * xx), box(e * yy)
    mxx, mxy, myy = box(e * xx * xx), box(e * xx * yy), box(e * yy * yy)
    c0 = np.maximum(m0[ys, xs], 1.0)
    ux, uy = mx[ys, xs] / c0, my[ys, xs] / c0
    cxx, cxy, cyy = mxx[ys, xs] / c0 - ux * ux, mxy[ys, xs] / c0 - ux * uy, myy[ys, xs] / c0 - uy * uy
    tr, det = cxx + cyy, cxx * cyy - cxy * cxy
    l1 = tr / 2 + np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    l2 = tr - l1
    straight = (m0[ys, xs] >= 4) & (l2 < 0.15 * np.maximum(l1, 1e-9))
    # the minor eigenvector (across the line) of [[cxx, cxy], [cxy, cyy]]
    nx, ny = cxy, l2 - cxx
    bad = np.hypot(nx, ny) < 1e-9
    nx, ny = np.where(bad, l2 - cyy, nx), np.where(bad, cxy, ny)
    nn = np.maximum(np.hypot(nx, ny), 1e-9)
    keep = np.flatnonzero(straight & (np.hypot(nx, ny) > 1e-9))
    if len(keep) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pick = keep if len(keep) <= n else rng.choice(keep, n, replace=False)
    pix = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float64)
    return pix, np.stack([nx[pick] / nn[pick], ny[pick] / nn[pick]], axis=1)


def model_digest(model, config: ViewpointConfig) -> str:
    """A short hash of the mesh and the config: the cache key of a viewpoint model."""
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(model.vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(model.faces, np.int32).tobytes())
    cfg = asdict(config)
    if config.n_interior == 0:  # the interior edge settings are not part of a model without interior edges
        for fd in fields(config):
            if fd.name.startswith("interior_") or fd.name == "n_interior":
                cfg.pop(fd.name)
    h.update(repr(sorted(cfg.items())).encode())
    h.update(str(FORMAT_VERSION).encode())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where viewpoint models go when the models folder is not writable: ``$PARTPOSE_CACHE`` or
    ``$XDG_CACHE_HOME/partpose`` (default ``~/.cache/partpose``)."""
    env = os.environ.get("PARTPOSE_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "partpose"


def viewpoint_model_path(model, config: ViewpointConfig) -> list[Path]:
    """Candidate cache files, preferred first: ``$PARTPOSE_CACHE`` alone when set; else beside the model file
    (``<models>/.partpose/``), then the user cache."""
    name = f"obj_{int(model.obj_id):06d}.views-{model_digest(model, config)}.npz"
    if os.environ.get("PARTPOSE_CACHE"):
        return [cache_dir() / "views" / name]
    out = []
    if getattr(model, "path", None):
        out.append(Path(model.path).parent / ".partpose" / name)
    out.append(cache_dir() / "views" / name)
    return out


def load_or_build(model, config: ViewpointConfig = ViewpointConfig(), renderer=None, log=None) -> SparseViewpointModel:
    """The cached viewpoint model of ``model``, built (and cached) on first use; ``log(msg)`` reports a build."""
    cands = viewpoint_model_path(model, config)
    for p in cands:
        if p.exists():
            try:
                return SparseViewpointModel.load(p)
            except (OSError, ValueError, KeyError):
                pass  # a stale or damaged cache file: rebuild it
    vm = build_viewpoint_model(model, config, renderer)
    for p in cands:
        try:
            vm.save(p)
            break
        except OSError:
            continue
    if log is not None:
        log(f"built the viewpoint model of obj {model.obj_id} ({config.n_views} views) in {vm.build_s:.1f} s")
    return vm


class ViewpointCache:
    """Viewpoint models by object, loaded or built on first use (``load_or_build``), kept in memory."""

    def __init__(self, config: ViewpointConfig = ViewpointConfig(), log=None):
        self.config = config
        self.log = log
        self._models: dict = {}

    def get(self, model) -> SparseViewpointModel:
        key = (int(model.obj_id), id(model))
        if key not in self._models:
            self._models[key] = load_or_build(model, self.config, log=self.log)
        return self._models[key]
