"""Grasp planning: detections (cam_from_obj) -> base frame -> symmetric grasp expansion -> collision check of the
gripper swept along its approach -> ranking -> ``base_from_gripper`` for grasp and pre-grasp.

Chain (seed 000 Eq. 6-8): ``base_from_obj = base_from_cam @ cam_from_obj`` with ``base_from_cam`` the eye-to-hand
result or ``base_from_gripper(capture) @ gripper_from_cam``; then ``base_from_gripper = base_from_obj @
obj_from_grasp``. A symmetry ``S = obj_from_obj'`` makes ``base_from_obj @ S`` an equally valid pose, so each
taught grasp ``G`` yields the grasps ``S @ G``. The target itself is not an obstacle (taught grasps touch it);
the other detected parts (oriented bounding boxes), the bin walls/floor and the table are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.geometry.pose import Pose
from partpose.geometry.symmetry import symmetry_transforms
from partpose.robot.cell import Cell
from partpose.robot.collision import separation


@dataclass(frozen=True)
class ObjectDetection:
    obj_id: int
    score: float
    cam_from_obj: Pose


@dataclass
class GraspCandidate:
    instance: int
    obj_id: int
    grasp_index: int
    symmetry_index: int
    gripper: str
    base_from_gripper: Pose
    pre_grasp: Pose
    score: float
    approach_angle_deg: float
    clearance_mm: float
    nearest: str
    rank_value: float = float("-inf")
    rejected: str = ""

    def to_dict(self) -> dict:
        return {"instance": self.instance, "obj_id": self.obj_id, "grasp_index": self.grasp_index,
                "symmetry_index": self.symmetry_index, "gripper": self.gripper,
                "base_from_gripper": self.base_from_gripper.to_list16(),
                "pre_grasp_base_from_gripper": self.pre_grasp.to_list16(), "score": self.score,
                "approach_angle_deg": round(self.approach_angle_deg, 4),
                "clearance_mm": None if np.isnan(self.clearance_mm) else round(self.clearance_mm, 3),
                "nearest_obstacle": self.nearest, "rank_value": round(self.rank_value, 6), "rejected": self.rejected}


def expand_grasps(obj_from_grasps: list[Pose], symmetry_info: dict, continuous_steps: int = 12,
                  tol_mm: float = 1e-3, tol_deg: float = 1e-3) -> list[tuple[int, int, Pose]]:
    """``(grasp_index, symmetry_index, S @ G)`` for every symmetry S (identity first), duplicates removed."""
    step = np.pi / max(int(continuous_steps), 1)  # bop_toolkit discretisation: n = ceil(pi / step) rotations
    syms = symmetry_transforms(symmetry_info, max_sym_disc_step=step) if symmetry_info else [Pose.identity()]
    out: list[tuple[int, int, Pose]] = []
    for gi, G in enumerate(obj_from_grasps):
        kept: list[Pose] = []
        for si, S in enumerate(syms):
            P = S @ G
            if any(np.linalg.norm(P.t - k.t) < tol_mm and np.degrees(
                    np.arccos(np.clip((np.trace(P.R @ k.R.T) - 1) / 2, -1, 1))) < tol_deg for k in kept):
                continue
            kept.append(P)
            out.append((gi, si, P))
    return out


def plan_grasps(cell: Cell, detections: list[ObjectDetection], base_from_gripper_capture: Pose | None = None,
                ) -> tuple[list[GraspCandidate], list[GraspCandidate]]:
    """Return (accepted grasps best first, rejected grasps with reasons)."""
    pl = cell.planning
    base_from_cam = cell.base_from_cam(base_from_gripper_capture)
    base_from_obj = [base_from_cam @ d.cam_from_obj for d in detections]
    for d in detections:
        if d.obj_id not in cell.parts:
            raise InputError(f"detected obj_id {d.obj_id} is not described in the cell (parts: {sorted(cell.parts)})")
    part_shapes = [cell.parts[d.obj_id].shape(P, name=f"part {i} (obj {d.obj_id})")
                   for i, (d, P) in enumerate(zip(detections, base_from_obj))]
    pref = np.asarray(pl.preferred_approach, float)
    pref = pref / np.linalg.norm(pref)
    accepted, rejected = [], []
    for i, (d, bfo) in enumerate(zip(detections, base_from_obj)):
        part = cell.parts[d.obj_id]
        obstacles = [s for j, s in enumerate(part_shapes) if j != i] + list(cell.obstacles)
        for gi, si, ofg in expand_grasps([g.obj_from_grasp for g in part.grasps], part.symmetry_info,
                                         pl.continuous_symmetry_steps):
            tg = part.grasps[gi]
            bfg = bfo @ ofg
            a_base = bfg.R @ tg.approach
            angle = float(np.degrees(np.arccos(np.clip(a_base @ pref, -1, 1))))
            pre = bfg @ Pose(np.eye(3), -pl.approach_distance_mm * tg.approach)
            sweep = pre.t - bfg.t
            clear, nearest = float("nan"), "not checked: approach too steep"
            if angle <= pl.max_approach_angle_deg:  # the collision test only for grasps the angle admits
                clear, nearest = float("inf"), ""
                for shape in cell.grippers[tg.gripper].shapes(tg.opening_mm):
                    sw = shape.transformed(bfg).swept(sweep)
                    for ob in obstacles:
                        s = separation(sw, ob)
                        if s < clear:
                            clear, nearest = s, f"{shape.name} vs {ob.name}"
            c = GraspCandidate(i, d.obj_id, gi, si, tg.gripper, bfg, pre, float(d.score), angle, clear, nearest)
            if angle > pl.max_approach_angle_deg:
                c.rejected = f"approach angle {angle:.1f} deg > {pl.max_approach_angle_deg} deg"
            elif clear < pl.min_clearance_mm:
                c.rejected = (f"collision: {nearest}" if clear <= 0 else
                              f"clearance {clear:.1f} mm < {pl.min_clearance_mm} mm ({nearest})")
            if c.rejected:
                rejected.append(c)
                continue
            cap = max(pl.clearance_cap_mm, 1e-9)
            c.rank_value = (pl.w_score * c.score + pl.w_clearance * min(clear, cap) / cap
                            + pl.w_angle * float(np.cos(np.radians(angle))))
            accepted.append(c)
    accepted.sort(key=lambda c: -c.rank_value)
    return accepted, rejected


def read_detections(path, scene_id: int | None = None, im_id: int | None = None):
    """Detections from a JSON file (``[{"obj_id", "score", "cam_from_obj": 16}]`` or ``{"base_from_gripper": 16,
    "poses": [...]}``) or a BOP results CSV filtered by ``scene_id``/``im_id``. Returns (detections, capture pose)."""
    from pathlib import Path

    from partpose.data.io import read_json
    from partpose.errors import FormatError

    path = Path(path)
    capture = None
    if path.suffix.lower() == ".csv":
        from partpose.data.results import read_results_csv

        rows = read_results_csv(path)
        rows = [r for r in rows if (scene_id is None or r.scene_id == scene_id) and (im_id is None or r.im_id == im_id)]
        if len({(r.scene_id, r.im_id) for r in rows}) > 1:
            raise InputError(f"{path}: holds several images; pass --scene-id and --im-id")
        dets = [ObjectDetection(r.obj_id, r.score, r.cam_from_obj) for r in rows]
    else:
        data = read_json(path)
        if isinstance(data, dict):
            if "base_from_gripper" in data:
                try:
                    capture = Pose.from_matrix(np.asarray(data["base_from_gripper"], float)).orthonormalized()
                except (InputError, TypeError, ValueError) as e:
                    raise FormatError(path, f"bad base_from_gripper ({e})") from None
            data = data.get("poses")
        if not isinstance(data, list):
            raise FormatError(path, 'expected a list of {"obj_id", "score", "cam_from_obj": 16 numbers}')
        dets = []
        for k, e in enumerate(data):
            try:
                dets.append(ObjectDetection(int(e["obj_id"]), float(e.get("score", 1.0)),
                                            Pose.from_matrix(np.asarray(e["cam_from_obj"], float)).orthonormalized()))
            except (KeyError, TypeError, ValueError, InputError) as err:
                raise FormatError(path, f"entry {k}: expected obj_id, score, cam_from_obj (16 numbers) ({err})") from None
    if not dets:
        raise InputError(f"{path}: no detections" + (f" for scene {scene_id} image {im_id}" if scene_id is not None else ""))
    return dets, capture
