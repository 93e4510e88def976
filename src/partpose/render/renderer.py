"""Offscreen OpenGL renderer (moderngl, standalone EGL context; Mesa llvmpipe works) for RGB, depth and masks.

Conventions
-----------
* Ideal pinhole from OpenCV ``K``; pixel (u, v) has its centre at integer coordinates (BOP/OpenCV). A pixel is
  covered when its centre lies inside a projected triangle (GL rasterisation rule), no multisampling.
* Returned arrays are image-ordered: row 0 is the top row (v = 0). No flip is needed: the projection maps image
  row v to GL window row v, so ``glReadPixels`` returns rows top-first.
* ``depth`` is camera-space z in mm written by the fragment shader to a float32 attachment (exact for planes up
  to float32 rounding), 0 where nothing was rendered. The hardware z-buffer is only used for visibility, with
  near/far fitted per call to the instances' bounding spheres.
* ``inst`` holds the index (into the ``render`` list) of the visible instance, -1 for background.
* RGB background is black unless ``background`` (H, W, 3) uint8 is given; it is composited where ``inst == -1``.
  Callers doing their own compositing can use ``inst >= 0`` as a hard alpha mask.

One GL context per ``Renderer`` and per process, created lazily on the first ``render`` and current only while a
call of that renderer touches GL (:mod:`partpose.render.context`: two renderers in one thread each draw into
their own context); models added before that are uploaded then (once). A ``Renderer`` pickles without its GL state (meshes are re-uploaded in the
receiving process, e.g. ``spawn`` pools), and one that has not rendered yet may be inherited through ``fork``.
Forking after the parent rendered is refused with an InputError: Mesa EGL hangs in a child forked from a
process that already holds any EGL context, so with ``fork`` pools create no context in the parent (or use
``spawn``/``forkserver``).
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.render.context import GLContext
from partpose.render.lighting import MAX_LIGHTS, Lighting

_VS_FULL = """
#version 330
uniform mat4 u_mv;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
void main() {
    vec4 p = u_mv * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_normal = mat3(u_mv) * in_normal;
    v_color = in_color;
    v_uv = in_uv;
    gl_Position = u_proj * p;
}
"""

_FS_FULL = f"""
#version 330
#define MAX_LIGHTS {MAX_LIGHTS}
uniform int u_id;
uniform int u_textured;
uniform sampler2D u_tex;
uniform int u_use_override;
uniform vec3 u_override;
uniform vec3 u_tint;
uniform vec3 u_ambient;
uniform int u_nlights;
uniform vec4 u_light_pos[MAX_LIGHTS];
uniform vec3 u_light_col[MAX_LIGHTS];
uniform float u_spec;
uniform float u_shin;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec4 f_rgb;
layout(location = 1) out float f_z;
layout(location = 2) out int f_id;
void main() {{
    vec3 base = v_color;
    if (u_textured == 1) base = texture(u_tex, v_uv).rgb;
    if (u_use_override == 1) base = u_override;
    base *= u_tint;
    vec3 V = normalize(-v_pos);
    float nn = length(v_normal);
    vec3 N = nn > 0.0 ? v_normal / nn : V;
    if (dot(N, V) < 0.0) N = -N;  // two-sided lighting
    vec3 c = u_ambient * base;
    for (int i = 0; i < u_nlights; ++i) {{
        vec3 L = u_light_pos[i].w > 0.5 ? normalize(u_light_pos[i].xyz - v_pos) : u_light_pos[i].xyz;
        float d = max(dot(N, L), 0.0);
        vec3 H = normalize(L + V);
        float s = d > 0.0 ? pow(max(dot(N, H), 0.0), u_shin) : 0.0;
        c += u_light_col[i] * (d * base + u_spec * s);
    }}
    f_rgb = vec4(clamp(c, 0.0, 1.0), 1.0);
    f_z = v_pos.z;
    f_id = u_id;
}}
"""

_VS_GEOM = """
#version 330
uniform mat4 u_mv;
uniform mat4 u_proj;
in vec3 in_pos;
out float v_z;
void main() {
    vec4 p = u_mv * vec4(in_pos, 1.0);
    v_z = p.z;
    gl_Position = u_proj * p;
}
"""

_FS_GEOM = """
#version 330
uniform int u_id;
in float v_z;
layout(location = 0) out float f_z;
layout(location = 1) out int f_id;
void main() {
    f_z = v_z;
    f_id = u_id;
}
"""

_VS_MASK = """
#version 330
uniform mat4 u_mvp;
in vec3 in_pos;
void main() {
    gl_Position = u_mvp * vec4(in_pos, 1.0);
}
"""

_FS_MASK = """
#version 330
layout(location = 0) out uint f_m;
void main() {
    f_m = 1u;
}
"""

#: Floats per vertex in the interleaved VBO: position, normal, colour, uv.
_STRIDE = 3 + 3 + 3 + 2
#: Most instances rendered per amodal-mask batch (stacked vertically in one tall framebuffer).
_AMODAL_BATCH = 16


@dataclass
class RenderOutput:
    """Result of :meth:`Renderer.render`; fields not requested are ``None``.

    ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 mm (z), 0 = background; ``inst`` (H, W) int16 visible
    instance index, -1 = background; ``masks_visib[i]`` = ``inst == i``; ``masks_amodal[i]``: instance ``i``
    rendered alone (the full silhouette, occluders ignored).
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    inst: np.ndarray
    masks_visib: list | None
    masks_amodal: list | None


