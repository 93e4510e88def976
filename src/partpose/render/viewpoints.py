"""Sparse viewpoint model of a CAD part: per view direction, contour points + normals and visible surface points +
normals, in the object frame. Built once by rendering the model from a sphere of views and cached on disk.

After "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World" (Stoiber et al., IJCV 2022):
the region term needs, for the current pose, points on the projected silhouette and their outward normals; they
are taken from the pre-rendered view closest to the current viewing direction instead of rendering every
iteration. "Iterative Corresponding Geometry" (Stoiber et al., CVPR 2022) adds visible surface points for the
depth term.

The build (2000 views; issue 24) renders 16 views per read-back in its own GL context, from a copy of the mesh
decimated to ``ViewpointConfig.render_faces`` triangles (software GL's cost is per triangle), and does the per-view
work in arrays over the batch or compiled loops (``view_kernels.py``); ``benchmarks/bench_viewpoints.py`` times it against the build of FORMAT 2 and
measures how far the arrays moved.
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
from partpose.render.view_batch import (  # noqa: F401  (re-exported: tests and callers import them from here)
    _BATCH,
    _DepthBatch,
    _egl_current,
    _egl_restore,
    _gl_mat,
    front_winding,
    interior_edges,
    render_mesh,
    view_poses,
)

FORMAT_VERSION = 3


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
    render_faces: int = 8000  # the views are rendered from a quadric-decimated copy of the mesh with at most this
    # many triangles when it has more (software GL's cost is per triangle: LM-O's 12k-46k-face scans draw 2-4x
    # faster); 0: the mesh as it is. LM-O, 8000 against the full mesh: contour points median 0.02 px, p99 0.7 px
    # of the renders apart (a boundary pixel flips at ~1 % of the points), surface geometry within 0.3 px. Not with
    # interior edges (n_interior > 0), whose creases need the full mesh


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
        # uncompressed (22 MB for 2000 views): it loads in 20 ms where the compressed 16 MB took 120 ms
        np.savez(tmp, version=FORMAT_VERSION, obj_id=self.obj_id, diameter_mm=self.diameter_mm,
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
        """The model saved at ``path``, its per-view arrays memory-mapped (``data.cache.map_npz``: a refinement
        reads the few views near its poses, not all 22 MB)."""
        from partpose.data.cache import map_npz

        z = map_npz(Path(path))
        if int(z["version"]) != FORMAT_VERSION:
            raise ValueError(f"{path}: viewpoint model format {int(z['version'])}, expected {FORMAT_VERSION}")
        inner = [z.get(k) for k in ("interior_pts", "interior_normals", "interior_count")]
        return cls(int(z["obj_id"]), float(z["diameter_mm"]), z["centre"], z["view_dirs"], z["contour_pts"],
                   z["contour_normals"], z["fg_dist_mm"], z["bg_dist_mm"], z["surface_pts"], z["surface_normals"],
                   float(z["build_s"]), *inner)


# Views rendered per batch before the first read-back: llvmpipe rasterises a view on its worker threads while the
# next one's triangles are set up on the calling thread (one view per read-back leaves them idle in turn).
def build_viewpoint_model(model, config: ViewpointConfig = ViewpointConfig(), renderer=None,
                          progress=None) -> SparseViewpointModel:
    """Render ``model`` (``partpose.data.catalog.ObjectModel``) from ``config.n_views`` directions and extract
    contour and surface points per view. ``progress(done, total)`` is called every 100 views. ``renderer`` (a
    ``partpose.render.Renderer``, optional) draws the flat-lit colours of the interior edges
    (``config.n_interior`` > 0); the depth images come from a tiled renderer of this module."""
    import cv2

    from partpose.render.view_kernels import march, resample_closed, visible_samples  # numba: only to build

    t0 = time.perf_counter()
    v = np.asarray(model.vertices, np.float64)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    diameter = float(model.diameter)
    S = config.image_px
    dist = config.distance_frac_d * diameter
    f = 0.8 * S * dist / diameter  # the object spans 80 % of the view
    cam = Camera(np.array([[f, 0, S / 2 - 0.5], [0, f, S / 2 - 0.5], [0, 0, 1.0]]), S, S)
    K = cam.K
    pts_s, nrm_s = model.sample_surface(config.surface_samples, seed=config.seed)
    rng = np.random.default_rng(config.seed)
    dirs = fibonacci_sphere(config.n_views)
    V, N, M, E = len(dirs), config.n_contour, config.n_surface, config.n_interior
    R_oc_all, eyes, T_all = view_poses(dirs, centre, dist)
    c_pts = np.zeros((V, N, 3), np.float32)
    c_nrm = np.zeros((V, N, 3), np.float32)
    fg_d = np.zeros((V, N), np.float32)
    bg_d = np.zeros((V, N), np.float32)
    s_pts = np.zeros((V, M, 3), np.float32)
    s_nrm = np.zeros((V, M, 3), np.float32)
    i_pts, i_nrm, i_cnt = np.zeros((V, E, 3), np.float32), np.zeros((V, E, 3), np.float32), np.zeros(V, np.int32)
    pts_s, nrm_s = np.ascontiguousarray(pts_s, np.float64), np.ascontiguousarray(nrm_s, np.float64)
    n_dot_p = (nrm_s * pts_s).sum(axis=1)  # (P,)
    vis_idx, vis_cnt = np.zeros((_BATCH, len(pts_s)), np.int64), np.zeros(_BATCH, np.int64)
    tol_mm = 0.01 * diameter + 0.5  # a sample is visible within this of the rendered depth
    caller_gl = _egl_current()
    try:
        # with interior edges, each view's depth and flat-lit colours come from one Renderer draw of the mesh as it
        # is (creases need its fine geometry; one GL context, as before): the same depth as the batches' below
        if E == 0:
            rv, rf = render_mesh(model, config.render_faces)
        gl = None if E > 0 else _DepthBatch(rv, rf, S, batch=_BATCH, front=front_winding(rv, rf))
    except Exception:
        _egl_restore(caller_gl)
        raise
    r, own = renderer, False
    if E > 0:
        from partpose.render import Renderer
        from partpose.render.lighting import Lighting

        own = r is None
        r = Renderer(S, S) if own else r
        key = ("viewpoints", model.obj_id)
        if not r.has_model(key):
            r.add_model(model, key)
        flat = Lighting(ambient=1.0, lights=[])  # the vertex colours as they are
        rng_e = np.random.default_rng(config.seed + 1)  # its own draws: the contour and surface points stay the same
    try:
        if gl is not None:
            gl.draw(T_all[:_BATCH], K, 0)
        for b0 in range(0, V, _BATCH):
            sl = slice(b0, min(b0 + _BATCH, V))
            if gl is not None:  # read this batch, queue the next one: it rasterises while this one is worked on
                slot = (b0 // _BATCH) % 2
                depth = gl.read(slot)
                if b0 + _BATCH < V:
                    gl.draw(T_all[b0 + _BATCH : b0 + 2 * _BATCH], K, 1 - slot)
            else:
                outs = [r.render([(key, Pose.from_matrix(T))], cam, masks=False, lights=flat) for T in T_all[sl]]
                depth = np.stack([o.depth for o in outs])
            B = len(depth)
            R_oc, eye = R_oc_all[sl], eyes[sl]
            mask = (depth > 0).astype(np.uint8)
            if E > 0:
                for j in range(B):
                    i = b0 + j
                    pix_e, nrm_e = interior_edges(depth[j], outs[j].rgb, f, diameter, E, config, rng_e)
                    if len(pix_e):
                        pi = np.round(pix_e).astype(int)
                        # the nearer side of an edge (at an inner occluding contour the farther one is hidden)
                        zmin = -cv2.dilate(np.where(depth[j] > 0, -depth[j], -np.inf).astype(np.float32),
                                           np.ones((3, 3), np.uint8))
                        z = zmin[pi[:, 1], pi[:, 0]]
                        xc = np.stack([(pix_e[:, 0] - K[0, 2]) * z / f, (pix_e[:, 1] - K[1, 2]) * z / f, z], axis=1)
                        k = len(pix_e)
                        sel = np.arange(E) % k
                        i_pts[i] = (xc @ R_oc[j].T + eye[j])[sel].astype(np.float32)
                        i_nrm[i] = (np.concatenate([nrm_e, np.zeros((k, 1))], axis=1) @ R_oc[j].T)[sel].astype(
                            np.float32)
                        i_cnt[i] = k
            # silhouettes: the outer contour of each view resampled to N points
            pix = np.zeros((B, N, 2))
            nrm2 = np.zeros((B, N, 2))
            has = np.zeros(B, bool)
            for j in range(B):
                contours, _ = cv2.findContours(mask[j], cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                if contours:
                    poly = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
                    pix[j], tan = resample_closed(poly, N)
                    nrm2[j] = np.stack([tan[:, 1], -tan[:, 0]], axis=1)
                    has[j] = True
            if has.any():
                h = np.flatnonzero(has)
                pix, nrm2, mk, dep = pix[h], nrm2[h], mask[h], depth[h]
                vi = np.arange(len(h))[:, None]
                # outward: the pixel 2 px along the normal must be background
                probe = np.clip(np.round(pix + 2.0 * nrm2).astype(int), 0, S - 1)
                inside = mk[vi, probe[..., 1], probe[..., 0]] > 0
                nrm2 = np.where((inside.mean(axis=1) > 0.5)[:, None, None], -nrm2, nrm2)
                pi = np.clip(np.round(pix).astype(int), 0, S - 1)
                z = dep[vi, pi[..., 1], pi[..., 0]]
                # contour pixels of a grazing surface may read 0 after rounding: use the nearest depth inside
                for j in np.flatnonzero((z <= 0).any(axis=1)):
                    zz = cv2.dilate(np.where(dep[j] > 0, dep[j], 0).astype(np.float32), np.ones((3, 3), np.uint8))
                    z[j] = np.where(z[j] > 0, z[j], zz[pi[j, :, 1], pi[j, :, 0]])
                z = np.where(z > 0, z, dist)
                xc = np.stack([(pix[..., 0] - K[0, 2]) * z / f, (pix[..., 1] - K[1, 2]) * z / f, z], axis=-1)
                Rt = R_oc[h].transpose(0, 2, 1)
                c_pts[b0 + h] = (xc @ Rt + eye[h][:, None, :]).astype(np.float32)
                n3 = np.concatenate([nrm2, np.zeros((len(h), N, 1))], axis=-1)
                c_nrm[b0 + h] = (n3 @ Rt).astype(np.float32)
                # continuous distances: first pixel along -n that leaves the mask, along +n that enters it
                fg_d[b0 + h] = march(mk, pix, nrm2, -1.0, 0) * z / f
                bg_d[b0 + h] = march(mk, pix, nrm2, 1.0, 1) * z / f
            # visible surface samples: facing the camera and in front of the rendered depth (a compiled loop over
            # the samples per view), M drawn at random from them
            visible_samples(pts_s, nrm_s, n_dot_p, eye, R_oc.transpose(0, 2, 1), depth, f, K[0, 2], tol_mm,
                            vis_idx, vis_cnt)
            for j in range(B):
                if vis_cnt[j]:
                    pick = rng.choice(vis_idx[j, : vis_cnt[j]], M, replace=vis_cnt[j] < M)
                    s_pts[b0 + j] = pts_s[pick]
                    s_nrm[b0 + j] = nrm_s[pick]
            if progress is not None:
                for done in range((b0 // 100 + 1) * 100, b0 + B + 1, 100):
                    progress(done, V)
    finally:
        if gl is not None:
            gl.release()
        if own:
            r.release()
        _egl_restore(caller_gl)
    inner = (i_pts, i_nrm, i_cnt) if E > 0 else (None, None, None)
    return SparseViewpointModel(int(model.obj_id), diameter, centre, dirs.astype(np.float32), c_pts, c_nrm,
                                fg_d, bg_d, s_pts, s_nrm, time.perf_counter() - t0, *inner)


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
    ``$XDG_CACHE_HOME/partpose`` (default ``~/.cache/partpose``) -- ``data.cache.user_cache_dir``."""
    from partpose.data.cache import user_cache_dir

    return user_cache_dir()


