"""``partpose grasp --cell CELL.json --poses POSES --out GRASPS.json``: collision-free ranked grasps in the base frame.

Only confident poses go to the robot: a pose scoring below ``--min-score`` is refused (listed in the output's
``refused_poses`` with the reason, and neither planned for nor used as an obstacle). The default threshold is the
poses file's own ``confidence_threshold`` when it carries one (``partpose predict`` writes its verifier's calibrated
threshold into ``poses.json``), else ``DEFAULT_MIN_SCORE`` (0.5): scores of methods without a verifier are not
calibrated confidences, so 0.5 is a guard, not a guarantee.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = ("Plan grasps: detected part poses (confident ones only) -> base frame, symmetric grasps, collision check, "
        "ranking.")
#: Threshold when neither --min-score nor the poses file gives one.
DEFAULT_MIN_SCORE = 0.5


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
    min_score: float | None = arg(None, help="refuse poses scoring below this (default: the poses file's "
                                  f"confidence_threshold, which partpose predict writes, else {DEFAULT_MIN_SCORE:g})")


def file_threshold(path: Path) -> float | None:
    """The ``confidence_threshold`` of a poses JSON object (``partpose predict``'s ``poses.json``), else None."""
    if path.suffix.lower() == ".csv":
        return None
    from partpose.data.io import read_json
    from partpose.errors import FormatError

    data = read_json(path)
    v = data.get("confidence_threshold") if isinstance(data, dict) else None
    if v is None:
        return None
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        raise FormatError(path, f"confidence_threshold must be a number, got {v!r}")
    return float(v)


def gate(dets, min_score: float) -> tuple[list[int], list[dict]]:
    """(indices of the poses scoring >= ``min_score``, the refused ones as ``{index, obj_id, score, reason}``)."""
    keep, refused = [], []
    for i, d in enumerate(dets):
        if d.score >= min_score:
            keep.append(i)
        else:
            refused.append({"index": i, "obj_id": int(d.obj_id), "score": float(d.score),
                            "reason": f"not confident: score {d.score:.3f} < min_score {min_score:g}"})
    return keep, refused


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
    if config.min_score is not None:
        min_score, origin = float(config.min_score), "--min-score"
    else:
        thr = file_threshold(config.poses)
        min_score, origin = (thr, "the poses file's confidence_threshold") if thr is not None else (
            DEFAULT_MIN_SCORE, "the default")
    keep, refused = gate(dets, min_score)
    for r in refused:
        print(f"refused pose {r['index']} (obj {r['obj_id']}): {r['reason']}")
    accepted, rejected = plan_grasps(cell, [dets[i] for i in keep], capture) if keep else ([], [])
    for c in accepted + rejected:  # instance: the index in the poses file
        c.instance = keep[c.instance]
    write_json_atomic(config.out, {"grasps": [c.to_dict() for c in accepted],
                                   "rejected": [c.to_dict() for c in rejected], "min_score": min_score,
                                   "refused_poses": refused})
    if not keep:
        print(f"no confident pose found: all {len(dets)} poses score below {min_score:g} ({origin}); nothing goes "
              f"to the robot -> {config.out}")
        return 1
    t = Table(title=f"{len(accepted)} grasps ({len(rejected)} rejected) for {len(keep)} confident parts "
                    f"(score >= {min_score:g}, {origin}; {len(refused)} refused)")
    for col in ("rank", "part", "obj", "grasp/sym", "gripper", "score", "clear mm", "angle deg", "position mm"):
        t.add_column(col)
    for k, c in enumerate(accepted[: config.top]):
        t.add_row(str(k), str(c.instance), str(c.obj_id), f"{c.grasp_index}/{c.symmetry_index}", c.gripper,
                  f"{c.score:.3f}", f"{c.clearance_mm:.1f}", f"{c.approach_angle_deg:.1f}",
                  " ".join(f"{v:.1f}" for v in c.base_from_gripper.t))
    Console().print(t)
    print(f"-> {config.out}")
    return 0 if accepted else 1
