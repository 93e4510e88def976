"""Object catalog: CAD meshes (PLY, OBJ, STL) with their BOP ``models_info`` (mm).

``models_info`` is computed like bop_toolkit ``calc_model_info``: ``diameter`` is the largest distance between
two vertices (computed on the convex hull, which gives the same maximum), ``min_*`` / ``size_*`` the
axis-aligned extents. Symmetries are taken from an existing ``models_info.json`` when present.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from partpose.errors import InputError
from partpose.geometry.keypoints import bbox_corners, fps_keypoints
from partpose.geometry.symmetry import is_symmetric, symmetry_transforms

MESH_SUFFIXES = (".ply", ".obj", ".stl")
#: Diameters (mm) outside this range are probably a unit mistake for an industrial part.
PLAUSIBLE_DIAMETER_MM = (2.0, 5000.0)


def check_units(diameter: float, units: str = "mm", name: str = "model") -> None:
    """Raise InputError when a model's diameter looks like the wrong unit (metres given where mm are expected
    or the reverse). ``diameter`` is in the file's units; ``units`` is what the caller expects them to be."""
    if not np.isfinite(diameter) or diameter <= 0:
        raise InputError(f"{name}: degenerate mesh (diameter {diameter})")
    d_mm = diameter * (1000.0 if units == "m" else 1.0)
    lo, hi = PLAUSIBLE_DIAMETER_MM
    if d_mm < lo:
        hint = " It looks like metres: pass --units m or scale the model by 1000." if units == "mm" else ""
        raise InputError(f"{name}: diameter {diameter:g} {units} is implausibly small for a part.{hint}")
    if d_mm > hi:
        hint = " It looks like millimetres: pass --units mm." if units == "m" else " Is it in micrometres?"
        raise InputError(f"{name}: diameter {diameter:g} {units} is implausibly large for a part.{hint}")


def compute_model_info(vertices, diameter: float | None = None) -> dict:
    """BOP models_info entry (mm) for a vertex array (N, 3); ``diameter`` (mm) when already known."""
    v = np.asarray(vertices, dtype=np.float64)
    mn, mx = v.min(axis=0), v.max(axis=0)
    info = {f"min_{a}": float(mn[i]) for i, a in enumerate("xyz")}
    info.update({f"size_{a}": float(mx[i] - mn[i]) for i, a in enumerate("xyz")})
    info["diameter"] = float(_diameter(v) if diameter is None else diameter)
    return info