def viewpoint_model_path(model, config: ViewpointConfig) -> list[Path]:
    """Candidate cache files, preferred first: ``$PARTPOSE_CACHE`` alone when set; else beside the model file
    (``<models>/.partpose/``), then the user cache (``data.cache.cache_paths``)."""
    from partpose.data.cache import cache_paths

    name = f"obj_{int(model.obj_id):06d}.views-{model_digest(model, config)}.npz"
    return cache_paths(getattr(model, "path", None) or None, "views", name)


def check_model(vm: SparseViewpointModel, model, config: ViewpointConfig) -> None:
    """Raise ValueError unless ``vm`` has the shapes ``config`` gives, ``model``'s id and only finite numbers: a cache
    file that passes the format check can still be cut short or damaged inside its arrays."""
    V, N, M, E = config.n_views, config.n_contour, config.n_surface, config.n_interior
    want = {"view_dirs": (V, 3), "contour_pts": (V, N, 3), "contour_normals": (V, N, 3), "fg_dist_mm": (V, N),
            "bg_dist_mm": (V, N), "surface_pts": (V, M, 3), "surface_normals": (V, M, 3), "centre": (3,)}
    if E > 0:
        want.update({"interior_pts": (V, E, 3), "interior_normals": (V, E, 3), "interior_count": (V,)})
    for name, shape in want.items():
        a = getattr(vm, name)
        if a is None or np.shape(a) != shape:
            raise ValueError(f"viewpoint model of obj {model.obj_id}: {name} has shape "
                             f"{None if a is None else np.shape(a)}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"viewpoint model of obj {model.obj_id}: {name} has NaN or inf")
    if vm.obj_id != int(model.obj_id) or not np.isfinite(vm.diameter_mm) or vm.diameter_mm <= 0:
        raise ValueError(f"viewpoint model: obj {vm.obj_id}, diameter {vm.diameter_mm}; expected obj {model.obj_id}")


def load_or_build(model, config: ViewpointConfig = ViewpointConfig(), renderer=None, log=None) -> SparseViewpointModel:
    """The cached viewpoint model of ``model``, built (and cached) on first use; ``log(msg)`` reports a build. A
    cache file that cannot be read or fails ``check_model`` is rebuilt (and replaced), never used."""
    import zipfile

    cands = viewpoint_model_path(model, config)
    why = ""
    for p in cands:
        if p.exists():
            try:
                vm = SparseViewpointModel.load(p)
                check_model(vm, model, config)
                with zipfile.ZipFile(p) as zf:
                    packed = any(i.compress_type != zipfile.ZIP_STORED for i in zf.infolist())
                if packed:  # written compressed by an earlier release: stored again uncompressed, once
                    try:
                        vm.save(p)
                    except OSError:
                        pass  # a read-only cache still loads, only slower
                return vm
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
                why = f" (the cache file {p} was unusable: {type(e).__name__}: {e})"  # stale or damaged: rebuild
    vm = build_viewpoint_model(model, config, renderer)
    for p in cands:
        try:
            vm.save(p)
            break
        except OSError:
            continue
    if log is not None:
        log(f"built the viewpoint model of obj {model.obj_id} ({config.n_views} views) in {vm.build_s:.1f} s{why}")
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
