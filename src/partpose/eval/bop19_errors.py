"""BOP19 errors of one target: every kept estimate against every valid GT instance, for every error function.

``add``, ``adi``, ``mssd``, ``mspd``, ``re``, ``te``, ``proj`` (``eval.pose_error``, bop_toolkit's names) on the
``models_eval`` vertices; ``vsd`` on images with depth, rendered with a ``partpose.render.Renderer`` (or the
``renderer_factory`` given to ``evaluate``) on the object's pixel box only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from partpose.errors import InputError
from partpose.eval import pose_error as pe


@dataclass
class TargetGroup:
    """One target: GT instances of obj_id in the image and the kept estimates (sorted by score)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
    gt_ids: list  # indices in scene_gt of this object's instances
    gt_valid: np.ndarray  # (G,) bool
    gt_visib: list
    ests: list  # PoseResult, sorted by decreasing score
    width: int = 640
    has_depth: bool = False
    # errors: name -> (E, G) array (VSD: (E, G, T)); inf where not computed (invalid GT)
    errors: dict = field(default_factory=dict)


@dataclass
class ModelData:
    """One target object's evaluation model: points (object frame, mm), diameter (mm), symmetries."""

    obj_id: int
    pts: np.ndarray
    diameter: float
    syms: list
    symmetric: bool
    model: object = None  # the ObjectModel (for the renderer)
    corners: np.ndarray | None = None  # (8, 3) box of the mesh, object frame (VSD render boxes)


def load_models(catalog, obj_ids, max_points) -> dict[int, ModelData]:
    """obj_id -> ModelData for ``obj_ids`` (every ``ceil(n / max_points)``-th vertex when ``max_points``)."""
    from partpose.geometry.symmetry import is_symmetric, symmetry_transforms

    out = {}
    for oid in sorted(obj_ids):
        if oid not in catalog:
            raise InputError(f"missing model for obj_id {oid}: no mesh for it in the models folder "
                             f"(the catalog has {catalog.obj_ids})")
        m = catalog[oid]  # load_mesh checks the units (check_units) and raises InputError
        info = catalog.info(oid)
        if "diameter" not in info:
            raise InputError(f"obj_id {oid}: models_info has no diameter")
        pts = np.asarray(m.vertices, dtype=np.float64)
        if max_points and len(pts) > max_points:
            pts = pts[:: int(math.ceil(len(pts) / max_points))]
        out[oid] = ModelData(oid, pts, float(info["diameter"]), symmetry_transforms(info), is_symmetric(info), m,
                              pe.box_corners(m.vertices))
    return out


def get_renderer(state, factory, width, height, md: ModelData):
    """The VSD renderer (created once per image size), with ``md``'s model uploaded; None when unavailable."""
    if state["failed"]:
        return None
    try:
        if state["r"] is None or state["size"] != (width, height):
            if factory is None:
                from partpose.render import Renderer as factory  # noqa: N813
            state["r"], state["size"], state["models"] = factory(width, height), (width, height), set()
        r = state["r"]
        if md.obj_id not in state["models"]:
            r.add_model(md.model, key=md.obj_id)
            state["models"].add(md.obj_id)
        return r
    except Exception as e:  # no render module yet, no EGL, ...
        state["failed"] = f"{type(e).__name__}: {e}"
        return None


def compute_errors(grp: TargetGroup, gts, cam, md: ModelData, depth, opt, rstate, rfactory, gt_depth_cache,
                   timings) -> None:
    """Fill ``grp.errors`` (name -> (E, G), ``vsd`` (E, G, T) when ``depth``); invalid GTs stay inf. ``opt``: an
    ``EvalOptions``; ``rstate``: the shared VSD renderer state (``get_renderer``); ``timings``: seconds added per
    metric."""
    E, G = len(grp.ests), len(grp.gt_ids)
    names = ("add", "adi", "mssd", "mspd", "re", "te", "proj")
    errs = {n: np.full((E, G), np.inf) for n in names}
    renderer = None
    if depth is not None and E > 0 and grp.gt_valid.any():
        renderer = get_renderer(rstate, rfactory, depth.shape[1], depth.shape[0], md)
    vsd_errs = np.full((E, G, len(opt.vsd_taus)), np.inf) if depth is not None else None
    K = cam.K
    conv = opt.vsd_pixel_convention
    H, W = depth.shape if depth is not None else (0, 0)
    clock = time.perf_counter
    for i, est in enumerate(grp.ests):
        Re, te_ = est.cam_from_obj.R, est.cam_from_obj.t
        depth_est = None
        for j, gid in enumerate(grp.gt_ids):
            if not grp.gt_valid[j]:
                continue  # invalid GTs are never matched (bop_toolkit gt_valid_mask): skip their errors
            gp = gts[gid].cam_from_obj
            Rg, tg = gp.R, gp.t
            t0 = clock()
            errs["add"][i, j] = pe.add(Re, te_, Rg, tg, md.pts)
            t1 = clock()
            errs["adi"][i, j] = pe.adi(Re, te_, Rg, tg, md.pts)
            t2 = clock()
            errs["mssd"][i, j] = pe.mssd(Re, te_, Rg, tg, md.pts, md.syms)
            t3 = clock()
            errs["mspd"][i, j] = pe.mspd(Re, te_, Rg, tg, K, md.pts, md.syms)
            t4 = clock()
            errs["re"][i, j] = pe.re(Re, Rg)
            errs["te"][i, j] = pe.te(te_, tg)
            t5 = clock()
            errs["proj"][i, j] = pe.proj(Re, te_, Rg, tg, K, md.pts)
            t6 = clock()
            for n, dt in (("add", t1 - t0), ("adi", t2 - t1), ("mssd", t3 - t2), ("mspd", t4 - t3),
                          ("re+te", t5 - t4), ("proj", t6 - t5)):
                timings[n] += dt
            if renderer is not None and not rstate["failed"]:
                try:  # bop_toolkit eval_calc_errors: error 1 without rendering when the sphere images are apart
                    if not pe.sphere_projections_overlap(0.5 * md.diameter, te_, tg):
                        vsd_errs[i, j] = 1.0
                    else:  # renders and VSD on the object's pixel box only (the same numbers, less work)
                        if depth_est is None:
                            box = pe.render_box(md.corners, Re, te_, K, W, H)
                            depth_est = (box, pe.render_depth_box(renderer, md.obj_id, Re, te_, K, box, conv))
                        if gid not in gt_depth_cache:
                            box = pe.render_box(md.corners, Rg, tg, K, W, H)
                            gt_depth_cache[gid] = (box, pe.render_depth_box(renderer, md.obj_id, Rg, tg, K, box,
                                                                            conv))
                        vsd_errs[i, j] = pe.vsd_from_boxes(depth_est, gt_depth_cache[gid], depth, K, opt.vsd_delta,
                                                           opt.vsd_taus, True, md.diameter, "step")
                except Exception as e:  # a renderer failure must not lose the other metrics
                    rstate["failed"] = f"{type(e).__name__}: {e}"
                timings["vsd"] += clock() - t6
    grp.errors = errs
    if depth is not None:
        grp.errors["vsd"] = vsd_errs


def add_s_error(g: TargetGroup, md: ModelData) -> np.ndarray:
    """ADD-S (adi) for objects with symmetries, ADD otherwise (mm)."""
    return g.errors["adi"] if md.symmetric else g.errors["add"]

