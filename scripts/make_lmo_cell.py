"""Write ``examples/lmo_mini/cell.json``: the robot cell around the bundled real LM-O frame.

- camera: the frame's ``camera.json`` (eye-to-hand, fixed camera);
- table: the plane fitted to the frame's depth image (``partpose.robot.table.fit_table``), saved with its fit
  statistics under ``table_fit``; the robot base sits on the table 450 mm in front of the parts (table -x);
- grasps: taught from each part's CAD model (``partpose.robot.teach``: suction on flat faces, two-finger across
  the box), symmetries from ``models/models_info.json`` (the planner expands every taught grasp over them).

Usage: ``python scripts/make_lmo_cell.py [--depth PNG] [--out JSON]``; rerunning gives the same file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "examples" / "lmo_mini"
GRIPPERS = {
    "suction": {"type": "suction", "cup_radius_mm": 10, "cup_length_mm": 20, "shaft_radius_mm": 8,
                "shaft_length_mm": 100},
    "two_finger": {"type": "two_finger", "finger_length_mm": 60, "finger_width_mm": 20, "finger_thickness_mm": 10,
                   "max_opening_mm": 140, "palm_size_mm": [180, 40, 40]},  # a 2F-140-like gripper
}
#: the robot base on the table plane, 450 mm from the parts' centre towards the table's -x
BASE_FROM_TABLE = np.array([[1.0, 0, 0, 450.0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


def build(depth_png: Path) -> dict:
    from partpose.data.catalog import Catalog
    from partpose.data.io import read_depth, read_json
    from partpose.geometry.camera import Camera
    from partpose.geometry.pose import Pose
    from partpose.robot.table import fit_table
    from partpose.robot.teach import suction_grasps, two_finger_grasps

    camera = Camera.from_json(MINI / "camera.json")
    scale = float(read_json(MINI / "camera.json").get("depth_scale", 1.0))
    fit = fit_table(read_depth(depth_png, scale), camera)
    base_from_table = Pose.from_matrix(BASE_FROM_TABLE)
    base_from_cam = base_from_table @ fit.cam_from_table.inverse()
    cat = Catalog.from_dir(MINI / "models")
    tf = GRIPPERS["two_finger"]
    parts = {}
    for oid in cat.obj_ids:
        m, info = cat[oid], cat.info(oid)
        lo = [info["min_x"], info["min_y"], info["min_z"]]
        size = [info["size_x"], info["size_y"], info["size_z"]]
        grasps = suction_grasps(m.vertices, m.faces, GRIPPERS["suction"]["cup_radius_mm"])
        grasps += two_finger_grasps(lo, size, tf["max_opening_mm"], tf["finger_length_mm"])
        parts[str(oid)] = {"grasps": grasps}
    rel = depth_png.resolve().relative_to(MINI.resolve()) if depth_png.resolve().is_relative_to(MINI.resolve()) \
        else depth_png
    return {
        "about": "robot cell around the bundled LM-O frame; written by scripts/make_lmo_cell.py (docs/robot.md)",
        "camera": "camera.json",
        "handeye": {"setup": "eye-to-hand", "base_from_cam": [round(float(v), 6) for v in base_from_cam.to_list16()]},
        "robot": {"world_from_base": np.eye(4).reshape(-1).tolist()},
        "table": {"base_from_table": BASE_FROM_TABLE.reshape(-1).tolist(), "size_mm": [1200, 1200]},
        "table_fit": {"depth": str(rel), **fit.to_dict()},
        "grippers": GRIPPERS,
        "models_info": "models/models_info.json",
        "planning": {"approach_distance_mm": 100, "min_clearance_mm": 2, "max_approach_angle_deg": 75,
                     "preferred_approach": [0, 0, -1], "clearance_cap_mm": 20, "w_score": 1.0, "w_clearance": 0.5,
                     "w_angle": 0.5, "continuous_symmetry_steps": 12},
        "parts": parts,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depth", type=Path, default=MINI / "test" / "000002" / "depth" / "000003.png")
    ap.add_argument("--out", type=Path, default=MINI / "cell.json")
    a = ap.parse_args(argv)
    from partpose.data.io import write_json_atomic

    cell = build(a.depth)
    write_json_atomic(a.out, cell)
    fit = cell["table_fit"]
    n = {k: len(v["grasps"]) for k, v in cell["parts"].items()}
    print(f"table: {fit['inlier_fraction']:.1%} of {fit['n_points']} depth points within {fit['inlier_mm']} mm, "
          f"rms {fit['rms_mm']} mm; grasps per part {n} -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
