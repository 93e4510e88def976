"""Latency of ``partpose ros2``: is a frame's answer published within the estimate time + 100 ms?

Starts the node (reliable QoS, so that every frame arrives exactly once and the clock starts at the one publish)
and the plain-rclpy camera of ``tests/ros/rclpy_client.py`` as two processes (random ROS_DOMAIN_ID, localhost
discovery), publishes the bundled RGB-D frame ``--frames`` times (each after the previous answer) and prints per
frame: the node's estimate time, the end-to-end latency (camera publish -> /partpose/markers received by the
camera process), the overhead = latency - estimate (decoding, pairing, output messages, DDS transport both ways),
the node-side overhead (frame complete -> poses and markers published, minus the estimate) and the grasp planning
time (with the cell; published after the poses, on /partpose/grasps and in /partpose/detections).

    .venv/bin/python benchmarks/bench_ros2_latency.py                           # README preset + cell, 3 frames
    .venv/bin/python benchmarks/bench_ros2_latency.py --method tests/serve/blob_estimator.py:BlobEstimator
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "ros"))

from ros_helpers import MINI, ros_env, run_client, start_node, stop_node  # noqa: E402

TARGET_MS = 100.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="rgbd-registration+refine")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--no-cell", action="store_true", help="without the cell (no grasp planning)")
    ap.add_argument("--transport", default="shm", choices=["shm", "udp"], help="shm: examples/fastdds_shm.xml; "
                    "udp: the wheels' default (fragments of a 0.9 MB image get lost and are resent after ~3 s)")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_ros2_"))
    env = ros_env(tmp, shm=a.transport == "shm")
    args = ["--method", a.method, "--qos", "reliable"] + ([] if a.no_cell else ["--cell", str(MINI / "cell.json")])
    if "blob_estimator" in a.method:
        args += ["--min-score", "0"]
    node = start_node(env, tmp / "node.log", *args)
    try:
        rc, doc = run_client(env, tmp / "r.json", "--frames", str(a.frames), "--qos", "reliable", "--retry", "1e9",
                             "--timeout", "400", timeout=400 * a.frames + 60)
    finally:
        stop_node(node, signal.SIGTERM, timeout=60)
    if rc != 0:
        print((tmp / "node.log").read_text()[-3000:], doc.get("_stderr", ""), file=sys.stderr)
        return 2
    print(f"partpose ros2 --method {a.method}{'' if a.no_cell else ' --cell examples/lmo_mini/cell.json'}; "
          f"Fast DDS transport {a.transport}; "
          f"load {os.getloadavg()[0]:.2f} at the end; target: overhead <= {TARGET_MS:.0f} ms")
    print(f"{'frame':>5} {'estimate ms':>12} {'latency ms':>11} {'overhead ms':>12} {'node-side ms':>13} "
          f"{'confident':>9} {'grasps ms':>10}")
    worst = 0.0
    for k, f in enumerate(doc["frames"]):
        tm = f["detections"]["timing_ms"]
        lat = 1000 * (f["t_markers"] - f["t_publish"][0])
        over = lat - tm["estimate"]
        worst = max(worst, over)
        n = sum(p["confident"] for p in f["detections"]["poses"])
        print(f"{k:>5} {tm['estimate']:12.1f} {lat:11.1f} {over:12.1f} "
              f"{tm['publish_poses_after_arrival'] - tm['estimate']:13.1f} {n:>9} {tm.get('grasps', 0):10.1f}")
    ok = worst <= TARGET_MS
    print(f"worst overhead {worst:.1f} ms: {'within' if ok else 'OVER'} the {TARGET_MS:.0f} ms target")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
