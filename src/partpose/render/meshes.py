"""A renderer's models: the validated CPU copy of one ``ObjectModel`` and its GL objects in one context.

The CPU copy is kept so that a pickled or re-created context can upload the mesh again. Vertex layout: one
interleaved float32 VBO of position (mm, object frame), normal, colour (0..1), uv; a uint32 triangle IBO.
"""

from __future__ import annotations

import copy

import numpy as np

from partpose.errors import InputError

#: Floats per vertex in the interleaved VBO: position, normal, colour, uv.
STRIDE = 3 + 3 + 3 + 2


class Mesh:
    """CPU copy of one model and, once uploaded, its GL objects (``gl``: dict, or None)."""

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
        data = np.zeros((n_v, STRIDE), dtype=np.float32)
        data[:, 0:3] = v
        normals = getattr(model, "normals", None)
        if normals is not None and np.shape(normals) == (n_v, 3):
            data[:, 3:6] = np.nan_to_num(np.asarray(normals, dtype=np.float32))
        else:
            data[:, 3:6] = vertex_normals(v, f)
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

    def without_gl(self) -> Mesh:
        """A copy sharing the CPU arrays but no GL objects (for pickling: GL names mean nothing elsewhere)."""
        m = copy.copy(self)
        m.gl = None
        return m


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(N, 3) float32 unit vertex normals: area-weighted sum of the incident face normals, 0 where degenerate."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 0, n / np.maximum(ln, 1e-12), 0).astype(np.float32)


def upload(ctx, programs, mesh: Mesh) -> dict:
    """Create ``mesh``'s buffers, one vertex array per program and its texture in ``ctx`` (which must be the
    current context: moderngl creates objects in whichever context is current). Idempotent."""
    if mesh.gl is not None:
        return mesh.gl
    vbo = ctx.buffer(mesh.data.tobytes())
    ibo = ctx.buffer(mesh.faces.tobytes())
    gl = {
        "vbo": vbo,
        "ibo": ibo,
        "full": ctx.vertex_array(
            programs.full, [(vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")], ibo, 4
        ),
        "geom": ctx.vertex_array(programs.geom, [(vbo, "3f 32x", "in_pos")], ibo, 4),
        "mask": ctx.vertex_array(programs.mask, [(vbo, "3f 32x", "in_pos")], ibo, 4),
        "tex": None,
    }
    if mesh.texture_image is not None:
        th, tw = mesh.texture_image.shape[:2]
        tex = ctx.texture((tw, th), 3, mesh.texture_image.tobytes(), alignment=1)
        tex.build_mipmaps()
        gl["tex"] = tex
    mesh.gl = gl
    return gl


def release_gl(mesh: Mesh) -> None:
    """Free ``mesh``'s GL objects (its context must be current) and forget them."""
    if mesh.gl is not None:
        for o in mesh.gl.values():
            if o is not None:
                o.release()
    mesh.gl = None
