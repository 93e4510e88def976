"""Part shapes made in code, as CAD meshes (mm) for tests and benchmarks of parts unlike LM-O's: a thin L-bent
bracket, a tall bottle with a small label bump (near-symmetric), a small hex nut (discrete symmetries) and a
colourless housing. Each function returns an :class:`ObjectModel` (vertices centred on the bounding box,
outward-facing triangles, BOP ``models_info`` with the symmetries the shape has); :func:`write_models` writes a BOP
``models/`` folder (one ``obj_<id, 6 digits>.ply`` per part, e.g. ``obj_000101.ply``, and ``models_info.json``)
that :meth:`Catalog.from_dir` loads.

Closed-form diameters (the largest vertex-to-vertex distance) are given by :data:`CLOSED_FORM_DIAMETER_MM`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.data.io import atomic_path, write_json_atomic


@dataclass(frozen=True)
class BracketSize:
    """L-bent bracket: a base plate ``length_mm`` x ``width_mm`` x ``thickness_mm`` and, at one end, a leg of the
    same thickness rising to ``height_mm`` (outer dimensions)."""

    length_mm: float = 100.0
    width_mm: float = 40.0
    height_mm: float = 50.0
    thickness_mm: float = 12.0


@dataclass(frozen=True)
class BottleSize:
    """Lathe bottle: body radius / height, shoulder up to the neck, neck radius / height; a label bump
    (``bump_*``) proud of the body by ``bump_depth_mm`` (0: none, then the bottle is rotationally symmetric)."""

    body_radius_mm: float = 35.0
    body_height_mm: float = 150.0
    neck_radius_mm: float = 12.0
    shoulder_height_mm: float = 40.0
    neck_height_mm: float = 30.0
    bump_width_mm: float = 24.0
    bump_height_mm: float = 45.0
    bump_depth_mm: float = 5.0
    bump_z_mm: float = 60.0  # bump centre height above the bottom
    sections: int = 48  # lathe segments (even, so opposite rim vertices exist)


@dataclass(frozen=True)
class NutSize:
    """Hexagon nut: circumradius (half the across-corners width), hole radius, height."""

    circumradius_mm: float = 22.0
    hole_radius_mm: float = 10.0
    height_mm: float = 18.0
    per_side: int = 6  # vertices per hexagon side (the hole gets 6 x per_side)


@dataclass(frozen=True)
class HousingSize:
    """Box ``size_mm`` (x, y, z) with a cylindrical boss (radius, height) on top at ``boss_xy_mm`` from the centre."""

    size_mm: tuple[float, float, float] = (90.0, 60.0, 40.0)
    boss_radius_mm: float = 12.0
    boss_height_mm: float = 20.0
    boss_xy_mm: tuple[float, float] = (25.0, 15.0)
    sections: int = 32


def _prism(profile: np.ndarray, cap_tris: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed prism: the counter-clockwise polygon ``profile`` (P, 2) in the (a, b) plane, triangulated by
    ``cap_tris`` (T, 3), extruded along +c by ``depth``. Returns (vertices (2P, 3) as (a, b, c), faces)."""
    p = len(profile)
    v = np.concatenate([np.c_[profile, np.zeros(p)], np.c_[profile, np.full(p, depth)]])
    faces = [t[::-1] for t in cap_tris] + [t + p for t in cap_tris]  # bottom faces -c, top +c
    for i in range(p):
        j = (i + 1) % p
        faces += [[i, j, j + p], [i, j + p, i + p]]
    return v, np.asarray(faces, np.int64)


