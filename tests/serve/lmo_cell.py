"""A robot cell file around the LM-O test scene, for tests: the table plane is fitted to the scene's depth image
(so the base frame's z = 0 is the real table), the camera is the LM-O camera (eye-to-hand), a bin sits around
the parts, a suction gripper has one taught grasp per bounding-box face of each part."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from partpose.geometry.camera import Camera, backproject_depth


def _face_grasps(info: dict) -> list[dict]:
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]])
    hi = lo + np.array([info["size_x"], info["size_y"], info["size_z"]])
    c = (lo + hi) / 2
    out = []
    for axis in range(3):
        for sign in (1, -1):
            z = np.zeros(3)
            z[axis] = -sign  # TCP z points into the part
            x = np.zeros(3)
            x[(axis + 1) % 3] = 1.0
            y = np.cross(z, x)
            p = c.copy()
            p[axis] = hi[axis] if sign > 0 else lo[axis]
            T = np.eye(4)
            T[:3, :3] = np.column_stack([x, y, z])
            T[:3, 3] = p
            out.append({"gripper": "suction", "obj_from_grasp": T.reshape(-1).tolist(), "approach": [0, 0, 1]})
    return out


def base_from_cam_from_depth(depth_mm: np.ndarray, camera: Camera) -> np.ndarray:
    pts, _ = backproject_depth(depth_mm[::4, ::4], np.diag([0.25, 0.25, 1.0]) @ camera.K
                               + np.array([[0, 0, -0.375], [0, 0, -0.375], [0, 0, 0]]))
    rng = np.random.default_rng(0)
    best, best_n = None, -1
    for _ in range(300):  # RANSAC: the dominant plane of the scene is the table
        p3 = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(p3[1] - p3[0], p3[2] - p3[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        k = int(np.count_nonzero(np.abs((pts - p3[0]) @ n) < 6.0))
        if k > best_n:
            best, best_n = (p3[0], n), k
    inl = pts[np.abs((pts - best[0]) @ best[1]) < 6.0]
    c = inl.mean(0)
    n = np.linalg.svd(inl - c)[2][2]
    if n[2] > 0:  # normal towards the camera
        n = -n
    x = np.array([1.0, 0, 0]) - n[0] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    table_from_cam_R = np.stack([x, y, n])  # rows: table axes in cam coords
    centre = c  # table origin: the plane point under the scene centre
    T = np.eye(4)
    T[:3, :3] = table_from_cam_R
    T[:3, 3] = -table_from_cam_R @ centre
    # bin centred under the parts (points 15-150 mm above the table)
    h = pts @ T[:3, :3].T + T[:3, 3]
    above = h[(h[:, 2] > 15) & (h[:, 2] < 150)]
    mid = np.median(above[:, :2], axis=0) if len(above) else np.zeros(2)
    T[:3, 3] -= np.array([mid[0], mid[1], 0.0])
    return T


def write_lmo_cell(out: Path, models_dir: Path, camera_json: Path, depth_png: Path) -> Path:
    from partpose.data.io import read_depth

    cam = Camera.from_json(camera_json)
    T = base_from_cam_from_depth(read_depth(depth_png), cam)
    info = json.loads((models_dir / "models_info.json").read_text())
    cell = {
        "camera": json.loads(Path(camera_json).read_text()),
        "handeye": {"setup": "eye-to-hand", "base_from_cam": T.reshape(-1).tolist()},
        "bin": {"base_from_bin": np.eye(4).reshape(-1).tolist(), "inner_size_mm": [620, 620, 40], "wall_mm": 8},
        "table": {"base_from_table": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, -8, 0, 0, 0, 1], "size_mm": [1200, 1200]},
        "grippers": {"suction": {"type": "suction", "cup_radius_mm": 10, "cup_length_mm": 20, "shaft_radius_mm": 8,
                                 "shaft_length_mm": 100}},
        "planning": {"max_approach_angle_deg": 80, "min_clearance_mm": -1000},
        "parts": {k: {"bbox_min_mm": [v["min_x"], v["min_y"], v["min_z"]],
                      "bbox_size_mm": [v["size_x"], v["size_y"], v["size_z"]], "grasps": _face_grasps(v)}
                  for k, v in info.items()},
    }
    out.write_text(json.dumps(cell, indent=1))
    return out
