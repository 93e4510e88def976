"""The GL side of a viewpoint-model build (``view_build.ViewBuilder``): many views rendered per
read-back in the build's own EGL context (``_DepthBatch``), the render mesh (decimated, back-face culling when
closed), the view poses on the sphere and the interior edges of a view. Split from ``viewpoints.py``; the compiled
per-view loops are in ``view_kernels.py``.
"""

from __future__ import annotations

import numpy as np

from partpose.render.passes import _VS_GEOM

_BATCH = 16

_VS_Z = _VS_GEOM  # the Renderer's geometry-pass vertex shader: the same depth bit for bit

_FS_Z = """
#version 330
in float v_z;
layout(location = 0) out float f_z;
void main() {
    f_z = v_z;
}
"""


class _DepthBatch:
    """Camera-z renders of one mesh, ``batch`` views per read-back, each into its own ``px`` x ``px`` framebuffer with
    the vertex shader and near/far of ``Renderer.render_depth``: for the same mesh the same pixels and z values, bit
    for bit (tiles of one large framebuffer were not: the viewport offset changes the rasteriser's sub-pixel
    rounding, a pixel every few hundred views, and the interpolated z by up to 0.01 mm); with ``front`` (the far
    side culled) the same pixels, z within a few float steps.

    Its own moderngl context (standalone EGL), not a ``Renderer``'s, whose one read-back per view serialises the
    draw and the rasterisation."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, px: int, batch: int = _BATCH,
                 front: str | None = None, slots: int = 2):
        import moderngl

        from partpose.errors import InputError

        v = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
        f = np.ascontiguousarray(faces, np.uint32).reshape(-1, 3)
        if len(v) == 0 or len(f) == 0:
            raise InputError("viewpoint model: the mesh has no vertices or faces")
        lo, hi = v.min(axis=0), v.max(axis=0)
        # the Renderer's bounding sphere: its near/far per view, so the same depth-test precision
        self.center = ((lo + hi) / 2).astype(np.float64)
        self.radius = float(np.linalg.norm(v - self.center, axis=1).max()) + 1e-3
        self.px, self.batch, self.front = int(px), int(batch), front  # front: cull the other side (front_winding)
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # noqa: BLE001 - report the driver problem in one line
            raise InputError(f"could not create an EGL OpenGL context ({type(e).__name__}: {e})") from None
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=_VS_Z, fragment_shader=_FS_Z)
        self.vbo = ctx.buffer(v.tobytes())
        self.ibo = ctx.buffer(f.tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "3f", "in_pos")], self.ibo, 4)
        size = (self.px, self.px)
        # ``slots`` sets of framebuffers: a batch is drawn into one while the previous one is read and worked on
        self.rbs = [(ctx.renderbuffer(size, components=1, dtype="f4"), ctx.depth_renderbuffer(size))
                    for _ in range(self.batch * slots)]
        self.fbos = [ctx.framebuffer([z], d) for z, d in self.rbs]
        self._spare_rb = ctx.renderbuffer((1, 1), components=1, dtype="f4")
        self._spare = ctx.framebuffer([self._spare_rb])
        self._drawn = [0] * slots

    def draw(self, cam_from_obj: np.ndarray, K: np.ndarray, slot: int = 0) -> None:
        """Queue the renders of ``cam_from_obj`` (B, 4, 4) mm, B <= ``batch``, into framebuffer set ``slot`` and
        return: llvmpipe rasterises them on its threads meanwhile (``read`` waits for them)."""
        from partpose.render import projection_from_K

        ctx, S = self.ctx, self.px
        if len(cam_from_obj) > self.batch:
            raise ValueError(f"{len(cam_from_obj)} views for a batch of {self.batch}")
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.BLEND)
        if self.front is None:
            ctx.disable(ctx.CULL_FACE)
        else:  # a closed mesh: the triangles facing away are never the nearest (llvmpipe sets up ~half as many)
            ctx.enable(ctx.CULL_FACE)
            ctx.front_face, ctx.cull_face = self.front, "back"
        u_mv, u_proj = self.prog["u_mv"], self.prog["u_proj"]
        for T, fbo in zip(cam_from_obj, self.fbos[slot * self.batch:]):
            zc = float((T[:3, :3] @ self.center + T[:3, 3])[2])
            far = max((zc + self.radius) * 1.01 + 1.0, 2.0)
            near = max((zc - self.radius) * 0.99, 1.0)
            if near >= far:
                near, far = 1.0, 2.0
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            u_proj.write(_gl_mat(projection_from_K(K, S, S, near, far)))
            u_mv.write(_gl_mat(T))
            self.vao.render()
        self._spare.use()  # binding another framebuffer hands the last view's triangles to the rasteriser too
        self._drawn[slot] = len(cam_from_obj)

    def read(self, slot: int = 0) -> np.ndarray:
        """The views last drawn into ``slot`` -> (B, px, px) float32 camera z in mm, 0 = background, image rows top
        first (the projection flips v)."""
        S = self.px
        out = np.empty((self._drawn[slot], S, S), np.float32)
        for j in range(len(out)):
            self.fbos[slot * self.batch + j].read_into(out[j], components=1, attachment=0, alignment=1, dtype="f4")
        return out

    def render(self, cam_from_obj: np.ndarray, K: np.ndarray) -> np.ndarray:
        """``cam_from_obj`` (B, 4, 4) mm, B <= ``batch``; ``K`` (3, 3) of a ``px`` x ``px`` camera -> ``read``'s
        (B, px, px) depth: ``draw`` and ``read`` in one."""
        self.draw(cam_from_obj, K, 0)
        return self.read(0)

    def release(self) -> None:
        for o in (self.vao, self.vbo, self.ibo, self.prog, *self.fbos, *(r for zd in self.rbs for r in zd),
                  self._spare, self._spare_rb):
            o.release()
        self.ctx.release()


def _egl_current():
    """The calling thread's current EGL context (display, draw and read surfaces, context) with the library, or
    None (none current, no libEGL): a build makes its own context current and releases it, which would leave a
    ``Renderer`` that drew before it drawing into no context (docs/ARCHITECTURE.md, "Two Renderers in one
    thread"); ``_egl_restore`` makes the caller's current again."""
    import ctypes

    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        return None
    for fn in (egl.eglGetCurrentDisplay, egl.eglGetCurrentContext, egl.eglGetCurrentSurface):
        fn.restype = ctypes.c_void_p
    egl.eglGetCurrentSurface.argtypes = [ctypes.c_int]
    ctx = egl.eglGetCurrentContext()
    if not ctx:
        return None
    EGL_DRAW, EGL_READ = 0x3059, 0x305A
    return (egl, egl.eglGetCurrentDisplay(), egl.eglGetCurrentSurface(EGL_DRAW), egl.eglGetCurrentSurface(EGL_READ),
            ctx)


def _egl_restore(saved) -> None:
    import ctypes

    if saved is None:
        return
    egl, *args = saved
    egl.eglMakeCurrent.argtypes = [ctypes.c_void_p] * 4
    egl.eglMakeCurrent.restype = ctypes.c_uint
    egl.eglMakeCurrent(*args)


def _gl_mat(m: np.ndarray) -> bytes:
    return np.ascontiguousarray(np.asarray(m).T, dtype=np.float32).tobytes()  # GL is column-major


def render_mesh(model, max_faces: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The triangles the views are rendered from: ``model``'s mesh, quadric-decimated (``ObjectModel.decimated``) to
    at most ``max_faces`` triangles when it has more (0: never) -> vertices (n, 3) float32 mm, faces (m, 3) int64,
    in the Morton order of the faces' centres. The order changes no pixel (the depth test keeps the nearest surface;
    only exactly coincident triangles could trade places); it lets llvmpipe reuse shaded vertices (measured: a
    quarter less draw time than the order of the LM-O PLY files)."""
    m = model.decimated(int(max_faces)) if 0 < max_faces < len(model.faces) else model
    v = np.asarray(m.vertices, np.float32).reshape(-1, 3)
    f = np.asarray(m.faces, np.int64).reshape(-1, 3)
    c = v[f].mean(axis=1)
    lo, span = c.min(axis=0), max(float(np.ptp(c, axis=0).max()), 1e-9)
    q = ((c - lo) / span * 1023).astype(np.int64)  # 10 bits per axis
    code = np.zeros(len(f), np.int64)
    for b in range(10):
        for a in range(3):
            code |= ((q[:, a] >> b) & 1) << (3 * b + a)
    return v, f[np.argsort(code, kind="stable")]


def front_winding(vertices: np.ndarray, faces: np.ndarray) -> str | None:
    """The window-space winding ('cw' / 'ccw') of the triangles that face the camera in this module's renders, when
    the mesh is closed and consistently wound (then the nearest surface along every ray from outside is one of
    them, so drawing only those changes no pixel); None otherwise (draw both sides). The projection flips image
    rows (``projection_from_K``), so outward-wound triangles (positive volume) appear clockwise."""
    import trimesh

    t = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    if not (t.is_watertight and t.is_winding_consistent):
        return None
    vol = float(t.volume)
    return None if abs(vol) < 1e-9 else ("cw" if vol > 0 else "ccw")


def view_poses(dirs: np.ndarray, centre: np.ndarray, dist: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cameras of the views: for unit ``dirs`` (V, 3) (object centre -> camera), cameras ``dist`` mm from
    ``centre`` looking at it (up = +z, or +y near the poles; ``geometry.rotations.look_at_rotmat`` for all views at
    once) -> ``obj_from_cam`` rotations (V, 3, 3), camera centres ``eye`` (V, 3) and ``cam_from_obj`` (V, 4, 4),
    object frame mm."""
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    eyes = np.asarray(centre, np.float64) + d * dist
    z = np.asarray(centre, np.float64) - eyes
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    up = np.where(np.abs(d[:, 2:3]) < 0.99, [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    x = np.cross(z, up)
    along = np.linalg.norm(x, axis=1) < 1e-8  # looking along up: another up
    x[along] = np.cross(z[along], np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    R_oc = np.stack([x, np.cross(z, x), z], axis=2)
    T = np.zeros((len(d), 4, 4))
    T[:, :3, :3] = R_oc.transpose(0, 2, 1)
    T[:, :3, 3] = -np.einsum("vji,vj->vi", R_oc, eyes)
    T[:, 3, 3] = 1.0
    return R_oc, eyes, T


def interior_edges(depth: np.ndarray, rgb: np.ndarray, f: float, diameter: float, n: int, config,
                   rng) -> tuple[np.ndarray, np.ndarray]:
    """Edge pixels inside the silhouette of one rendered view (``config``: the ``ViewpointConfig``): inner occluding contours (depth steps), creases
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
