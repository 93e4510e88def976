"""The per-view work of a sparse viewpoint model (``viewpoints.py``): render views of one mesh and extract their
silhouette points, SRT3D line lengths and visible surface points -- for any subset of the views, in any order.

A view's arrays depend on its direction alone (its own framebuffer, its own draws), never on which views are built
with it: ``ViewBuilder.build`` of all views at once (``viewpoints.build_viewpoint_model``, ``partpose info
--views``) and of a few at a time as a refinement needs them (a lazy model, ``SparseViewpointModel.closest_view``)
give the same numbers. After "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World"
(Stoiber et al., IJCV 2022). Object frame, mm.
"""

from __future__ import annotations

import time

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.render.view_batch import (
    _BATCH,
    _DepthBatch,
    _egl_current,
    _egl_restore,
    front_winding,
    interior_edges,
    render_mesh,
    view_poses,
)


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly on the sphere (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


class ViewBuilder:
    """The views of ``model`` (``ObjectModel``) under ``config`` (``ViewpointConfig``): ``arrays`` (per-view
    arrays, zeros until built), ``ready`` (V,) bool, ``build(views)`` renders and fills the given ones.

    Surface points: ``n_surface`` drawn at random from the ``surface_samples`` a view sees. A build of every view
    in one call draws them from one generator in view order (``config.seed``: the arrays of the builds before
    lazy models, bit for bit); a lazy model's views, a few at a time, each from its own (``(seed, view)``) -- the
    same distribution, another draw. (One fixed order of the samples for every view, each keeping the first it
    sees, was tried: on the LM-O frame the verifier's confidence of two right poses moved by -0.1 with the draw,
    as it did for three other seeds of the old draw -- docs/registration.md, "Robot time, session 13".)"""

    def __init__(self, model, config, renderer=None):
        self.model, self.config, self.renderer = model, config, renderer
        v = np.asarray(model.vertices, np.float64)
        self.centre = (v.min(axis=0) + v.max(axis=0)) / 2
        self.diameter = float(model.diameter)
        S = config.image_px
        self.dist = config.distance_frac_d * self.diameter
        self.f = 0.8 * S * self.dist / self.diameter  # the object spans 80 % of the view
        self.cam = Camera(np.array([[self.f, 0, S / 2 - 0.5], [0, self.f, S / 2 - 0.5], [0, 0, 1.0]]), S, S)
        pts, nrm = model.sample_surface(config.surface_samples, seed=config.seed)
        self.pts, self.nrm = np.ascontiguousarray(pts, np.float64), np.ascontiguousarray(nrm, np.float64)
        self.n_dot_p = (self.nrm * self.pts).sum(axis=1)
        self.dirs = fibonacci_sphere(config.n_views)
        self.R_oc, self.eyes, self.T = view_poses(self.dirs, self.centre, self.dist)
        V, N, M, E = len(self.dirs), config.n_contour, config.n_surface, config.n_interior
        self.arrays = dict(contour_pts=np.zeros((V, N, 3), np.float32), contour_normals=np.zeros((V, N, 3), np.float32),
                           fg_dist_mm=np.zeros((V, N), np.float32), bg_dist_mm=np.zeros((V, N), np.float32),
                           surface_pts=np.zeros((V, M, 3), np.float32),
                           surface_normals=np.zeros((V, M, 3), np.float32))
        if E > 0:
            self.arrays.update(interior_pts=np.zeros((V, E, 3), np.float32),
                               interior_normals=np.zeros((V, E, 3), np.float32), interior_count=np.zeros(V, np.int32))
        self.ready = np.zeros(V, bool)
        self.build_s = 0.0
        self._vis = np.zeros((_BATCH, len(self.pts)), np.int64)  # a batch's visible samples (visible_samples)
        self._mesh = None

    def build(self, views, progress=None) -> None:
        """Render the views ``views`` (indices) and fill their arrays (``_BATCH`` per read-back: a batch
        rasterises on llvmpipe's threads while the one before is worked on). ``progress(done, total)`` every 100
        views of a build of them all."""
        idx = np.asarray(views, np.int64)
        if len(idx) == 0:
            return
        t0 = time.perf_counter()
        c, S = self.config, self.config.image_px
        # every view at once, in order: one generator for all (the full build's draws); else one per view
        whole = len(idx) == len(self.ready) and bool((idx == np.arange(len(idx))).all())
        rng = np.random.default_rng(c.seed) if whole else None
        rng_e = np.random.default_rng(c.seed + 1) if c.n_interior > 0 else None  # interior: built whole only
        caller_gl = _egl_current()
        gl, r, own = None, self.renderer, False
        try:
            if c.n_interior == 0:
                if self._mesh is None:
                    self._mesh = render_mesh(self.model, c.render_faces)
                rv, rf = self._mesh
                gl = _DepthBatch(rv, rf, S, batch=_BATCH, front=front_winding(rv, rf))
            else:  # interior edges: depth and flat-lit colours from one Renderer draw of the mesh as it is
                from partpose.render import Renderer

                own = r is None
                r = Renderer(S, S) if own else r
                if not r.has_model(("viewpoints", self.model.obj_id)):
                    r.add_model(self.model, ("viewpoints", self.model.obj_id))
            chunks = [idx[k : k + _BATCH] for k in range(0, len(idx), _BATCH)]
            if gl is not None:
                gl.draw(self.T[chunks[0]], self.cam.K, 0)
            done = 0
            for k, ch in enumerate(chunks):
                outs = None
                if gl is not None:  # read this batch, queue the next one
                    depth = gl.read(k % 2)
                    if k + 1 < len(chunks):
                        gl.draw(self.T[chunks[k + 1]], self.cam.K, 1 - k % 2)
                else:
                    outs = [self._render_flat(r, i) for i in ch]
                    depth = np.stack([o.depth for o in outs])
                self._extract(ch, depth, outs, rng, rng_e)
                if progress is not None:
                    for d in range((done // 100 + 1) * 100, done + len(ch) + 1, 100):
                        progress(d, len(idx))
                done += len(ch)
        finally:
            if gl is not None:
                gl.release()
            if own:
                r.release()
            _egl_restore(caller_gl)
        self.ready[idx] = True
        self.build_s += time.perf_counter() - t0

    def _render_flat(self, r, i: int):
        from partpose.render.lighting import Lighting

        return r.render([(("viewpoints", self.model.obj_id), Pose.from_matrix(self.T[i]))], self.cam, masks=False,
                        lights=Lighting(ambient=1.0, lights=[]))  # the vertex colours as they are

    def _extract(self, idx: np.ndarray, depth: np.ndarray, outs, rng, rng_e) -> None:
        """Contour, line lengths, surface (and interior) points of the views ``idx`` from their ``depth`` (B, S, S)
        mm (``outs``: their Renderer outputs, with interior edges); surface draws from ``rng`` (None: each view's
        own), interior ones from ``rng_e``."""
        import cv2

        from partpose.render.view_kernels import march, resample_closed, visible_samples

        c, a = self.config, self.arrays
        S, N, M, E, f, K = c.image_px, c.n_contour, c.n_surface, c.n_interior, self.f, self.cam.K
        B = len(idx)
        R_oc, eye = self.R_oc[idx], self.eyes[idx]
        mask = (depth > 0).astype(np.uint8)
        for j in range(B) if E > 0 else ():
            self._interior(int(idx[j]), depth[j], outs[j].rgb, R_oc[j], eye[j], rng_e)
        # silhouettes: the outer contour of each view resampled to N points
        pix, nrm2, has = np.zeros((B, N, 2)), np.zeros((B, N, 2)), np.zeros(B, bool)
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
            z = np.where(z > 0, z, self.dist)
            xc = np.stack([(pix[..., 0] - K[0, 2]) * z / f, (pix[..., 1] - K[1, 2]) * z / f, z], axis=-1)
            Rt = R_oc[h].transpose(0, 2, 1)
            a["contour_pts"][idx[h]] = (xc @ Rt + eye[h][:, None, :]).astype(np.float32)
            n3 = np.concatenate([nrm2, np.zeros((len(h), N, 1))], axis=-1)
            a["contour_normals"][idx[h]] = (n3 @ Rt).astype(np.float32)
            # continuous distances: first pixel along -n that leaves the mask, along +n that enters it
            a["fg_dist_mm"][idx[h]] = march(mk, pix, nrm2, -1.0, 0) * z / f
            a["bg_dist_mm"][idx[h]] = march(mk, pix, nrm2, 1.0, 1) * z / f
        # visible surface samples: facing the camera and in front of the rendered depth (a compiled loop over the
        # samples per view), M drawn at random from them
        tol_mm = 0.01 * self.diameter + 0.5
        vis_idx, vis_cnt = self._vis[:B], np.zeros(B, np.int64)
        visible_samples(self.pts, self.nrm, self.n_dot_p, eye, R_oc.transpose(0, 2, 1), depth, f, K[0, 2], tol_mm,
                        vis_idx, vis_cnt)
        for j in range(B):
            if vis_cnt[j]:
                r = rng if rng is not None else np.random.default_rng((c.seed, int(idx[j])))
                pick = r.choice(vis_idx[j, : vis_cnt[j]], M, replace=vis_cnt[j] < M)
                a["surface_pts"][idx[j]] = self.pts[pick]
                a["surface_normals"][idx[j]] = self.nrm[pick]

    def _interior(self, i: int, depth: np.ndarray, rgb: np.ndarray, R_oc: np.ndarray, eye: np.ndarray, rng) -> None:
        """View ``i``'s interior edge points (draws from ``rng``)."""
        import cv2

        c, a, K, f = self.config, self.arrays, self.cam.K, self.f
        pix_e, nrm_e = interior_edges(depth, rgb, f, self.diameter, c.n_interior, c, rng)
        if not len(pix_e):
            return
        pi = np.round(pix_e).astype(int)
        # the nearer side of an edge (at an inner occluding contour the farther one is hidden)
        zmin = -cv2.dilate(np.where(depth > 0, -depth, -np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
        z = zmin[pi[:, 1], pi[:, 0]]
        xc = np.stack([(pix_e[:, 0] - K[0, 2]) * z / f, (pix_e[:, 1] - K[1, 2]) * z / f, z], axis=1)
        k = len(pix_e)
        sel = np.arange(c.n_interior) % k
        a["interior_pts"][i] = (xc @ R_oc.T + eye)[sel].astype(np.float32)
        a["interior_normals"][i] = (np.concatenate([nrm_e, np.zeros((k, 1))], axis=1) @ R_oc.T)[sel].astype(np.float32)
        a["interior_count"][i] = k
