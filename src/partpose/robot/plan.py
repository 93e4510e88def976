"""Confident poses -> grasps: the one gate every caller (``partpose predict --cell``, ``partpose ros2``,
``predict --bag``) uses before ``plan_grasps``.

Only a pose whose score reaches ``min_score`` (the verifier's calibrated threshold) goes to the robot; only those
poses are planned for and are obstacles to each other (a pose that is not confident may be metres off). A
confident pose of a part the cell does not describe is refused with that reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from partpose.geometry.pose import Pose
from partpose.robot.cell import Cell
from partpose.robot.grasping import GraspCandidate, ObjectDetection, plan_grasps


@dataclass
class GraspPlan:
    """``accepted`` best first and ``rejected`` (with reasons) grasps, their ``instance`` = the index in the
    detections passed in; ``refused``: poses not planned for (``{index, obj_id, score, reason}``)."""

    accepted: list[GraspCandidate] = field(default_factory=list)
    rejected: list[GraspCandidate] = field(default_factory=list)
    refused: list[dict] = field(default_factory=list)
    min_score: float = 0.0

    def to_dict(self) -> dict:
        """The ``grasps.json`` schema of ``partpose grasp`` (docs/robot.md)."""
        return {"grasps": [c.to_dict() for c in self.accepted], "rejected": [c.to_dict() for c in self.rejected],
                "min_score": float(self.min_score), "refused_poses": list(self.refused)}

    def best_per_instance(self) -> dict[int, GraspCandidate]:
        out: dict[int, GraspCandidate] = {}
        for c in self.accepted:  # accepted is best first
            out.setdefault(c.instance, c)
        return out


def plan_confident(cell: Cell, detections: list[ObjectDetection], min_score: float,
                   base_from_gripper_capture: Pose | None = None) -> GraspPlan:
    """Grasps for the detections scoring >= ``min_score`` whose part the cell describes (see the module doc)."""
    keep, refused = [], []
    for i, d in enumerate(detections):
        if d.score < min_score:
            refused.append({"index": i, "obj_id": int(d.obj_id), "score": float(d.score),
                            "reason": f"not confident: score {d.score:.3f} < min_score {min_score:g}"})
        elif d.obj_id not in cell.parts:
            refused.append({"index": i, "obj_id": int(d.obj_id), "score": float(d.score),
                            "reason": f"obj {d.obj_id} is not described in the cell"})
        else:
            keep.append(i)
    plan = GraspPlan(refused=refused, min_score=float(min_score))
    if keep:
        plan.accepted, plan.rejected = plan_grasps(cell, [detections[i] for i in keep], base_from_gripper_capture)
        for c in plan.accepted + plan.rejected:
            c.instance = keep[c.instance]
    return plan


def detections_from_estimates(est) -> list[ObjectDetection]:
    """``PoseEstimates`` -> ObjectDetections (same order)."""
    return [ObjectDetection(int(o), float(s), p) for o, p, s, _ in est]


def grasps_for_prediction(cell_path, est, min_score: float, observation, overlay):
    """``partpose predict --cell``: plan grasps for the confident poses of ``est`` (``PoseEstimates``) and draw
    the accepted ones on ``overlay``; a grasp's ``instance`` indexes ``poses.json``'s poses (best first). Returns (the ``grasps.json`` document, the new overlay)."""
    from partpose.robot.draw import draw_grasps

    cell = Cell.from_json(cell_path)
    est = est.select(sorted(range(len(est)), key=lambda i: -est.scores[i]))  # poses.json order: best first
    plan = plan_confident(cell, detections_from_estimates(est), min_score)
    doc = plan.to_dict()
    doc["cell"] = str(cell_path)
    cam_from_base = cell.base_from_cam().inverse()
    return doc, draw_grasps(overlay, plan.accepted, cell, cam_from_base, observation.camera)
