"""Meshes the synthetic scenes use: decimated render copies of the parts (vertex colours kept), unit primitives
for distractors / bins / floors, convex collision hulls for pybullet."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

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


#: Bump when render_copy's output changes (invalidates the on-disk cache).
CACHE_VERSION = 1


def cache_dir() -> Path:
    """Where decimated render copies are cached: ``$PARTPOSE_CACHE/meshes`` or ``~/.cache/partpose/meshes``."""
    root = os.environ.get("PARTPOSE_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "partpose") / "meshes"


def _cache_key(mesh_path: Path, info_path: Path | None, obj_id: int, units: str, max_faces: int) -> str:
    h = hashlib.sha256()
    h.update(f"v{CACHE_VERSION}|{obj_id}|{units}|{int(max_faces)}|".encode())
    h.update(Path(mesh_path).read_bytes())
    if info_path is not None and Path(info_path).exists():
        h.update(Path(info_path).read_bytes())
    return h.hexdigest()[:32]


def cached_render_copies(models_dir, max_faces: int, units: str = "mm", cache: Path | None = None,
                         ) -> list[ObjectModel]:
    """``render_copy`` of every model in ``models_dir``, cached on disk keyed by the mesh file's bytes, the
    models_info.json bytes, units and ``max_faces`` (a hit skips loading and decimation: ~1 s instead of 10-25 s
    for LM-O). Textured models are not cached. Cached copies are bit-identical to fresh ones."""
    from partpose.data.catalog import Catalog

    cat = Catalog.from_dir(models_dir, units=units)
    cache = cache_dir() if cache is None else Path(cache)
    info_path = Path(models_dir) / "models_info.json"
    out = []
    for o in cat.obj_ids:
        mesh_path = cat._paths[o]  # noqa: SLF001 - the file whose bytes key the cache
        key = _cache_key(mesh_path, info_path, o, units, max_faces)
        f = cache / f"{key}.npz"
        if f.exists():
            try:
                with np.load(f, allow_pickle=False) as z:
                    colors = z["colors"] if z["colors"].size else None
                    out.append(ObjectModel(o, z["vertices"], z["faces"], z["normals"], colors,
                                           info=json.loads(str(z["info"])), path=mesh_path))
                continue
            except (OSError, ValueError, KeyError):
                pass  # unreadable entry: rebuild it
        m = render_copy(cat[o], max_faces)
        out.append(m)
        if m.texture is not None or m.uv is not None:
            continue
        try:
            cache.mkdir(parents=True, exist_ok=True)
            tmp = cache / f".{key}.{os.getpid()}.tmp.npz"
            np.savez(tmp, vertices=m.vertices, faces=m.faces, normals=m.normals,
                     colors=m.colors if m.colors is not None else np.zeros(0, np.uint8), info=json.dumps(m.info))
            os.replace(tmp, f)
        except (OSError, TypeError):
            pass  # a read-only cache (or info that is not JSON) only costs time
    return out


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
