"""The messages partpose publishes for one frame (the node and ``predict --bag`` write the same ones), in two
phases: ``pose_messages`` (poses, markers: published as soon as the estimate ends) and ``grasp_messages`` (grasp
planning takes 0.1-0.5 s on the bundled frame; then the side channel with everything).

- ``poses`` (geometry_msgs/PoseArray): the confident poses, best first, metres + quaternions, header = the image's
  stamp and frame (REP 103 / the camera's optical frame).
- ``markers`` (visualization_msgs/MarkerArray): a DELETEALL marker first, then per confident pose one
  MESH_RESOURCE marker (``ns`` = ``obj_<6-digit id>``, ``id`` = the instance number of that part in this frame,
  ``mesh_resource`` = the CAD model as a ``file://`` URI, scale 0.001: models are in mm) and one TEXT_VIEW_FACING
  marker (same ``ns``, ``id`` = 1000 + the instance number, text ``obj <id> <confidence>``).
- ``grasp_markers`` (MarkerArray, with a cell): DELETEALL, then the best grasp of each part as an ARROW (``ns`` =
  ``grasp``, pre-grasp -> grasp) in the image frame (no TF needed in RViz).
- ``detections`` (std_msgs/String, JSON): the machine-readable side channel: ``stamp`` {sec, nanosec},
  ``frame_id``, ``method``, ``min_score``, every pose (confident or not) with ``obj_id``, ``score``,
  ``confident``, ``pose_index`` (into ``poses``; null when not confident), ``marker`` {ns, id},
  ``position_m``, ``orientation_xyzw``, ``cam_from_obj_mm`` (16); with a cell ``base_frame`` and ``grasps``
  (the ``grasps.json`` entries, best first; ``pose_index`` = the grasp's index in ``grasps``); ``timing_ms``.
- ``grasps`` (geometry_msgs/PoseArray, with a cell): ``base_from_gripper`` of the accepted grasps, best first, in
  ``base_frame`` (eye-to-hand cells only: an eye-in-hand cell needs the robot pose at capture; ``grasps_error``
  says so in the side channel).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from partpose.geometry.pose import Pose
from partpose.ros import messages as m

PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
           (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]
TEXT_ID_OFFSET = 1000


@dataclass(frozen=True)
class Topics:
    poses: str = "/partpose/poses"
    markers: str = "/partpose/markers"
    detections: str = "/partpose/detections"
    grasps: str = "/partpose/grasps"
    grasp_markers: str = "/partpose/grasp_markers"
    status: str = "/partpose/status"  # the node's counters (std_msgs/String JSON); not a per-frame output, not in bags


TYPES = {"poses": m.POSE_ARRAY, "markers": m.MARKER_ARRAY, "detections": m.STRING, "grasps": m.POSE_ARRAY,
         "grasp_markers": m.MARKER_ARRAY}


def marker_ns(obj_id: int) -> str:
    return f"obj_{int(obj_id):06d}"


def _color(obj_id: int, alpha: float):
    r, g, b = PALETTE[int(obj_id) % len(PALETTE)]
    return m.make("std_msgs/msg/ColorRGBA", r=r / 255, g=g / 255, b=b / 255, a=float(alpha))


def _marker(hdr, ns: str, mid: int, mtype: int, **kw):
    return m.make("visualization_msgs/msg/Marker", header=hdr, ns=ns, id=int(mid), type=int(mtype), action=0, **kw)


def _vec(x, y, z):
    return m.make("geometry_msgs/msg/Vector3", x=float(x), y=float(y), z=float(z))


def mesh_uri(catalog, obj_id: int) -> str:
    path = getattr(catalog[obj_id], "path", None) if catalog is not None and obj_id in catalog else None
    return "" if path is None else path.resolve().as_uri()


def pose_messages(est, *, stamp_ns: int, frame_id: str, threshold: float, catalog=None, method: str = ""):
    """Phase 1 of a frame (published at once): ``({"poses", "markers"}, the side-channel document without grasps
    and timings, the estimates sorted best first)``. ``threshold``: a pose is confident at ``score >= threshold``."""
    hdr = m.header(stamp_ns, frame_id)
    est = est.select(sorted(range(len(est)), key=lambda i: -est.scores[i]))
    markers = [m.make("visualization_msgs/msg/Marker", header=hdr, action=3)]  # DELETEALL: RViz drops stale parts
    confident, entries, count = [], [], {}
    for oid, pose, score, _ in est:
        entry = {"obj_id": int(oid), "score": float(score), "confident": bool(score >= threshold), "pose_index": None,
                 "marker": None, "position_m": (pose.t / 1000.0).tolist(),
                 "orientation_xyzw": m.quaternion_xyzw(pose.R).tolist(), "cam_from_obj_mm": pose.to_list16()}
        if entry["confident"]:
            k = count.get(oid, 0)
            count[oid] = k + 1
            ns = marker_ns(oid)
            entry["pose_index"], entry["marker"] = len(confident), {"ns": ns, "id": k}
            confident.append(pose)
            markers.append(_marker(hdr, ns, k, 10, pose=m.pose_msg(pose), scale=_vec(0.001, 0.001, 0.001),
                                   color=_color(oid, 0.85), mesh_resource=mesh_uri(catalog, oid)))
            diam = float(catalog.info(oid).get("diameter", 100.0)) if catalog is not None and oid in catalog else 100.0
            above = m.pose_msg(Pose(np.eye(3), pose.t + np.array([0.0, -0.6 * diam, 0.0])))  # image "up" is -y
            markers.append(_marker(hdr, ns, TEXT_ID_OFFSET + k, 9, pose=above, scale=_vec(0, 0, 0.025),
                                   color=m.make("std_msgs/msg/ColorRGBA", r=1.0, g=1.0, b=1.0, a=1.0),
                                   text=f"obj {int(oid)} {score:.2f}"))
        entries.append(entry)
    doc = {"stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)},
           "frame_id": frame_id, "method": method, "min_score": float(threshold), "poses": entries}
    return {"poses": m.pose_array(hdr, confident), "markers": m.make(m.MARKER_ARRAY, markers=markers)}, doc, est


def grasp_messages(est, doc: dict, cell, *, stamp_ns: int, frame_id: str, threshold: float,
                   base_frame: str = "base_link") -> dict:
    """Phase 2 (with a cell): ``{"grasps", "grasp_markers"}``; adds ``base_frame``, ``grasps`` and
    ``refused_poses`` (or ``grasps_error`` for an eye-in-hand cell) to ``doc``. ``est`` sorted as by phase 1."""
    if cell.setup != "eye-to-hand":
        doc["grasps_error"] = "eye-in-hand cell: the robot pose at capture is not known to the node; no grasps"
        return {}
    from partpose.robot.plan import detections_from_estimates, plan_confident

    hdr = m.header(stamp_ns, frame_id)
    plan = plan_confident(cell, detections_from_estimates(est), threshold)
    doc["base_frame"] = base_frame
    doc["grasps"] = [dict(c.to_dict(), pose_index=j) for j, c in enumerate(plan.accepted)]
    doc["refused_poses"] = plan.refused
    markers = [m.make("visualization_msgs/msg/Marker", header=hdr, action=3)]
    cam_from_base = cell.base_from_cam().inverse()
    for j, c in enumerate(plan.best_per_instance().values()):
        a, b = (cam_from_base @ c.pre_grasp).t / 1000.0, (cam_from_base @ c.base_from_gripper).t / 1000.0
        pts = [m.make("geometry_msgs/msg/Point", x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in (a, b)]
        markers.append(_marker(hdr, "grasp", j, 0, points=pts, scale=_vec(0.006, 0.012, 0.02),
                               color=m.make("std_msgs/msg/ColorRGBA", r=1.0, g=0.86, b=0.0, a=1.0),
                               pose=m.pose_msg(Pose.identity())))
    return {"grasps": m.pose_array(m.header(stamp_ns, base_frame), [c.base_from_gripper for c in plan.accepted]),
            "grasp_markers": m.make(m.MARKER_ARRAY, markers=markers)}


def frame_messages(est, *, stamp_ns: int, frame_id: str, threshold: float, catalog=None, cell=None,
                   base_frame: str = "base_link", method: str = "", timing_ms: dict | None = None) -> dict:
    """Every message of one frame (both phases): ``{"poses", "markers", "detections"[, "grasps",
    "grasp_markers"]}`` (rosbags messages; see the module doc). ``cell``: a ``partpose.robot.cell.Cell``."""
    out, doc, est = pose_messages(est, stamp_ns=stamp_ns, frame_id=frame_id, threshold=threshold, catalog=catalog,
                                  method=method)
    if cell is not None:
        out.update(grasp_messages(est, doc, cell, stamp_ns=stamp_ns, frame_id=frame_id, threshold=threshold,
                                  base_frame=base_frame))
    doc["timing_ms"] = {k: round(float(v), 3) for k, v in (timing_ms or {}).items()}
    out["detections"] = m.string_msg(json.dumps(doc))
    return out
