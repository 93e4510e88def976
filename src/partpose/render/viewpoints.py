"""Sparse viewpoint model of a CAD part: per view direction, contour points + normals and visible surface points +
normals, in the object frame. Built once by rendering the model from a sphere of views and cached on disk.

After "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World" (Stoiber et al., IJCV 2022):
the region term needs, for the current pose, points on the projected silhouette and their outward normals; they
are taken from the pre-rendered view closest to the current viewing direction instead of rendering every
iteration. "Iterative Corresponding Geometry" (Stoiber et al., CVPR 2022) adds visible surface points for the
depth term.

The build (2000 views; issue 24) renders 16 views per read-back in its own GL context, from a copy of the mesh
decimated to ``ViewpointConfig.render_faces`` triangles (software GL's cost is per triangle), and does the per-view
work in arrays over the batch or compiled loops (``view_build.py``, ``view_kernels.py``) -- for any subset of the
views: a part without a cache file gets a lazy model whose views are rendered as poses ask for them
(``lazy_viewpoint_model``). ``benchmarks/bench_viewpoints.py`` times it against the build of FORMAT 2 and
measures how far the arrays moved.
"""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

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
from partpose.render.view_build import ViewBuilder, fibonacci_sphere  # noqa: F401  (re-exported)

_FILL_LOCK = threading.Lock()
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

    builder: ViewBuilder | None = field(default=None, repr=False)  # a lazy model's: renders views as they are asked for

    def closest_view(self, cam_from_obj: Pose) -> int:
        """Index of the view whose direction is closest to the direction from the object centre to the camera (a
        lazy model renders it first, with the nearest views not yet built: ``fill``)."""
        cam_in_obj = -cam_from_obj.R.T @ cam_from_obj.t - self.centre
        d = cam_in_obj / max(np.linalg.norm(cam_in_obj), 1e-9)
        v = int(np.argmax(self.view_dirs @ d))
        if self.builder is not None and not self.builder.ready[v]:
            self.fill(v)
        return v

    @property
    def missing(self) -> int:
        """Views not built yet (0 unless lazy)."""
        return 0 if self.builder is None else int((~self.builder.ready).sum())

    def fill(self, view: int | None = None, n: int = _BATCH) -> None:
        """A lazy model: render ``view`` and the ``n`` - 1 nearest views not built yet (one batch: a refinement's
        next poses look from nearby; their own surface-point draws); ``view`` None: every view, as one build (those
        built already again: the arrays of ``build_viewpoint_model`` bit for bit, as a cache file must hold). The
        arrays fill in place; once all are built the model is an ordinary one."""
        b = self.builder
        if b is None:
            return
        with _FILL_LOCK:  # one GL build at a time; a second caller finds its view built
            if view is None:
                todo = np.arange(len(b.ready))
            elif b.ready[view]:
                return
            else:
                near = np.argsort(-(self.view_dirs @ self.view_dirs[view]), kind="stable")
                todo = near[~b.ready[near]][:n]
            b.build(todo)
            self.build_s = b.build_s
            if b.ready.all():
                self.builder = None

    def save(self, path) -> None:
        """Written atomically; a lazy model renders its missing views first (a file always holds them all)."""
        self.fill()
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


def build_viewpoint_model(model, config: ViewpointConfig = ViewpointConfig(), renderer=None,
                          progress=None) -> SparseViewpointModel:
    """Render ``model`` (``partpose.data.catalog.ObjectModel``) from ``config.n_views`` directions and extract
    contour and surface points per view (``view_build.ViewBuilder``). ``progress(done, total)`` is called every 100
    views. ``renderer`` (a ``partpose.render.Renderer``, optional) draws the flat-lit colours of the interior edges
    (``config.n_interior`` > 0); the depth images come from ``view_batch._DepthBatch``."""
    b = ViewBuilder(model, config, renderer)
    b.build(np.arange(config.n_views), progress)
    return _from_builder(b)


def lazy_viewpoint_model(model, config: ViewpointConfig = ViewpointConfig()) -> SparseViewpointModel:
    """``build_viewpoint_model``'s model with no view rendered yet: each is rendered (with its nearest neighbours)
    the first time ``closest_view`` returns it -- a part's first estimate needs a few of the 2000 views, not all
    (seconds). Without interior edges only (``n_interior`` 0; those build in full)."""
    if config.n_interior > 0:
        raise ValueError("a viewpoint model with interior edges is built in full (n_interior > 0)")
    return _from_builder(ViewBuilder(model, config), lazy=True)


def _from_builder(b: ViewBuilder, lazy: bool = False) -> SparseViewpointModel:
    a, E = b.arrays, b.config.n_interior
    inner = (a["interior_pts"], a["interior_normals"], a["interior_count"]) if E > 0 else (None, None, None)
    return SparseViewpointModel(int(b.model.obj_id), b.diameter, b.centre, b.dirs.astype(np.float32),
                                a["contour_pts"], a["contour_normals"], a["fg_dist_mm"], a["bg_dist_mm"],
                                a["surface_pts"], a["surface_normals"], b.build_s, *inner,
                                builder=b if lazy else None)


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


def load_or_build(model, config: ViewpointConfig = ViewpointConfig(), renderer=None, log=None,
                  lazy: bool = False) -> SparseViewpointModel:
    """The cached viewpoint model of ``model``, built (and cached) on first use; ``log(msg)`` reports a build. A
    cache file that cannot be read or fails ``check_model`` is rebuilt (and replaced), never used. ``lazy`` (and no
    interior edges): with no usable cache file, a ``lazy_viewpoint_model`` (its views rendered as they are asked
    for, nothing saved) instead of the full build."""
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
    if lazy and config.n_interior == 0:
        if log is not None:
            log(f"obj {model.obj_id} has no viewpoint model yet: its views are rendered as they are needed{why}")
        return lazy_viewpoint_model(model, config)
    vm = build_viewpoint_model(model, config, renderer)
    save_cached(vm, model, config)
    if log is not None:
        log(f"built the viewpoint model of obj {model.obj_id} ({config.n_views} views) in {vm.build_s:.1f} s{why}")
    return vm


def save_cached(vm: SparseViewpointModel, model, config: ViewpointConfig) -> Path | None:
    """``vm`` (a lazy one completed first) into the first writable cache file of ``model``; None when none is."""
    for p in viewpoint_model_path(model, config):
        try:
            vm.save(p)
            return p
        except OSError:
            continue
    return None


class ViewpointCache:
    """Viewpoint models by object, loaded or built on first use (``load_or_build``), kept in memory. ``lazy``: a
    part with no cache file gets a lazy model (a first estimate renders the few views it needs); ``get(model,
    full=True)`` -- a service's start -- builds and caches every view."""

    def __init__(self, config: ViewpointConfig = ViewpointConfig(), log=None, lazy: bool = False):
        self.config = config
        self.log = log
        self.lazy = lazy
        self._models: dict = {}

    def get(self, model, full: bool = False) -> SparseViewpointModel:
        key = (int(model.obj_id), id(model))
        if key not in self._models:
            self._models[key] = load_or_build(model, self.config, log=self.log, lazy=self.lazy and not full)
        vm = self._models[key]
        if full and vm.missing:
            n = vm.missing
            vm.fill()
            save_cached(vm, model, self.config)
            if self.log is not None:
                self.log(f"built the {n} remaining views of obj {model.obj_id} in {vm.build_s:.1f} s")
        return vm