def _diameter(v: np.ndarray) -> float:
    try:
        from scipy.spatial import ConvexHull

        hv = v[ConvexHull(v).vertices]
    except Exception:  # flat or tiny point sets: use all points
        hv = v
    best = 0.0
    for i in range(0, len(hv), 512):  # blockwise to keep memory bounded
        d = np.linalg.norm(hv[i : i + 512, None, :] - hv[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best


@dataclass(eq=False)
class ObjectModel:
    """One part. ``vertices`` (N, 3) float32 mm in the object frame, ``faces`` (F, 3) int32, ``normals`` (N, 3),
    ``colors`` (N, 3) uint8 vertex colours or None; ``texture`` (H, W, 3) uint8 with ``uv`` (N, 2) when textured."""

    obj_id: int
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def diameter(self) -> float:
        return float(self.info["diameter"])

    @property
    def symmetric(self) -> bool:
        return is_symmetric(self.info)

    @cached_property
    def symmetries(self):
        """Symmetry transforms ``obj_from_obj`` (identity first), discretised like bop_toolkit."""
        return symmetry_transforms(self.info)

    @cached_property
    def keypoints(self) -> np.ndarray:
        """(9, 3) mm: 8 FPS surface keypoints + box centre (PVNet, seeds 001/002)."""
        return fps_keypoints(self.vertices, 8)

    @cached_property
    def bbox_corners(self) -> np.ndarray:
        return bbox_corners(self.info)

    @cached_property
    def content_key(self) -> str:
        """16 hex digits of the geometry (vertices and faces): the key of every cache derived from it."""
        import hashlib

        h = hashlib.sha1(np.ascontiguousarray(self.vertices, np.float32).tobytes())
        h.update(np.ascontiguousarray(self.faces, np.int32).tobytes())
        return h.hexdigest()[:16]

    def sample_surface(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points (n, 3) mm sampled uniformly on the surface (area-weighted, trimesh) with their faces' unit
        normals (n, 3), object frame, deterministic for ``seed``. Cached on disk (``data/cache.py``) keyed by the
        geometry, ``n`` and ``seed``: trimesh's sampling of an LM-O mesh takes 30 ms, the file 1 ms."""

        def build():
            pts, fi, mesh = self._sample_faces(n, seed)
            return {"points": pts, "normals": np.asarray(mesh.face_normals[fi], dtype=np.float64)}

        z = self._cached(f"surface-{self.content_key}-{int(n)}-{int(seed)}", int(n), ("points", "normals"), build)
        return z["points"], z["normals"]

    def sample_surface_colors(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
        """``sample_surface``'s points (n, 3) mm with their face's mean vertex colour (n, 3) float RGB 0..255;
        None when the model has no vertex colours."""
        if self.colors is None:
            return None
        import hashlib

        def build():
            pts, fi, _ = self._sample_faces(n, seed)
            return {"points": pts,
                    "colours": np.asarray(self.colors, np.float64)[:, :3][np.asarray(self.faces)[fi]].mean(axis=1)}

        h = hashlib.sha1(np.ascontiguousarray(self.colors).tobytes()).hexdigest()[:8]
        z = self._cached(f"surface-{self.content_key}-{h}-{int(n)}-{int(seed)}.colours", int(n), ("points", "colours"),
                         build)
        return z["points"], z["colours"]

    def _cached(self, name: str, n: int, keys: tuple[str, ...], build) -> dict:
        """``build()`` -> {key: (n, 3) array for each of ``keys``}, cached on disk as ``obj_<id>.<name>.npz``
        (``data/cache.py``); a cached file without those keys or with other shapes is rebuilt."""
        from partpose.data.cache import cache_paths, load_npz, save_npz

        paths = cache_paths(self.path, "meshes", f"obj_{int(self.obj_id):06d}.{name}.npz")
        z = load_npz(paths, keys)
        if z is not None and all(z[k].shape == (n, 3) for k in keys):
            return z
        z = build()
        save_npz(paths, **z)
        return z

    def _sample_faces(self, n: int, seed: int):
        import trimesh

        mesh = trimesh.Trimesh(np.asarray(self.vertices, np.float64), np.asarray(self.faces), process=False)
        pts, fi = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
        return np.asarray(pts, dtype=np.float64), np.asarray(fi), mesh

    def sample_points(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` points (n, 3) sampled uniformly on the surface (area-weighted), deterministic for ``seed``."""
        return self.sample_surface(n, seed)[0]

    def decimated(self, target_faces: int) -> ObjectModel:
        """A copy with at most ``target_faces`` triangles (quadric decimation, Open3D), for collision/registration."""
        if len(self.faces) <= target_faces:
            return self
        from partpose.data.cache import cache_paths, load_npz, save_npz

        # cached (quadric decimation of an LM-O mesh takes 0.2 s), keyed by the mesh itself and the target
        paths = cache_paths(self.path, "meshes",
                            f"obj_{int(self.obj_id):06d}.decimated-{self.content_key}-{int(target_faces)}.npz")
        z = load_npz(paths, ("vertices", "faces", "normals"))
        if z is not None:
            return ObjectModel(self.obj_id, z["vertices"], z["faces"], z["normals"], None, info=dict(self.info),
                               path=self.path)
        import open3d as o3d  # only to decimate (its import takes 0.6 s)

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
            o3d.utility.Vector3iVector(self.faces.astype(np.int32)),
        )
        m = m.simplify_quadric_decimation(int(target_faces))
        m.compute_vertex_normals()
        arrays = dict(vertices=np.asarray(m.vertices, dtype=np.float32), faces=np.asarray(m.triangles, dtype=np.int32),
                      normals=np.asarray(m.vertex_normals, dtype=np.float32))
        save_npz(paths, **arrays)
        return ObjectModel(self.obj_id, arrays["vertices"], arrays["faces"], arrays["normals"], None,
                           info=dict(self.info), path=self.path)


MESH_CACHE_VERSION = 1
_MESH_KEYS = ("vertices", "faces", "normals", "hull_diameter")


def load_mesh(path, obj_id: int = 0, units: str = "mm", info: dict | None = None, cache: bool = True) -> ObjectModel:
    """Load a PLY/OBJ/STL mesh with trimesh; convert to mm; keep vertex colours or a texture when present.

    ``cache``: the parsed arrays are kept in an .npz keyed by the file's content hash and ``units``
    (``data/cache.py``: beside the model or in the user cache), so a later load reads arrays instead of parsing
    the file and computing its hull diameter again (2-3 s for the 8 LM-O meshes); a changed model file has a new
    key, a damaged cache file is rebuilt."""
    import hashlib

    from partpose.data.cache import cache_paths, load_npz, save_npz

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: model file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format {path.suffix!r} (use one of {', '.join(MESH_SUFFIXES)})")
    paths = []
    if cache:
        key = hashlib.sha1(path.read_bytes() + f"|{units}|{MESH_CACHE_VERSION}".encode()).hexdigest()[:16]
        paths = cache_paths(path, "meshes", f"{path.stem}.mesh-{key}.npz")
        z = load_npz(paths, _MESH_KEYS)
        if z is not None:
            return _model_from_arrays(z, obj_id, info, path)
    model, hull_mm = _parse_mesh(path, obj_id, units, info)
    if cache:
        arrays = dict(vertices=model.vertices, faces=model.faces, normals=model.normals, hull_diameter=np.float64(hull_mm))
        arrays.update({k: getattr(model, k) for k in ("colors", "uv", "texture") if getattr(model, k) is not None})
        save_npz(paths, **arrays)
    return model


def _model_from_arrays(z: dict, obj_id: int, info: dict | None, path: Path) -> ObjectModel:
    model_info = compute_model_info(z["vertices"], float(z["hull_diameter"]))
    if info:
        model_info.update({k: info[k] for k in info if k.startswith("symmetries") or k == "diameter"})
    return ObjectModel(int(obj_id), z["vertices"], z["faces"], z["normals"], z.get("colors"), z.get("uv"),
                       z.get("texture"), info=model_info, path=path)


def _parse_mesh(path: Path, obj_id: int, units: str, info: dict | None) -> tuple[ObjectModel, float]:
    """``load_mesh`` without the cache: parse the file with trimesh. Returns the model and its hull diameter (mm)."""
    import trimesh

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:
        raise InputError(f"{path}: could not read mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: file holds no triangles")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{path}: mesh has NaN/inf vertices")
    diam = _diameter(v)
    check_units(diam, units, name=str(path))
    if units == "m":
        v = v * 1000.0
    colors = uv = texture = None
    visual = mesh.visual
    if getattr(visual, "kind", None) == "vertex":
        vc = np.asarray(visual.vertex_colors)
        if vc.shape[0] == len(v):
            colors = vc[:, :3].astype(np.uint8)
    elif getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
        img = getattr(visual.material, "image", None) or getattr(visual.material, "baseColorTexture", None)
        if img is not None:
            uv = np.asarray(visual.uv, dtype=np.float32)
            texture = np.asarray(img.convert("RGB"), dtype=np.uint8)
    normals = np.asarray(trimesh.Trimesh(v, mesh.faces, process=False).vertex_normals, dtype=np.float32)
    model_info = compute_model_info(v, diam * (1000.0 if units == "m" else 1.0))  # the hull diameter once
    hull_mm = model_info["diameter"]  # before models_info.json's published one replaces it
    if info:
        # keep symmetries (and the published diameter) from models_info.json
        model_info.update({k: info[k] for k in info if k.startswith("symmetries") or k == "diameter"})
    return ObjectModel(
        obj_id=int(obj_id),
        vertices=v.astype(np.float32),
        faces=np.asarray(mesh.faces, dtype=np.int32),
        normals=normals,
        colors=colors,
        uv=uv,
        texture=texture,
        info=model_info,
        path=path,
    ), hull_mm


_ID_RE = re.compile(r"(\d+)")


class Catalog:
    """The parts partpose knows: ``obj_id -> ObjectModel``. Meshes load lazily on first access."""

    def __init__(self, paths: dict[int, Path], infos: dict[int, dict] | None = None, units: str = "mm"):
        self._paths = {int(k): Path(v) for k, v in paths.items()}
        self._infos = {int(k): v for k, v in (infos or {}).items()}
        self._models: dict[int, ObjectModel] = {}
        self.units = units
        self.parent: Catalog | None = None

    @classmethod
    def from_dir(cls, models_dir, units: str = "mm") -> Catalog:
        """A BOP ``models/`` folder (``obj_000001.ply`` + ``models_info.json``) or any folder of meshes; ids come
        from the digits in each file name (``obj_000005.ply`` -> 5), else by sorted order from 1."""
        from partpose.data.io import read_json

        d = Path(models_dir)
        if not d.is_dir():
            raise InputError(f"{d}: models folder not found")
        files = sorted(p for p in d.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        if not files:
            raise InputError(f"{d}: no mesh files ({', '.join(MESH_SUFFIXES)}) in the models folder")
        paths: dict[int, Path] = {}
        for i, p in enumerate(files, start=1):
            m = _ID_RE.findall(p.stem)
            oid = int(m[-1]) if m else i
            if oid in paths:
                raise InputError(f"{p}: obj_id {oid} also used by {paths[oid].name}")
            paths[oid] = p
        infos = {}
        info_path = d / "models_info.json"
        if info_path.exists():
            raw = read_json(info_path)
            infos = {int(k): v for k, v in raw.items()}
        return cls(paths, infos, units=units)

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self._paths)

    def __contains__(self, obj_id) -> bool:
        return int(obj_id) in self._paths

    def __len__(self) -> int:
        return len(self._paths)

    def __iter__(self):
        return iter(self.obj_ids)

    def __getitem__(self, obj_id) -> ObjectModel:
        oid = int(obj_id)
        if oid not in self._paths:
            raise InputError(f"unknown obj_id {oid}; the catalog has {self.obj_ids}")
        if oid not in self._models:
            self._models[oid] = load_mesh(self._paths[oid], oid, units=self.units, info=self._infos.get(oid))
        return self._models[oid]

    def info(self, obj_id) -> dict:
        """models_info entry; from models_info.json when given (no mesh load), else computed from the mesh."""
        oid = int(obj_id)
        if oid in self._infos and "diameter" in self._infos[oid]:
            return self._infos[oid]
        return self[oid].info

    def models_info(self) -> dict[int, dict]:
        return {oid: self.info(oid) for oid in self.obj_ids}

    def subset(self, obj_ids) -> Catalog:
        """The objects ``obj_ids`` of this catalog (ids it does not hold are left out) as a ``Catalog`` that shares
        the loaded meshes with this one: a model loads once, in whichever of the two asks first. ``parent`` is this
        catalog."""
        ids = {int(o) for o in obj_ids} & set(self._paths)
        sub = Catalog({o: self._paths[o] for o in ids}, {o: v for o, v in self._infos.items() if o in ids},
                      units=self.units)
        sub._models = self._models
        sub.parent = self
        return sub
