"""Grasps drawn on the camera image: per accepted grasp the gripper's outline at the grasp (the convex hull of
each collision shape's projected corners) and its approach axis (an arrow from the pre-grasp to the grasp TCP).
The best grasp of each part is drawn bold in yellow, the others thin in cyan; the first grasp gets its rank label.
"""

from __future__ import annotations

import numpy as np

from partpose.geometry.camera import Camera, project_points
from partpose.geometry.pose import Pose

BEST = (255, 220, 0)
OTHER = (0, 200, 255)


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def draw_grasps(image: np.ndarray, grasps: list, cell, cam_from_base: Pose, camera: Camera,
                max_per_part: int = 6) -> np.ndarray:
    """``image`` (H, W, 3) uint8 RGB with ``grasps`` (``GraspCandidate`` best first, base frame) drawn; at most
    ``max_per_part`` per part instance (the best ones). Returns a new image."""
    import cv2

    out = np.ascontiguousarray(image.copy())
    per: dict[int, int] = {}
    order = []
    for k, c in enumerate(grasps):
        n = per.get(c.instance, 0)
        if n < max_per_part:
            order.append((k, c, n == 0))
            per[c.instance] = n + 1
    for k, c, best in reversed(order):  # best drawn last, on top
        col, th = (BEST, 2) if best else (OTHER, 1)
        cam_from_tcp = cam_from_base @ c.base_from_gripper
        if cam_from_tcp.t[2] <= 1:
            continue
        tg = cell.parts[c.obj_id].grasps[c.grasp_index]
        for shape in cell.grippers[c.gripper].shapes(tg.opening_mm):
            if np.any(cam_from_tcp.apply(shape.vertices)[:, 2] <= 1):
                continue
            uv = project_points(shape.vertices, cam_from_tcp, camera)
            if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e5:
                continue
            hull = cv2.convexHull(np.round(uv).astype(np.int32))
            cv2.polylines(out, [hull], True, col, th, cv2.LINE_AA)
        ends = project_points(np.array([[0.0, 0.0, 0.0]]), cam_from_base @ c.pre_grasp, camera)[0]
        tip = project_points(np.array([[0.0, 0.0, 0.0]]), cam_from_tcp, camera)[0]
        if np.all(np.isfinite(ends)) and np.abs(ends).max() < 1e5:
            cv2.arrowedLine(out, _pt(ends), _pt(tip), col, th + 1, cv2.LINE_AA, tipLength=0.15)
        if best:
            cv2.putText(out, f"#{k} {c.gripper}", (_pt(tip)[0] + 6, _pt(tip)[1] + 14), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4, col, 1, cv2.LINE_AA)
    return out
