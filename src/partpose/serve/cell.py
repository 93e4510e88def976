"""The robot cell as the service sees it: ``base_from_cam`` for a request and the grasp plan for its detections
(``partpose.robot.cell.Cell`` + ``partpose.robot.grasping.plan_grasps``)."""

from __future__ import annotations

from pathlib import Path

from partpose.errors import InputError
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
        """Accepted grasps, best first (at most ``max_grasps``); ``instance`` indexes the response's ``poses``.
        Parts the cell does not describe get no grasps."""
        from partpose.robot.grasping import ObjectDetection, plan_grasps

        keep = [i for i, d in enumerate(detections) if d.obj_id in self.cell.parts]
        if not keep:
            return []
        dets = [ObjectDetection(detections[i].obj_id, detections[i].score, detections[i].cam_from_obj) for i in keep]
        try:
            accepted, _ = plan_grasps(self.cell, dets, base_from_gripper)
        except InputError:
            raise
        out = []
        for c in accepted[: self.max_grasps]:
            d = c.to_dict()
            d["instance"] = keep[c.instance]
            d.pop("rejected", None)
            out.append(d)
        return out
