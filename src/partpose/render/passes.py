"""The renderer's GL passes: shaders, framebuffers and the draws of one context.

* full pass: Blinn-Phong RGB (``Lighting``), camera z (mm, float32) and instance id (+1, 0 = background) into
  one framebuffer with a hardware depth buffer for visibility;
* geometry pass: z and id only (``rgb=False`` and ``render_depth``);
* amodal pass: each instance's silhouette alone, no depth test, in bands of one tall R8UI framebuffer.

Every function here acts on the *current* GL context; :class:`partpose.render.renderer.Renderer` makes its own
context current before calling them.
"""

from __future__ import annotations

import numpy as np

from partpose.errors import InputError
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

#: Most instances rendered per amodal-mask batch (stacked vertically in one tall framebuffer).
AMODAL_BATCH = 16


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


def gl_mat(m: np.ndarray) -> bytes:
    """A (4, 4) matrix as the column-major float32 bytes a GL ``mat4`` uniform takes."""
    return np.ascontiguousarray(m.T, dtype=np.float32).tobytes()


class Passes:
    """The three programs of one GL context, their uniforms and the framebuffers they draw into.

    Framebuffers are (re-)created by :meth:`ensure_fbos` / :meth:`ensure_amodal` when the image size changes.
    """

    def __init__(self, ctx):
        self.ctx = ctx
        self.full = ctx.program(vertex_shader=_VS_FULL, fragment_shader=_FS_FULL)
        self.geom = ctx.program(vertex_shader=_VS_GEOM, fragment_shader=_FS_GEOM)
        self.mask = ctx.program(vertex_shader=_VS_MASK, fragment_shader=_FS_MASK)
        self.full["u_tex"].value = 0
        self._fbo_size = None
        self._amodal_size = None
        self.max_size = int(ctx.info["GL_MAX_RENDERBUFFER_SIZE"])
        self._u = {name: self.full[name] for name in (
            "u_mv", "u_proj", "u_id", "u_textured", "u_use_override", "u_override", "u_tint", "u_ambient",
            "u_nlights", "u_light_pos", "u_light_col", "u_spec", "u_shin")}
        self._ug = {name: self.geom[name] for name in ("u_mv", "u_proj", "u_id")}
        self._um = self.mask["u_mvp"]

    # ---- framebuffers --------------------------------------------------------------------------
    def ensure_fbos(self, w: int, h: int) -> None:
        """``fbo_full`` (RGBA8, z f32, id i16) and ``fbo_geom`` (z, id), sharing one depth buffer, of size (w, h)."""
        if self._fbo_size == (w, h):
            return
        if w > self.max_size or h > self.max_size:
            raise InputError(f"image size {w}x{h} exceeds the GL limit of {self.max_size} px")
        ctx = self.ctx
        if self._fbo_size is not None:
            for o in (self.fbo_full, self.fbo_geom, self._rb_rgb, self._rb_z, self._rb_id, self._rb_depth):
                o.release()
        self._rb_rgb = ctx.renderbuffer((w, h), components=4, dtype="f1")
        self._rb_z = ctx.renderbuffer((w, h), components=1, dtype="f4")
        self._rb_id = ctx.renderbuffer((w, h), components=1, dtype="i2")
        self._rb_depth = ctx.depth_renderbuffer((w, h))
        self.fbo_full = ctx.framebuffer([self._rb_rgb, self._rb_z, self._rb_id], self._rb_depth)
        self.fbo_geom = ctx.framebuffer([self._rb_z, self._rb_id], self._rb_depth)
        self._fbo_size = (w, h)

    def ensure_amodal(self, w: int, h: int) -> int:
        """Tall R8UI framebuffer holding up to ``batch`` masks of size (w, h) stacked vertically; returns batch."""
        batch = max(1, min(AMODAL_BATCH, self.max_size // h))
        if self._amodal_size != (w, h):
            if self._amodal_size is not None:
                self._fbo_amodal.release()
                self._rb_amodal.release()
            self._rb_amodal = self.ctx.renderbuffer((w, h * batch), components=1, dtype="u1")
            self._fbo_amodal = self.ctx.framebuffer([self._rb_amodal])
            self._amodal_size = (w, h)
        return batch

    # ---- draws (``items``: [(uploaded Mesh, (4, 4) cam_from_obj mm)], ``proj`` from projection_from_K) ----
    def draw_geom(self, items, proj) -> None:
        """z and instance id of every item into the bound framebuffer (depth-tested)."""
        u = self._ug
        u["u_proj"].write(gl_mat(proj))
        for i, (mesh, T) in enumerate(items):
            u["u_mv"].write(gl_mat(T))
            u["u_id"].value = i + 1
            mesh.gl["geom"].render()

    def draw_full(self, items, proj, lights: Lighting) -> None:
        """Lit RGB, z and instance id of every item into the bound framebuffer (depth-tested)."""
        u = self._u
        u["u_proj"].write(gl_mat(proj))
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
            gl = mesh.gl
            u["u_mv"].write(gl_mat(T))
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

    def amodal(self, items, proj, w: int, h: int) -> list:
        """Each instance alone: (h, w) bool silhouettes drawn without depth test into bands of one tall
        framebuffer. Leaves the depth test enabled."""
        n = len(items)
        if n == 0:
            return []
        ctx = self.ctx
        batch = self.ensure_amodal(w, h)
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
                fbo.viewport = (0, j * h, w, h)
                fbo.scissor = (0, j * h, w, h)
                self._um.write(gl_mat(proj @ T))
                mesh.gl["mask"].render()
            fbo.scissor = None
            buf = np.empty((rows, w), dtype=np.uint8)
            fbo.read_into(buf, viewport=(0, 0, w, rows), components=1, alignment=1, dtype="u1")
            m = buf.view(np.bool_)
            out.extend(m[j * h : (j + 1) * h] for j in range(len(chunk)))
        ctx.enable(ctx.DEPTH_TEST)
        return out
