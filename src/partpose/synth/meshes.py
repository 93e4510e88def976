"""Meshes the synthetic scenes use: decimated render copies of the parts (vertex colours kept), unit primitives
for distractors / bins / floors, convex collision hulls for pybullet."""

from __future__ import annotations

import numpy as np

from partpose.data.catalog import ObjectModel

#: Keys of the non-part meshes in the renderer.
BOX, CYLINDER, SPHERE, FLOOR = "_box", "_cylinder", "_sphere", "_floor"
PRIMITIVES = (BOX, CYLINDER, SPHERE)
N_FLOOR_TEXTURES = 6


def render_copy(model: ObjectModel, max_faces: int) -> ObjectModel:
    """A decimated copy of ``model`` for fast rendering (``max_faces <= 0``: the model itself). Vertex colours are
    carried over from the nearest original vertex. At 3000 faces the LM-O silhouettes match the full meshes with
    IoU >= 0.995 at 0.5-1.6 m."""
    if max_faces <= 0 or len(model.faces) <= max_faces:
        return model
    d = model.decimated(int(max_faces))
    colors = None
    if model.colors is not None:
        from scipy.spatial import cKDTree

        _, idx = cKDTree(model.vertices).query(d.vertices, k=1)
        colors = model.colors[idx]
    return ObjectModel(model.obj_id, d.vertices, d.faces, d.normals, colors, info=dict(model.info), path=model.path)


def _model(key_id: int, mesh, colors=None, uv=None, texture=None) -> ObjectModel:
    v = np.asarray(mesh.vertices, dtype=np.float32)
    return ObjectModel(key_id, v, np.asarray(mesh.faces, dtype=np.int32),
                       np.asarray(mesh.vertex_normals, dtype=np.float32), colors, uv=uv, texture=texture,
                       info={"diameter": float(np.linalg.norm(v.max(0) - v.min(0)))})


def primitive_models() -> dict[str, ObjectModel]:
    """Unit primitives (1 mm box, cylinder of diameter and height 1 along z, sphere of diameter 1); scale them with
    a diagonal matrix in the pose. Faces are split so that flat faces get flat normals."""
    import trimesh

    box = trimesh.creation.box((1.0, 1.0, 1.0))
    box = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3), np.arange(len(box.faces) * 3).reshape(-1, 3),
                          process=False)
    cyl = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=32)
    cyl = trimesh.Trimesh(cyl.vertices[cyl.faces].reshape(-1, 3), np.arange(len(cyl.faces) * 3).reshape(-1, 3),
                          process=False)
    sph = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    return {BOX: _model(-1, box), CYLINDER: _model(-2, cyl), SPHERE: _model(-3, sph)}


def floor_models(size_mm: float = 1.0) -> dict[str, ObjectModel]:
    """Unit square floors (z = 0, 1 x 1) with procedural textures (fixed seeds; tint them per image)."""
    import trimesh

    from partpose.synth.backgrounds import background

    out = {}
    v = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], dtype=np.float64) * size_mm
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    for k in range(N_FLOOR_TEXTURES):
        tex = background(np.random.default_rng(1000 + k), 512, 512)
        mesh = trimesh.Trimesh(v, f, process=False)
        out[f"{FLOOR}{k}"] = _model(-10 - k, mesh, uv=uv, texture=tex)
    return out


def convex_hull_m(model: ObjectModel, max_points: int = 100) -> np.ndarray:
    """Convex-hull vertices (metres) of a part, reduced to at most ``max_points`` (farthest point sampling)."""
    from scipy.spatial import ConvexHull

    v = np.asarray(model.vertices, dtype=np.float64)
    hv = v[ConvexHull(v).vertices]
    if len(hv) > max_points:
        from partpose.geometry.keypoints import farthest_point_sampling

        hv = hv[farthest_point_sampling(hv, max_points)]
        hv = hv[ConvexHull(hv).vertices]
    return hv / 1000.0