def _lathe(profile_rz: np.ndarray, sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about z of the open profile (K, 2) of (r, z) from the bottom pole (r = 0) to the top
    pole (r = 0), outward faces."""
    ang = 2 * np.pi * np.arange(sections) / sections
    rings = profile_rz[1:-1]
    v = [[0.0, 0.0, profile_rz[0, 1]]]
    for r, z in rings:
        v += [[r * np.cos(a), r * np.sin(a), z] for a in ang]
    v.append([0.0, 0.0, profile_rz[-1, 1]])
    faces = []
    s = sections
    top = 1 + len(rings) * s
    for k in range(s):
        faces.append([0, 1 + (k + 1) % s, 1 + k])  # bottom fan, normal -z
    for i in range(len(rings) - 1):
        a0, b0 = 1 + i * s, 1 + (i + 1) * s
        for k in range(s):
            k1 = (k + 1) % s
            faces += [[a0 + k, a0 + k1, b0 + k1], [a0 + k, b0 + k1, b0 + k]]
    last = 1 + (len(rings) - 1) * s
    for k in range(s):
        faces.append([last + k, last + (k + 1) % s, top])
    return np.asarray(v, np.float64), np.asarray(faces, np.int64)


def _box_faces(lo, hi, drop_normal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box ``lo``..``hi`` (3,) mm, outward faces; ``drop_normal``: leave out the face with that
    outward normal (a face inside another body)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = {(-1, 0, 0): [0, 1, 3, 2], (1, 0, 0): [4, 6, 7, 5], (0, -1, 0): [0, 4, 5, 1], (0, 1, 0): [2, 3, 7, 6],
             (0, 0, -1): [0, 2, 6, 4], (0, 0, 1): [1, 5, 7, 3]}
    faces = []
    for n, q in quads.items():
        if drop_normal is not None and np.allclose(n, drop_normal):
            continue
        faces += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
    return v, np.asarray(faces, np.int64)


def _merge(*parts) -> tuple[np.ndarray, np.ndarray]:
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def _model(obj_id: int, v: np.ndarray, f: np.ndarray, colors: np.ndarray | None, symmetries: dict) -> ObjectModel:
    """Centre ``v`` on its bounding box; vertex normals; models_info with ``symmetries``."""
    import trimesh

    v = v - 0.5 * (v.min(axis=0) + v.max(axis=0))
    mesh = trimesh.Trimesh(v, f, process=False)
    info = compute_model_info(v)
    info.update(symmetries)
    return ObjectModel(int(obj_id), v.astype(np.float32), f.astype(np.int32),
                       np.asarray(mesh.vertex_normals, np.float32), colors, info=info)


def bracket(obj_id: int = 101, size: BracketSize = BracketSize()) -> ObjectModel:
    """Thin L-bent bracket (no symmetry: the leg's end and the plate's are different), grey vertex colours.
    Frame: plate along x, width along y, leg up z (before centring)."""
    s = size
    L, H, T = s.length_mm, s.height_mm, s.thickness_mm
    prof = np.array([[0, 0], [L, 0], [L, T], [T, T], [T, H], [0, H]], float)  # (x, z), counter-clockwise
    tris = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    ab_c, f = _prism(prof, tris, s.width_mm)  # (x, z, y)
    v = ab_c[:, [0, 2, 1]]  # (x, y, z); swapping two axes mirrors: flip the winding back
    f = f[:, ::-1]
    cols = np.tile(np.array([[150, 152, 158]], np.uint8), (len(v), 1))
    return _model(obj_id, v, f, cols, {})


def bottle(obj_id: int = 102, size: BottleSize = BottleSize()) -> ObjectModel:
    """Tall lathe bottle (axis z) with a small flat label bump on its side (near-symmetric: any rotation about the
    axis fits the body, only the bump tells them apart; no symmetry written). Without a bump
    (``bump_depth_mm`` 0) it is rotationally symmetric and models_info says so (``symmetries_continuous``).
    Blue body, white bump."""
    s = size
    zb, zs, zt = s.body_height_mm, s.body_height_mm + s.shoulder_height_mm, \
        s.body_height_mm + s.shoulder_height_mm + s.neck_height_mm
    prof = np.array([[0, 0], [s.body_radius_mm, 0], [s.body_radius_mm, zb], [s.neck_radius_mm, zs],
                     [s.neck_radius_mm, zt], [0, zt]], float)
    v, f = _lathe(prof, s.sections)
    cols = np.tile(np.array([[40, 80, 190]], np.uint8), (len(v), 1))
    sym: dict = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    if s.bump_depth_mm > 0:
        # flat slab on the +x side: its inner face (-x) sits inside the body and is left out
        r_in = s.body_radius_mm * np.cos(np.pi / s.sections) - 1.0  # inside the faceted body everywhere
        lo = [r_in, -s.bump_width_mm / 2, s.bump_z_mm - s.bump_height_mm / 2]
        hi = [s.body_radius_mm + s.bump_depth_mm, s.bump_width_mm / 2, s.bump_z_mm + s.bump_height_mm / 2]
        vb, fb = _box_faces(lo, hi, drop_normal=np.array([-1.0, 0, 0]))
        v, f = _merge((v, f), (vb, fb))
        cols = np.concatenate([cols, np.tile(np.array([[235, 235, 230]], np.uint8), (len(vb), 1))])
        sym = {}
    return _model(obj_id, v, f, cols, sym)


def hex_nut(obj_id: int = 103, size: NutSize = NutSize()) -> ObjectModel:
    """Small hexagon nut (axis z) with a round hole; symmetries: the 12 rotations of the hexagonal prism
    (6-fold about z, and 180-degree flips about in-plane axes), brass vertex colours."""
    s = size
    n = 6 * s.per_side
    corners = s.circumradius_mm * np.c_[np.cos(np.arange(7) * np.pi / 3), np.sin(np.arange(7) * np.pi / 3)]
    t = np.arange(s.per_side) / s.per_side
    outer = np.concatenate([corners[i] + t[:, None] * (corners[i + 1] - corners[i]) for i in range(6)])
    a = np.arctan2(outer[:, 1], outer[:, 0])
    inner = s.hole_radius_mm * np.c_[np.cos(a), np.sin(a)]
    h = s.height_mm
    v = np.concatenate([np.c_[outer, np.zeros(n)], np.c_[outer, np.full(n, h)],
                        np.c_[inner, np.zeros(n)], np.c_[inner, np.full(n, h)]])
    O0, O1, I0, I1 = 0, n, 2 * n, 3 * n
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[O0 + i, O0 + j, O1 + j], [O0 + i, O1 + j, O1 + i]]  # outer wall, outward
        f += [[I0 + i, I1 + j, I0 + j], [I0 + i, I1 + i, I1 + j]]  # hole wall, facing the axis
        f += [[O1 + i, O1 + j, I1 + j], [O1 + i, I1 + j, I1 + i]]  # top ring, +z
        f += [[O0 + i, I0 + j, O0 + j], [O0 + i, I0 + i, I0 + j]]  # bottom ring, -z
    cols = np.tile(np.array([[185, 150, 70]], np.uint8), (len(v), 1))
    syms = []
    for k in range(6):
        c, sn = np.cos(k * np.pi / 3), np.sin(k * np.pi / 3)
        Rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
        for flip in (False, True):
            if k == 0 and not flip:
                continue
            R = Rz @ np.diag([1.0, -1.0, -1.0]) if flip else Rz
            T = np.eye(4)
            T[:3, :3] = R  # the centred nut: rotations about its centre, no offset
            syms.append([float(round(x, 9)) + 0.0 for x in T.reshape(-1)])
    return _model(obj_id, v, np.asarray(f, np.int64), cols, {"symmetries_discrete": syms})


def housing(obj_id: int = 104, size: HousingSize = HousingSize()) -> ObjectModel:
    """Box with an off-centre cylindrical boss on top (no symmetry) and NO vertex colours (a bare CAD export)."""
    s = size
    hx, hy, hz = (0.5 * np.asarray(s.size_mm)).tolist()
    vb, fb = _box_faces([-hx, -hy, -hz], [hx, hy, hz])
    ang = 2 * np.pi * np.arange(s.sections) / s.sections
    ring = np.c_[s.boss_xy_mm[0] + s.boss_radius_mm * np.cos(ang), s.boss_xy_mm[1] + s.boss_radius_mm * np.sin(ang)]
    m = s.sections
    # open-bottomed cylinder standing on the box top (its bottom would be inside the box's top face)
    vc = np.concatenate([np.c_[ring, np.full(m, hz)], np.c_[ring, np.full(m, hz + s.boss_height_mm)],
                         [[s.boss_xy_mm[0], s.boss_xy_mm[1], hz + s.boss_height_mm]]])
    fc = []
    for i in range(m):
        j = (i + 1) % m
        fc += [[i, j, m + j], [i, m + j, m + i], [m + i, m + j, 2 * m]]
    v, f = _merge((vb, fb), (vc, np.asarray(fc, np.int64)))
    return _model(obj_id, v, f, None, {})


#: The shapes by obj_id (the defaults of each function).
SHAPES: dict[int, Callable[[], ObjectModel]] = {101: bracket, 102: bottle, 103: hex_nut, 104: housing}
#: Variants (other sizes; the bottle without its bump, rotationally symmetric) to grow a catalog, e.g. to 16 parts.
EXTRA_SHAPES: dict[int, Callable[[], ObjectModel]] = {
    105: lambda: bottle(105, BottleSize(bump_depth_mm=0.0)),
    106: lambda: bracket(106, BracketSize(length_mm=150.0, width_mm=30.0, height_mm=35.0, thickness_mm=10.0)),
    107: lambda: hex_nut(107, NutSize(circumradius_mm=15.0, hole_radius_mm=7.0, height_mm=12.0)),
    108: lambda: housing(108, HousingSize(size_mm=(120.0, 70.0, 30.0), boss_xy_mm=(-35.0, 10.0))),
}


def _diam_bracket(s: BracketSize = BracketSize()) -> float:
    return float(np.sqrt(s.length_mm ** 2 + s.width_mm ** 2 + s.height_mm ** 2))  # plate end to leg top


def _diam_bottle(s: BottleSize = BottleSize()) -> float:
    h = s.body_height_mm + s.shoulder_height_mm + s.neck_height_mm
    return float(np.hypot(s.body_radius_mm + s.neck_radius_mm, h))  # bottom rim to the opposite neck rim


def _diam_nut(s: NutSize = NutSize()) -> float:
    return float(np.hypot(2 * s.circumradius_mm, s.height_mm))  # opposite corners, bottom to top


def _diam_housing(s: HousingSize = HousingSize()) -> float:
    return float(np.linalg.norm(s.size_mm))  # the box diagonal (the boss stays inside that sphere)


#: Closed-form diameters (mm) of the default shapes.
CLOSED_FORM_DIAMETER_MM: dict[int, float] = {101: _diam_bracket(), 102: _diam_bottle(), 103: _diam_nut(),
                                             104: _diam_housing()}


def write_model(model: ObjectModel, out_dir) -> Path:
    """``model`` as ``out_dir/obj_<id, 6 digits>.ply`` (BOP naming; mm, vertex colours when it has them), written
    atomically; returns the path."""
    import trimesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(np.asarray(model.vertices, np.float64), np.asarray(model.faces), process=False)
    if model.colors is not None:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.c_[model.colors, np.full(len(model.colors),
                                                                                                    255, np.uint8)])
    p = out / f"obj_{model.obj_id:06d}.ply"
    with atomic_path(p) as tmp:
        tmp.write_bytes(mesh.export(file_type="ply", encoding="binary"))
    return p


def write_models(out_dir, models=None, link_from=None) -> Path:
    """A BOP ``models/`` folder at ``out_dir``: ``models`` (default: every shape in :data:`SHAPES`) written as PLY,
    plus, with ``link_from`` (another BOP models folder, e.g. LM-O's), symlinks to its meshes; ``models_info.json``
    holds both. An obj_id in both is an error. Returns ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    models = [f() for f in SHAPES.values()] if models is None else list(models)
    info: dict[str, dict] = {}
    if link_from is not None:
        src = Path(link_from)
        raw = json.loads((src / "models_info.json").read_text())
        for p in sorted(src.glob("obj_*.ply")):
            dst = out / p.name
            if not dst.exists():
                dst.symlink_to(p.resolve())
        info.update(raw)
    for m in models:
        if str(m.obj_id) in info:
            raise ValueError(f"obj_id {m.obj_id} is in {link_from} too")
        write_model(m, out)
        info[str(m.obj_id)] = m.info
    write_json_atomic(out / "models_info.json", dict(sorted(info.items(), key=lambda kv: int(kv[0]))))
    return out