class _Mesh:
    """CPU copy of one model (kept for re-upload after fork) and its GL objects."""

    def __init__(self, model, key):
        v = np.asarray(model.vertices, dtype=np.float32).reshape(-1, 3)
        f = np.asarray(model.faces).reshape(-1, 3)
        n_v = len(v)
        if n_v == 0 or len(f) == 0:
            raise InputError(f"model {key!r} has no vertices or faces")
        if not np.all(np.isfinite(v)):
            raise InputError(f"model {key!r} has NaN/inf vertices")
        if f.min() < 0 or f.max() >= n_v:
            raise InputError(f"model {key!r}: face indices out of range 0..{n_v - 1}")
        data = np.zeros((n_v, _STRIDE), dtype=np.float32)
        data[:, 0:3] = v
        normals = getattr(model, "normals", None)
        if normals is not None and np.shape(normals) == (n_v, 3):
            data[:, 3:6] = np.nan_to_num(np.asarray(normals, dtype=np.float32))
        else:
            data[:, 3:6] = _vertex_normals(v, f)
        colors = getattr(model, "colors", None)
        self.has_colors = colors is not None and np.shape(colors)[0] == n_v
        if self.has_colors:
            c = np.asarray(colors)[:, :3].astype(np.float32)
            data[:, 6:9] = c / 255.0 if np.issubdtype(np.asarray(colors).dtype, np.integer) or c.max() > 1.0 else c
        uv, tex = getattr(model, "uv", None), getattr(model, "texture", None)
        self.texture_image = None
        if uv is not None and tex is not None and np.shape(uv) == (n_v, 2):
            data[:, 9:11] = np.asarray(uv, dtype=np.float32)
            t = np.asarray(tex)
            if t.ndim == 2:
                t = np.repeat(t[..., None], 3, axis=2)
            # image row 0 is the top; GL texture row 0 is t = 0 (bottom, OBJ/PLY uv convention)
            self.texture_image = np.ascontiguousarray(np.flipud(t[..., :3]).astype(np.uint8))
        self.data = data
        self.faces = np.ascontiguousarray(f, dtype=np.uint32)
        lo, hi = v.min(axis=0), v.max(axis=0)
        self.center = ((lo + hi) / 2).astype(np.float64)
        self.radius = float(np.linalg.norm(v - self.center, axis=1).max()) + 1e-3
        self.gl = None  # dict of GL objects once uploaded


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 0, n / np.maximum(ln, 1e-12), 0).astype(np.float32)


