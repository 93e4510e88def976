"""Taught grasps from a CAD model, for cells whose grasps nobody has taught by hand (``examples/lmo_mini``).

- ``suction_grasps``: for each of the six bounding-box face directions, rays cast into the mesh on a grid over
  that face find surface points; a point is kept when the surface there is flat over the cup (the rays inside the
  cup radius hit within ``flat_mm`` of a plane) and faces outwards within ``max_tilt_deg`` of the face direction.
  The flattest point per face is taught: TCP at the surface point, TCP z = the approach = into the part.
- ``two_finger_grasps``: across each bounding-box axis whose width + 2 x ``margin_mm`` fits the gripper's
  ``max_opening_mm``, approached along the four other box directions, fingertips ``grip_depth_mm`` inside the
  part's near box face (or at the centre for thin parts): TCP x = the closing axis, z = the approach.

Frames: ``obj_from_grasp`` (mm), TCP frame as in ``partpose.robot.cell.Gripper``. Output entries are the cell
file's ``parts.<id>.grasps`` items.
"""

from __future__ import annotations

import numpy as np


def _frame(z: np.ndarray, x_hint: np.ndarray, origin: np.ndarray) -> list[float]:
    z = z / np.linalg.norm(z)
    x = x_hint - (x_hint @ z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.eye(3)[int(np.argmin(np.abs(z)))]
        x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = origin
    return [round(float(v), 6) for v in T.reshape(-1)]


def _first_hits(scene, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distance along unit ``direction`` to the first mesh hit per ray origin (inf when the ray misses); ``scene``
    an Open3D ``RaycastingScene``."""
    import open3d as o3d

    rays = np.hstack([origins, np.repeat(direction[None], len(origins), axis=0)]).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


def suction_grasps(vertices, faces, cup_radius_mm: float = 10.0, grid: int = 7, flat_mm: float = 2.0,
                   max_tilt_deg: float = 25.0, gripper: str = "suction") -> list[dict]:
    """Suction grasps of the mesh (``vertices`` (N, 3) mm, ``faces`` (F, 3)); see the module doc."""
    import open3d as o3d

    v = np.asarray(vertices, np.float64)
    mesh = o3d.t.geometry.RaycastingScene()
    mesh.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    lo, hi = v.min(axis=0), v.max(axis=0)
    size, centre = hi - lo, (lo + hi) / 2
    ring = cup_radius_mm * np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    out = []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        for sign in (1.0, -1.0):
            outward = np.zeros(3)
            outward[axis] = sign
            start = centre + outward * (size[axis] / 2 + 10.0)
            fr = np.linspace(-0.35, 0.35, grid)
            cand = [(a * size[u], b * size[v]) for a in fr for b in fr]
            best = None
            for du, dv in cand:
                pts = [(du, dv)] + [(du + r[0], dv + r[1]) for r in ring]
                o = np.repeat(start[None], len(pts), axis=0)
                o[:, u] += [p[0] for p in pts]
                o[:, v] += [p[1] for p in pts]
                dist = _first_hits(mesh, o, -outward)
                if not np.all(np.isfinite(dist)):
                    continue
                hits = o - dist[:, None] * outward
                c = hits.mean(axis=0)
                n = np.linalg.svd(hits - c, full_matrices=False)[2][2]
                n = n if n @ outward > 0 else -n
                flat = float(np.abs((hits - c) @ n).max())
                tilt = float(np.degrees(np.arccos(np.clip(n @ outward, -1, 1))))
                if flat > flat_mm or tilt > max_tilt_deg:
                    continue
                score = flat + 0.05 * tilt + 0.02 * float(np.hypot(du, dv))  # flat, straight, central
                if best is None or score < best[0]:
                    best = (score, hits[0], n)
            if best is not None:
                _, p, n = best
                out.append({"gripper": gripper, "obj_from_grasp": _frame(-n, np.eye(3)[u], p), "approach": [0, 0, 1],
                            "taught": f"suction on the {'+' if sign > 0 else '-'}{'xyz'[axis]} face"})
    return out


def two_finger_grasps(bbox_min, bbox_size, max_opening_mm: float, finger_length_mm: float, margin_mm: float = 8.0,
                      grip_depth_mm: float = 25.0, gripper: str = "two_finger") -> list[dict]:
    """Two-finger grasps across the part's bounding box (``bbox_min``/``bbox_size`` mm); see the module doc."""
    lo, size = np.asarray(bbox_min, float), np.asarray(bbox_size, float)
    centre = lo + size / 2
    out = []
    for close in range(3):
        opening = float(size[close] + 2 * margin_mm)
        if opening > max_opening_mm:
            continue
        for axis in range(3):
            if axis == close:
                continue
            for sign in (1.0, -1.0):
                approach = np.zeros(3)
                approach[axis] = -sign  # moving in from the +axis side when sign > 0
                depth = min(grip_depth_mm, finger_length_mm - 5.0, size[axis] / 2)
                tcp = centre - approach * (size[axis] / 2 - depth)
                out.append({"gripper": gripper, "obj_from_grasp": _frame(approach, np.eye(3)[close], tcp),
                            "approach": [0, 0, 1], "opening_mm": round(opening, 1),
                            "taught": f"two-finger across {'xyz'[close]} from {'+' if sign > 0 else '-'}{'xyz'[axis]}"})
    return out
