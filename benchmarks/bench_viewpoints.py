"""Viewpoint-model build time per part (and a lazy model's, for 5 poses), the FORMAT 2 build (one ``Renderer.render_depth`` and one read-back per
view, the per-view numpy of before) against ``render.viewpoints.build_viewpoint_model``, in one run, and how far
the new model's arrays are from the old ones.

    .venv/bin/python benchmarks/bench_viewpoints.py [--models examples/lmo_mini/models] [--obj-ids 1,5,10]
        [--views 2000] [--render-faces N] [--no-old] [--save-old DIR]

Set ``PARTPOSE_CACHE`` to an empty folder on a new machine: the first build compiles the numba loops
(``render/view_kernels.py``, ~1.1 s, once per machine) in the warm-up build, not in the timed ones.

Differences are per view, in pixels of the build's renders (image_px, the part spans 80 % of them) unless said:
contour points as the distance from each new point to the old view's closed contour polyline; normals as the
angle to the old normal of the nearest old point; line lengths against the same old point; surface points as the
share of views with the very same picks.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from partpose.geometry.camera import Camera  # noqa: E402
from partpose.geometry.pose import Pose  # noqa: E402
from partpose.geometry.rotations import look_at_rotmat  # noqa: E402
from partpose.render.view_kernels import resample_closed as _resample_closed  # noqa: E402  (the numpy one's floats)
from partpose.render.viewpoints import (  # noqa: E402
    SparseViewpointModel,
    ViewpointConfig,
    build_viewpoint_model,
    fibonacci_sphere,
    lazy_viewpoint_model,
    view_poses,
)


def build_reference(model, config: ViewpointConfig = ViewpointConfig()) -> SparseViewpointModel:
    """The FORMAT 2 build, as it was (interior edges left out): one render and one read-back per view and the
    per-view numpy, for the comparison. ``config.render_faces`` is ignored (the mesh as it is)."""
    import cv2

    from partpose.render import Renderer

    t0 = time.perf_counter()
    v = np.asarray(model.vertices, np.float64)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    diameter = float(model.diameter)
    S = config.image_px
    dist = config.distance_frac_d * diameter
    f = 0.8 * S * dist / diameter
    cam = Camera(np.array([[f, 0, S / 2 - 0.5], [0, f, S / 2 - 0.5], [0, 0, 1.0]]), S, S)
    r = Renderer(S, S)
    key = ("viewpoints", model.obj_id)
    r.add_model(model, key)
    pts_s, nrm_s = model.sample_surface(config.surface_samples, seed=config.seed)
    rng = np.random.default_rng(config.seed)
    dirs = fibonacci_sphere(config.n_views)
    V, N, M = len(dirs), config.n_contour, config.n_surface
    c_pts = np.zeros((V, N, 3), np.float32)
    c_nrm = np.zeros((V, N, 3), np.float32)
    fg_d = np.zeros((V, N), np.float32)
    bg_d = np.zeros((V, N), np.float32)
    march = np.arange(1, S)[None, :, None]
    s_pts = np.zeros((V, M, 3), np.float32)
    s_nrm = np.zeros((V, M, 3), np.float32)
    K = cam.K
    for i, d in enumerate(dirs):
        eye = centre + d * dist
        up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.99 else (0.0, 1.0, 0.0)
        obj_from_cam_R = look_at_rotmat(eye, centre, up)
        cam_from_obj = Pose(obj_from_cam_R, eye).inverse()
        depth = r.render_depth([(key, cam_from_obj)], cam)
        mask = (depth > 0).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if contours:
            poly = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
            pix, tan = _resample_closed(poly, N)
            nrm2 = np.stack([tan[:, 1], -tan[:, 0]], axis=1)
            probe = np.round(pix + 2.0 * nrm2).astype(int)
            probe = np.clip(probe, 0, S - 1)
            inside = mask[probe[:, 1], probe[:, 0]] > 0
            if inside.mean() > 0.5:
                nrm2 = -nrm2
            pi = np.clip(np.round(pix).astype(int), 0, S - 1)
            z = depth[pi[:, 1], pi[:, 0]]
            if np.any(z <= 0):
                zz = cv2.dilate(np.where(depth > 0, depth, 0).astype(np.float32), np.ones((3, 3), np.uint8))
                z = np.where(z > 0, z, zz[pi[:, 1], pi[:, 0]])
            z = np.where(z > 0, z, dist)
            xc = np.stack([(pix[:, 0] - K[0, 2]) * z / f, (pix[:, 1] - K[1, 2]) * z / f, z], axis=1)
            R_oc = obj_from_cam_R
            c_pts[i] = (xc @ R_oc.T + eye).astype(np.float32)
            n3 = np.concatenate([nrm2, np.zeros((N, 1))], axis=1)
            c_nrm[i] = (n3 @ R_oc.T).astype(np.float32)
            for sign, dst, want in ((-1.0, fg_d, 0), (1.0, bg_d, 1)):
                q = np.round(pix[:, None, :] + sign * march * nrm2[:, None, :]).astype(int)
                off = (q[..., 0] < 0) | (q[..., 0] >= S) | (q[..., 1] < 0) | (q[..., 1] >= S)
                val = mask[np.clip(q[..., 1], 0, S - 1), np.clip(q[..., 0], 0, S - 1)]
                hit = (val == want) & ~off
                first = np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, S)
                dst[i] = first * z / f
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
    r.release()
    return SparseViewpointModel(int(model.obj_id), diameter, centre, dirs.astype(np.float32), c_pts, c_nrm,
                                fg_d, bg_d, s_pts, s_nrm, time.perf_counter() - t0)


def _seg_dist(p: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (n,) of points ``p`` (n, 2) to the closed polyline ``poly`` (m, 2), and each point's nearest vertex."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[None], 0, 1)
    d = np.linalg.norm(p[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1)
    near = np.argmin(np.linalg.norm(p[:, None] - a[None], axis=-1), axis=1)
    return d.min(axis=1), near


def compare(old: SparseViewpointModel, new: SparseViewpointModel, config: ViewpointConfig) -> dict:
    """How far ``new``'s arrays are from ``old``'s (same views), in render pixels / degrees (see the module doc)."""
    S = config.image_px
    dist = config.distance_frac_d * old.diameter_mm
    f = 0.8 * S * dist / old.diameter_mm
    px_mm = f / dist  # render pixels per mm at the part's centre
    R_oc, eyes, _ = view_poses(old.view_dirs.astype(np.float64), old.centre, dist)
    cd, ang, dfg, dbg = [], [], [], []
    for v in range(len(old.view_dirs)):
        if not (old.contour_pts[v].any() and new.contour_pts[v].any()):
            continue
        proj = []
        for m in (old, new):
            pc = (m.contour_pts[v].astype(np.float64) - eyes[v]) @ R_oc[v]
            proj.append(pc[:, :2] / pc[:, 2:3] * f)
        dv, near = _seg_dist(proj[1], proj[0])
        cd.append(dv)
        a, b = old.contour_normals[v][near].astype(np.float64), new.contour_normals[v].astype(np.float64)
        ang.append(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))))
        dfg.append(np.abs(new.fg_dist_mm[v] - old.fg_dist_mm[v][near]) * px_mm)
        dbg.append(np.abs(new.bg_dist_mm[v] - old.bg_dist_mm[v][near]) * px_mm)
    cd, ang, dfg, dbg = (np.concatenate(x) for x in (cd, ang, dfg, dbg))
    q = lambda x: (float(np.median(x)), float(np.percentile(x, 99)), float(x.max()))  # noqa: E731
    same = lambda a, b: float(np.mean([np.array_equal(x, y) for x, y in zip(a, b)]))  # noqa: E731
    return {"identical": all(np.array_equal(getattr(old, k), getattr(new, k)) for k in (
                "contour_pts", "contour_normals", "fg_dist_mm", "bg_dist_mm", "surface_pts", "surface_normals")),
            "views_same_contour": same(old.contour_pts, new.contour_pts),
            "contour_px": q(cd), "normal_deg": q(ang), "fg_px": q(dfg), "bg_px": q(dbg),
            "views_same_surface": same(old.surface_pts, new.surface_pts)}


def main() -> int:
    from partpose.data.catalog import Catalog

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=REPO / "examples" / "lmo_mini" / "models")
    ap.add_argument("--obj-ids", default="1,5,10")
    ap.add_argument("--views", type=int, default=ViewpointConfig().n_views)
    ap.add_argument("--render-faces", type=int, default=None, help="ViewpointConfig.render_faces (default: its own)")
    ap.add_argument("--no-old", action="store_true", help="only the new build")
    ap.add_argument("--save-old", type=Path, default=None, help="keep the old models here (npz per part)")
    a = ap.parse_args()
    cfg = ViewpointConfig(n_views=a.views)
    if a.render_faces is not None:
        cfg = replace(cfg, render_faces=a.render_faces)
    t = time.perf_counter()
    cat = Catalog.from_dir(a.models)
    print(f"loaded the catalog in {time.perf_counter() - t:.1f} s; {a.views} views, render_faces "
          f"{cfg.render_faces}; load {' '.join(f'{x:.2f}' for x in os.getloadavg())} (1/5/15 min) before the run")
    build_viewpoint_model(cat[int(a.obj_ids.split(',')[0])], replace(cfg, n_views=16))  # GL and imports warm
    rows = []
    for oid in (int(x) for x in a.obj_ids.split(",")):
        m = cat[oid]
        t, c = time.perf_counter(), time.process_time()
        new = build_viewpoint_model(m, cfg)
        t_new, c_new = time.perf_counter() - t, time.process_time() - c
        # CPU seconds of all the process's threads (llvmpipe's included): less sensitive to a shared machine's load
        line = f"obj {oid:2d} ({len(m.faces)} faces): new {t_new:5.2f} s (CPU {c_new:5.2f} s)"
        # a lazy model (a part with no cache file, ``lazy_viewpoint_model``): the views of 5 random poses
        rng = np.random.default_rng(oid)
        t = time.perf_counter()
        lz = lazy_viewpoint_model(m, cfg)
        for q in rng.normal(size=(5, 3)):
            d = q / np.linalg.norm(q)
            R = look_at_rotmat(lz.centre + 8 * m.diameter * d, lz.centre, (0.0, 0.0, 1.0) if abs(d[2]) < 0.99
                               else (0.0, 1.0, 0.0))
            lz.closest_view(Pose(R, lz.centre + 8 * m.diameter * d).inverse())
        got = lz.builder.ready if lz.builder is not None else np.ones(cfg.n_views, bool)
        same = all(np.array_equal(getattr(lz, k)[got], getattr(new, k)[got]) for k in
                   ("contour_pts", "contour_normals", "fg_dist_mm", "bg_dist_mm"))
        line += (f"; lazy: 5 poses' views {time.perf_counter() - t:.2f} s ({int(got.sum())} views rendered, "
                 f"contours {'the same' if same else 'DIFFERENT'})")
        if not a.no_old:
            t = time.perf_counter()
            old = build_reference(m, cfg)
            t_old = time.perf_counter() - t
            if a.save_old:
                old.save(a.save_old / f"obj_{oid:06d}.npz")
            c = compare(old, new, cfg)
            fmt = lambda x: "/".join(f"{y:.3g}" for y in x)  # noqa: E731
            line += (f", old {t_old:5.2f} s ({t_old / t_new:.1f}x); identical {c['identical']}, views with the same "
                     f"contour {c['views_same_contour']:.3f}, surface picks {c['views_same_surface']:.3f}; "
                     f"median/p99/max: contour {fmt(c['contour_px'])} px, normals {fmt(c['normal_deg'])} deg, "
                     f"fg {fmt(c['fg_px'])} px, bg {fmt(c['bg_px'])} px")
            rows.append((t_new, t_old))
        print(line, flush=True)
    if rows:
        tn, to = np.array(rows).T
        print(f"mean per part: new {tn.mean():.2f} s, old {to.mean():.2f} s")
    print(f"load {' '.join(f'{x:.2f}' for x in os.getloadavg())} (1/5/15 min) after the run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
