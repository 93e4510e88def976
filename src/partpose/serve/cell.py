"""The robot cell as the service sees it: ``base_from_cam`` for a request and the grasp plan for its detections
(``partpose.robot.cell.Cell`` + ``partpose.robot.grasping.plan_grasps``)."""

from __future__ import annotations

from pathlib import Path

from partpose.geometry.pose import Pose
from partpose.serve.estimator import Detection


class CellAdapter:
    def __init__(self, cell, max_grasps: int = 10):
        self.cell = cell
        self.max_grasps = int(max_grasps)

    @classmethod
    def from_json(cls, path: Path | str, max_grasps: int = 10) -> CellAdapter:
        from partpose.robot.cell import Cell

        return cls(Cell.from_json(path), max_grasps=max_grasps)

    @property
    def setup(self) -> str:
        return self.cell.setup

    @property
    def obstacles(self) -> list:
        return list(self.cell.obstacles)

    def base_from_cam(self, base_from_gripper: Pose | None = None) -> Pose:
        return self.cell.base_from_cam(base_from_gripper)

    def plan(self, detections: list[Detection], base_from_gripper: Pose | None = None) -> list[dict]:
        """Accepted grasps, best first (at most ``max_grasps``); ``instance`` indexes ``detections``. Only
        confident poses of parts the cell describes get grasps (see ``plan_with_reasons``)."""
        return self.plan_with_reasons(detections, base_from_gripper)[0]

    def plan_with_reasons(self, detections: list[Detection], base_from_gripper: Pose | None = None,
                          min_score: float | None = None) -> tuple[list[dict], dict[int, str]]:
        """(accepted grasps best first, at most ``max_grasps``; pose index -> why it got none). ``instance``
        indexes ``detections``. Only confident poses (``Detection.confident``) of parts the cell describes are
        planned for, and only they are obstacles of each other: a pose that is not confident may be metres off.
        ``min_score``: the threshold, named in the reasons."""
        from partpose.robot.grasping import ObjectDetection, plan_grasps

        why: dict[int, str] = {}
        keep = []
        for i, d in enumerate(detections):
            if not d.confident:
                thr = "" if min_score is None else f" < min_score {min_score:g}"
                why[i] = f"not confident (score {d.score:.3f}{thr}): no pose goes to the robot below the threshold"
            elif d.obj_id not in self.cell.parts:
                why[i] = f"obj {d.obj_id} is not described in the cell"
            else:
                keep.append(i)
        if not keep:
            return [], why
        dets = [ObjectDetection(detections[i].obj_id, detections[i].score, detections[i].cam_from_obj) for i in keep]
        accepted, rejected = plan_grasps(self.cell, dets, base_from_gripper)
        out = []
        for c in accepted[: self.max_grasps]:
            d = c.to_dict()
            d["instance"] = keep[c.instance]
            d.pop("rejected", None)
            out.append(d)
        answered = {g["instance"] for g in out}
        for k, i in enumerate(keep):
            if i in answered:
                continue
            if any(c.instance == k for c in accepted):
                why[i] = f"its grasps rank below the best {self.max_grasps}"
            else:
                mine = [c.rejected for c in rejected if c.instance == k]
                why[i] = (f"every grasp rejected ({len(mine)}; first: {mine[0]})" if mine
                          else "the cell has no taught grasp for it")
        return out, why
