"""``partpose grasp --cell CELL.json --poses POSES --out GRASPS.json``: collision-free ranked grasps in the base frame."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = "Plan grasps: detected part poses -> base frame, symmetric grasps, collision check, ranking."


@dataclass(frozen=True)
class Config:
    cell: Path = arg(help="cell description JSON (camera, hand-eye, bin, grippers, parts with taught grasps)")
    poses: Path = arg(help='detections: JSON [{"obj_id", "score", "cam_from_obj": 16}] (or {"base_from_gripper": 16, '
                      '"poses": [...]} for eye-in-hand) or a BOP results CSV')
    out: Path = arg(help="output GRASPS.json (written atomically)")
    scene_id: int | None = arg(None, help="with a BOP CSV: the scene to use")
    im_id: int | None = arg(None, help="with a BOP CSV: the image to use")
    capture_pose: str | None = arg(None, help="eye-in-hand: base_from_gripper at capture, 16 comma-separated numbers")
    top: int = arg(10, help="number of accepted grasps to print")


def main(config: Config) -> int:
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from partpose.data.io import write_json_atomic
    from partpose.errors import InputError
    from partpose.geometry.pose import Pose
    from partpose.robot.cell import Cell
    from partpose.robot.grasping import plan_grasps, read_detections

    cell = Cell.from_json(config.cell)
    dets, capture = read_detections(config.poses, config.scene_id, config.im_id)
    if config.capture_pose:
        try:
            capture = Pose.from_matrix(np.array([float(x) for x in config.capture_pose.split(",")])).orthonormalized()
        except ValueError as e:
            raise InputError(f"--capture-pose: expected 16 comma-separated numbers ({e})") from None
    accepted, rejected = plan_grasps(cell, dets, capture)
    write_json_atomic(config.out, {"grasps": [c.to_dict() for c in accepted],
                                   "rejected": [c.to_dict() for c in rejected]})
    t = Table(title=f"{len(accepted)} grasps ({len(rejected)} rejected) for {len(dets)} parts")
    for col in ("rank", "part", "obj", "grasp/sym", "gripper", "score", "clear mm", "angle deg", "position mm"):
        t.add_column(col)
    for k, c in enumerate(accepted[: config.top]):
        t.add_row(str(k), str(c.instance), str(c.obj_id), f"{c.grasp_index}/{c.symmetry_index}", c.gripper,
                  f"{c.score:.3f}", f"{c.clearance_mm:.1f}", f"{c.approach_angle_deg:.1f}",
                  " ".join(f"{v:.1f}" for v in c.base_from_gripper.t))
    Console().print(t)
    print(f"-> {config.out}")
    return 0 if accepted else 1