def projection_from_K(K, width: int, height: int, near: float, far: float) -> np.ndarray:
    """(4, 4) GL clip matrix for OpenCV ``K`` (pixel centres at integers), mapping image row v to GL window
    row v (so read-back rows are top-first) and camera z in [near, far] to NDC depth [-1, 1]."""
    K = np.asarray(K, dtype=np.float64)
    W, H = float(width), float(height)
    P = np.zeros((4, 4))
    P[0, 0] = 2 * K[0, 0] / W
    P[0, 1] = 2 * K[0, 1] / W
    P[0, 2] = (2 * K[0, 2] + 1 - W) / W
    P[1, 1] = 2 * K[1, 1] / H
    P[1, 2] = (2 * K[1, 2] + 1 - H) / H
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def _gl_mat(m: np.ndarray) -> bytes:
    return np.ascontiguousarray(m.T, dtype=np.float32).tobytes()  # GL is column-major


class Renderer:
    """Offscreen renderer. ``Renderer(width, height)`` creates no GL state until the first ``render``.

    The image size follows the camera of each call (framebuffers are re-created when it changes), so
    ``width``/``height`` are only the initial size. Not thread-safe; use one Renderer per process/thread (any
    number of Renderers may share a thread).
    """

    def __init__(self, width: int = 640, height: int = 480, near: float | None = None, far: float | None = None):
        if int(width) <= 0 or int(height) <= 0:
            raise InputError(f"renderer width/height must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.near, self.far = near, far
        self._meshes: dict = {}
        self._gl = GLContext()
        self._ctx = None  # the moderngl context once programs are compiled in it (current only inside _current)

    # ---- context / resources -------------------------------------------------------------------
    def __getstate__(self):
        d = dict(self.__dict__)
        d["_gl"] = GLContext()
        d["_ctx"] = None
        d["_meshes"] = {k: copy.copy(m) for k, m in self._meshes.items()}  # copies: the sender keeps its GL objects
        for m in d["_meshes"].values():
            m.gl = None
        return d

    @contextmanager
    def _current(self) -> Iterator:
        """``with self._current() as ctx``: this renderer's ``moderngl.Context`` (created and its programs compiled
        on first use), current in this thread for the block only (see :mod:`partpose.render.context`)."""
        with self._gl.scope() as ctx:
            if self._ctx is not ctx:
                self._init_programs(ctx)
            yield ctx

    def _context(self):
        """Create the context now (raises InputError where EGL is unavailable); returns it, not current."""
        with self._current() as ctx:
            return ctx

    def gl_info(self) -> dict:
        """moderngl's ``Context.info`` (``GL_RENDERER``, ``GL_VERSION``, limits) of this renderer's context."""
        with self._current() as ctx:
            return dict(ctx.info)

    def _init_programs(self, ctx) -> None:
        self._ctx = ctx
        self._prog_full = ctx.program(vertex_shader=_VS_FULL, fragment_shader=_FS_FULL)
        self._prog_geom = ctx.program(vertex_shader=_VS_GEOM, fragment_shader=_FS_GEOM)
        self._prog_mask = ctx.program(vertex_shader=_VS_MASK, fragment_shader=_FS_MASK)
        self._prog_full["u_tex"].value = 0
        self._fbo_size = None
        self._amodal_size = None
        self._max_size = int(ctx.info["GL_MAX_RENDERBUFFER_SIZE"])
        self._u = {name: self._prog_full[name] for name in (
            "u_mv", "u_proj", "u_id", "u_textured", "u_use_override", "u_override", "u_tint", "u_ambient",
            "u_nlights", "u_light_pos", "u_light_col", "u_spec", "u_shin")}
        self._ug = {name: self._prog_geom[name] for name in ("u_mv", "u_proj", "u_id")}
        self._um = self._prog_mask["u_mvp"]

    def release(self) -> None:
        """Free the GL context and all GPU objects (models stay registered and are re-uploaded on next use)."""
        self._gl.release()
        self._ctx = None
        for m in self._meshes.values():
            m.gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    def _ensure_fbos(self, w: int, h: int) -> None:
        if self._fbo_size == (w, h):
            return
        if w > self._max_size or h > self._max_size:
            raise InputError(f"image size {w}x{h} exceeds the GL limit of {self._max_size} px")
        ctx = self._ctx
        if self._fbo_size is not None:
            for o in (self._fbo_full, self._fbo_geom, self._rb_rgb, self._rb_z, self._rb_id, self._rb_depth):
                o.release()
        self._rb_rgb = ctx.renderbuffer((w, h), components=4, dtype="f1")
        self._rb_z = ctx.renderbuffer((w, h), components=1, dtype="f4")
        self._rb_id = ctx.renderbuffer((w, h), components=1, dtype="i2")
        self._rb_depth = ctx.depth_renderbuffer((w, h))
        self._fbo_full = ctx.framebuffer([self._rb_rgb, self._rb_z, self._rb_id], self._rb_depth)
        self._fbo_geom = ctx.framebuffer([self._rb_z, self._rb_id], self._rb_depth)
        self._fbo_size = (w, h)

    def _ensure_amodal(self, w: int, h: int) -> int:
        """Tall R8UI framebuffer holding up to ``batch`` masks of size (w, h) stacked vertically."""
        batch = max(1, min(_AMODAL_BATCH, self._max_size // h))
        if self._amodal_size != (w, h):
            if self._amodal_size is not None:
                self._fbo_amodal.release()
                self._rb_amodal.release()
            self._rb_amodal = self._ctx.renderbuffer((w, h * batch), components=1, dtype="u1")
            self._fbo_amodal = self._ctx.framebuffer([self._rb_amodal])
            self._amodal_size = (w, h)
        return batch

    def _upload(self, mesh: _Mesh) -> dict:
        if mesh.gl is not None:
            return mesh.gl
        ctx = self._ctx
        vbo = ctx.buffer(mesh.data.tobytes())
        ibo = ctx.buffer(mesh.faces.tobytes())
        gl = {
            "vbo": vbo,
            "ibo": ibo,
            "full": ctx.vertex_array(
                self._prog_full, [(vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")], ibo, 4
            ),
            "geom": ctx.vertex_array(self._prog_geom, [(vbo, "3f 32x", "in_pos")], ibo, 4),
            "mask": ctx.vertex_array(self._prog_mask, [(vbo, "3f 32x", "in_pos")], ibo, 4),
            "tex": None,
        }
        if mesh.texture_image is not None:
            th, tw = mesh.texture_image.shape[:2]
            tex = ctx.texture((tw, th), 3, mesh.texture_image.tobytes(), alignment=1)
            tex.build_mipmaps()
            gl["tex"] = tex
        mesh.gl = gl
        return gl

    # ---- models --------------------------------------------------------------------------------
    def add_model(self, model, key=None) -> None:
        """Register an ``ObjectModel`` (validated now; uploaded to the GPU now if this renderer already has a
        context, else at the first render). ``key`` defaults to ``model.obj_id``; re-adding a key replaces its
        mesh."""
        key = model.obj_id if key is None else key
        mesh = _Mesh(model, key)
        old = self._meshes.get(key)
        self._meshes[key] = mesh
        if not self._gl.created:  # no context yet, or inherited through fork: uploaded at the first render
            return
        with self._current():  # the old mesh's GL objects and the new ones live in *this* context
            if old is not None and old.gl is not None:
                for o in old.gl.values():
                    if o is not None:
                        o.release()
            self._upload(mesh)

    def has_model(self, key) -> bool:
        return key in self._meshes

    @property
    def keys(self) -> list:
        return list(self._meshes)

    # ---- input checks --------------------------------------------------------------------------
    def _check(self, instances, camera):
        if not isinstance(camera, Camera):
            raise InputError(f"camera must be a partpose Camera, got {type(camera).__name__}")
        if camera.has_distortion:
            raise InputError("the renderer is an ideal pinhole: undistort the images and pass a camera with dist=0")
        items = []
        for i, item in enumerate(instances):
            try:
                key, pose = item
            except (TypeError, ValueError):
                raise InputError(f"instance {i}: expected (model key, cam_from_obj pose), got {item!r}") from None
            if key not in self._meshes:
                raise InputError(f"instance {i}: unknown model key {key!r}; added models: {list(self._meshes)}")
            if isinstance(pose, Pose):
                T = pose.matrix
            else:
                T = np.asarray(pose, dtype=np.float64)
                if T.shape == (16,):
                    T = T.reshape(4, 4)
                if T.shape == (3, 4):
                    T = np.vstack([T, [0, 0, 0, 1]])
                if T.shape != (4, 4):
                    raise InputError(f"instance {i}: pose must be a Pose or a 4x4 matrix, got shape {T.shape}")
            if not np.all(np.isfinite(T)):
                raise InputError(f"instance {i} ({key!r}): pose contains NaN or inf")
            items.append((self._meshes[key], T))
        return items

    def _near_far(self, items) -> tuple[float, float]:
        if not items:
            return 1.0, 10.0
        zc = np.array([(T[:3, :3] @ m.center + T[:3, 3])[2] for m, T in items])
        r = np.array([m.radius for m, _ in items])
        far = self.far if self.far is not None else float(max((zc + r).max() * 1.01 + 1.0, 2.0))
        near = self.near if self.near is not None else float(max((zc - r).min() * 0.99, 1.0))
        if near >= far:  # everything behind the camera: nothing visible anyway
            near, far = 1.0, 2.0
        return near, far

    # ---- rendering -----------------------------------------------------------------------------
    def render(self, instances, camera: Camera, rgb: bool = True, depth: bool = True, masks: bool = True,
               lights: Lighting | None = None, background: np.ndarray | None = None) -> RenderOutput:
        """Render ``[(key, cam_from_obj), ...]`` (Pose or 4x4, mm) seen by ``camera``. See :class:`RenderOutput`.

        ``lights``: :class:`Lighting` for the RGB pass (default: ambient 0.3 + a point light at the camera).
        ``background``: (H, W, 3) uint8 composited behind the objects (RGB only).
        """
        items = self._check(instances, camera)
        w, h = camera.width, camera.height
        if background is not None:
            background = np.asarray(background)
            if background.shape != (h, w, 3):
                raise InputError(f"background must be ({h}, {w}, 3) to match the camera, got {background.shape}")
            if background.dtype != np.uint8:
                raise InputError(f"background must be uint8, got {background.dtype}")
        if rgb:
            lights = Lighting() if lights is None else lights
            lights.validate()
        with self._current() as ctx:
            self._ensure_fbos(w, h)
            self.width, self.height = w, h
            near, far = self._near_far(items)
            proj = projection_from_K(camera.K, w, h, near, far)
            ctx.enable(ctx.DEPTH_TEST)
            ctx.disable(ctx.CULL_FACE | ctx.BLEND)
            if rgb:
                fbo = self._fbo_full
                fbo.use()
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                self._draw_full(items, proj, lights)
            else:
                fbo = self._fbo_geom
                fbo.use()
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                self._draw_geom(items, proj)
            a = 1 if rgb else 0  # attachment index of z in the bound framebuffer
            inst = np.empty((h, w), dtype=np.int16)
            fbo.read_into(inst, components=1, attachment=a + 1, alignment=1, dtype="i2")
            inst -= 1  # ids are stored +1 so that the cleared value 0 means background
            out_depth = None
            if depth:
                out_depth = np.empty((h, w), dtype=np.float32)
                fbo.read_into(out_depth, components=1, attachment=a, alignment=1, dtype="f4")
            out_rgb = None
            if rgb:
                out_rgb = np.empty((h, w, 3), dtype=np.uint8)
                fbo.read_into(out_rgb, components=3, attachment=0, alignment=1, dtype="f1")
                if background is not None:
                    np.copyto(out_rgb, background, where=(inst < 0)[..., None])
            visib = amodal = None
            if masks:
                visib = [inst == i for i in range(len(items))]
                amodal = self._amodal(items, proj, w, h)
        return RenderOutput(out_rgb, out_depth, inst, visib, amodal)

    def render_depth(self, instances, camera: Camera) -> np.ndarray:
        """Depth only: (H, W) float32 z in mm, 0 = background."""
        items = self._check(instances, camera)
        w, h = camera.width, camera.height
        with self._current() as ctx:
            self._ensure_fbos(w, h)
            self.width, self.height = w, h
            proj = projection_from_K(camera.K, w, h, *self._near_far(items))
            ctx.enable(ctx.DEPTH_TEST)
            ctx.disable(ctx.CULL_FACE | ctx.BLEND)
            fbo = self._fbo_geom
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            self._draw_geom(items, proj)
            out = np.empty((h, w), dtype=np.float32)
            fbo.read_into(out, components=1, attachment=0, alignment=1, dtype="f4")
        return out

    def _draw_geom(self, items, proj) -> None:
        u = self._ug
        u["u_proj"].write(_gl_mat(proj))
        for i, (mesh, T) in enumerate(items):
            gl = self._upload(mesh)
            u["u_mv"].write(_gl_mat(T))
            u["u_id"].value = i + 1
            gl["geom"].render()

    def _draw_full(self, items, proj, lights: Lighting) -> None:
        u = self._u
        u["u_proj"].write(_gl_mat(proj))
        u["u_ambient"].value = tuple(np.broadcast_to(np.asarray(lights.ambient, dtype=np.float64), 3).tolist())
        pos = np.zeros((MAX_LIGHTS, 4), dtype=np.float32)
        col = np.zeros((MAX_LIGHTS, 3), dtype=np.float32)
        for k, light in enumerate(lights.lights):
            pos[k], col[k] = light.as_uniform()
        u["u_nlights"].value = len(lights.lights)
        u["u_light_pos"].write(pos.tobytes())
        u["u_light_col"].write(col.tobytes())
        u["u_spec"].value = float(lights.specular)
        u["u_shin"].value = float(max(lights.shininess, 1e-3))
        default = tuple(float(x) for x in np.broadcast_to(lights.default_color, 3))
        for i, ((mesh, T), (override, tint)) in enumerate(zip(items, lights.instance_factors(len(items)))):
            gl = self._upload(mesh)
            u["u_mv"].write(_gl_mat(T))
            u["u_id"].value = i + 1
            textured = gl["tex"] is not None and override is None
            u["u_textured"].value = int(textured)
            if textured:
                gl["tex"].use(0)
            if override is None and not mesh.has_colors and not textured:
                override = default
            u["u_use_override"].value = int(override is not None)
            if override is not None:
                u["u_override"].value = tuple(float(x) for x in override)
            u["u_tint"].value = tuple(float(x) for x in tint)
            gl["full"].render()

    def _amodal(self, items, proj, w: int, h: int) -> list:
        """Each instance alone: silhouettes drawn without depth test into bands of one tall framebuffer."""
        n = len(items)
        if n == 0:
            return []
        ctx = self._ctx
        batch = self._ensure_amodal(w, h)
        fbo = self._fbo_amodal
        fbo.use()
        ctx.disable(ctx.DEPTH_TEST)
        out = []
        for start in range(0, n, batch):
            chunk = items[start : start + batch]
            rows = h * len(chunk)
            fbo.scissor = None
            fbo.viewport = (0, 0, w, rows)
            fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=(0, 0, w, rows))
            for j, (mesh, T) in enumerate(chunk):
                gl = self._upload(mesh)
                fbo.viewport = (0, j * h, w, h)
                fbo.scissor = (0, j * h, w, h)
                self._um.write(_gl_mat(proj @ T))
                gl["mask"].render()
            fbo.scissor = None
            buf = np.empty((rows, w), dtype=np.uint8)
            fbo.read_into(buf, viewport=(0, 0, w, rows), components=1, alignment=1, dtype="u1")
            m = buf.view(np.bool_)
            out.extend(m[j * h : (j + 1) * h] for j in range(len(chunk)))
        ctx.enable(ctx.DEPTH_TEST)
        return out
