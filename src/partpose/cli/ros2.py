"""``partpose ros2``: the pose node on a ROS 2 graph (rclpy; ``scripts/setup.sh --ros`` installs the wheels).

Subscribes to the RealSense driver's default topics (colour, aligned depth, camera_info; remap with the flags or
``--ros-args -r FROM:=TO``), publishes ``/partpose/poses``, ``/partpose/markers``, ``/partpose/detections`` (JSON:
obj ids and confidences) and, with ``--cell``, ``/partpose/grasps``; service ``~/estimate_once``
(std_srvs/Trigger). Every flag is also a ROS parameter (``--ros-args -p min_score:=0.6``). See README "ROS 2".
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = "Run the pose node on a ROS 2 graph: camera topics in, poses / RViz markers / grasps out (rclpy)."


@dataclass(frozen=True)
class Config:
    method: str = arg("auto", help="estimator: auto (rgbd-registration+refine with depth, else rgb-dense+refine), a "
                      "preset name, or package.module:Factory")
    models: Path = arg(Path("examples/lmo_mini/models"), help="the parts' CAD models (BOP models folder)")
    min_score: float | None = arg(None, help="confidence threshold (default: the estimator's verifier threshold)")
    cell: Path | None = arg(None, help="robot cell JSON: grasps for the confident poses on /partpose/grasps")
    color_topic: str = arg("/camera/color/image_raw", help="sensor_msgs/Image rgb8/bgr8")
    depth_topic: str = arg("/camera/aligned_depth_to_color/image_raw", help="sensor_msgs/Image 16UC1 mm or 32FC1 m, "
                           "aligned to the colour image")
    info_topic: str = arg("/camera/color/camera_info", help="sensor_msgs/CameraInfo of the colour image")
    depth: bool = arg(True, help="use the depth topic (--no-depth: RGB presets only)")
    slop_s: float = arg(0.02, help="approximate-time pairing: largest colour/depth stamp difference (s)")
    qos: str = arg("sensor_data", help="input QoS", choices=["sensor_data", "reliable"])
    busy_policy: str = arg("latest", help="frames arriving during an estimate: latest (keep only the newest for "
                           "the next estimate) or drop (drop them all)", choices=["latest", "drop"])
    continuous: bool = arg(True, help="estimate every frame the worker can take (--no-continuous: only on "
                           "~/estimate_once)")
    base_frame: str = arg("base_link", help="frame_id of /partpose/grasps (the cell's robot base)")
    threads: int = arg(1, help="CPU threads of torch and OpenCV")
    node_name: str = arg("partpose", help="ROS node name")
    ros_args: tuple[str, ...] = arg((), help="everything after --ros-args goes to rclpy (-r remaps, -p parameters)")


def main(config: Config) -> int:
    from partpose.errors import InputError

    if importlib.util.find_spec("rclpy") is None:
        raise InputError("partpose ros2 needs the ROS 2 Python wheels (rclpy): run scripts/setup.sh --ros, or "
                         "pip install -e '.[ros]'")
    from partpose.ros.node import NodeParams, run

    params = NodeParams(method=config.method, models=str(config.models),
                        min_score=-1.0 if config.min_score is None else float(config.min_score),
                        cell="" if config.cell is None else str(config.cell), color_topic=config.color_topic,
                        depth_topic=config.depth_topic, info_topic=config.info_topic, use_depth=config.depth,
                        slop_s=config.slop_s, qos=config.qos, busy_policy=config.busy_policy,
                        continuous=config.continuous, base_frame=config.base_frame, threads=config.threads)
    return run(params, config.node_name, tuple(config.ros_args))
