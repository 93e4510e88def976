"""``partpose ros2`` on a real ROS 2 graph: the node and a plain-rclpy camera (``rclpy_client.py``, no partpose
code) as two processes, localhost discovery, a random ROS_DOMAIN_ID.

The node mechanics run with a cheap real estimator (``tests/serve/blob_estimator.py``: a colour blob's centroid
at its median depth), the shutdown tests with ``slow_estimator.py`` (60 s of numpy work); the accuracy test runs
the README's preset on the bundled real LM-O frame. All in the default (CI) selection: 45-66 s for the file on the
2-core box (79-97 s with both cores busy; the real frame 15-38 s of it); every subprocess has a timeout.
"""

from __future__ import annotations

import json
import re
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
pytest.importorskip("rclpy")

from ros_helpers import MINI, REPO, ros_env, run_client, start_client, start_node, stop_node, wait_for_line  # noqa: E402

BLOB = str(REPO / "tests" / "serve" / "blob_estimator.py") + ":BlobEstimator"
SLOW = str(Path(__file__).resolve().parent / "slow_estimator.py")
EXIT_S = 5.0  # a signal ends the node within this, whatever it is doing (measured: 0.3-2.5 s)


def _mesh_markers(frame: dict) -> list[dict]:
    return [m for m in frame["markers"] if m["type"] == 10]


def test_node_survives_malformed_messages_answers_good_frames_and_the_trigger(tmp_path, record_property):
    """20 malformed messages (10 kinds: encodings, truncated/empty data, sizes differing from camera_info, NaN
    intrinsics, all-zero depth), then two good frames: both answered, every bad message counted and each reason
    logged once; ``~/estimate_once`` re-estimates the latest frame; SIGINT stops the node cleanly."""
    env = ros_env(tmp_path)
    log = tmp_path / "node.log"
    node = start_node(env, log, "--method", BLOB, "--min-score", "0", "--qos", "reliable",
                      "--cell", str(MINI / "cell.json"))
    try:
        rc, doc = run_client(env, tmp_path / "r.json", "--bad", "20", "--frames", "2", "--trigger", "--qos",
                             "reliable", "--timeout", "60", timeout=120)
    finally:
        code, dt = stop_node(node, signal.SIGINT)
    text = log.read_text()
    record_property("exit_s", round(dt, 3))
    record_property("confirm_s", doc.get("confirm_s"))
    assert rc == 0, doc.get("_stderr", "") + text
    assert doc["bad_sent"] == 20 and len(doc["frames"]) == 2 and all(f["answered"] for f in doc["frames"])
    assert doc["bad_before"] == 0 and doc["bad_confirmed"] == 20, doc["confirm_s"]  # each one counted, in turn
    last = doc["frames"][-1]["detections"]
    assert last["stats"]["bad_messages"] == 20 and last["stats"]["estimates"] == 3  # + the client's handshake frame
    assert sorted(last["stats"]["bad_by_reason"].values()) == [2] * 10
    warnings = [ln for ln in text.splitlines() if "skipping a bad" in ln]
    assert len(warnings) == 10 and len(set(warnings)) == 10, warnings  # each of the 10 reasons once
    for reason in ("'yuv422' is not supported", "has no data", "but camera_info says 640x480", "not 9 finite",
                   "holds no valid measurement", "expected step"):
        assert reason in text
    for f in doc["frames"]:  # the blob estimator's pose of obj 1, published in metres in the image frame
        mk = _mesh_markers(f)
        assert 1000 * np.array(mk[0]["position"]) == pytest.approx(_blob_t_mm(True), abs=0.01)
        assert f["markers"][0]["action"] == 3 and len(mk) == 1 and mk[0]["ns"] == "obj_000001"
        assert mk[0]["frame_id"] == "camera_color_optical_frame" and mk[0]["scale"] == [0.001] * 3
        assert 0.5 < mk[0]["position"][2] < 1.5  # metres (the scene is ~1 m away)
        assert f["poses"]["poses"][0]["position"] == pytest.approx(mk[0]["position"])
        det = f["detections"]
        assert det["poses"][0]["cam_from_obj_mm"][11] == pytest.approx(1000 * mk[0]["position"][2])
        assert "grasps" in det and det["base_frame"] == "base_link"
    trig = doc["trigger"]
    assert trig["success"] and json.loads(trig["message"])["confident_obj_ids"] == [1]
    assert code == 0 and dt < EXIT_S and "shutting down" in text and "Traceback" not in text
    assert "abandoned" not in text and "shutdown step" not in text  # orderly: no step failed, nothing cut


def _blob_t_mm(depth: bool) -> np.ndarray:
    """What the blob estimator finds on the bundled frame read from the files (the node must publish the same)."""
    sys.path.insert(0, str(REPO / "tests" / "serve"))
    from blob_estimator import BlobEstimator

    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation

    scene = MINI / "test" / "000002"
    obs = Observation.from_files(MINI / "camera.json", scene / "rgb" / "000003.png",
                                 scene / "depth" / "000003.png" if depth else None)
    return BlobEstimator().estimate(obs, Catalog.from_dir(MINI / "models")).poses[0].t


@pytest.mark.parametrize("depth", [True, False])
def test_node_decodes_bgr8_and_32fc1_on_remapped_topics_and_runs_without_depth(tmp_path, depth, record_property):
    """bgr8 colour and 32FC1 depth in metres (or ``--no-depth``: colour + camera_info only) on a topic remapped
    with ``--ros-args -r``, a ROS parameter set with ``-p``: the published pose is the one the estimator finds
    on the image files (to 0.01 mm); SIGTERM exits 0."""
    env = ros_env(tmp_path)
    log = tmp_path / "node.log"
    node = start_node(env, log, "--method", BLOB, "--min-score", "0", "--color-topic", "/cam/rgb",
                      *([] if depth else ["--no-depth"]),
                      "--ros-args", "-r", "/cam/rgb:=/camera/color/image_raw", "-p", "slop_s:=0.01")
    try:
        rc, doc = run_client(env, tmp_path / "r.json", "--frames", "1", "--depth-encoding", "32FC1",
                             "--color-encoding", "bgr8", "--timeout", "60",
                             *([] if depth else ["--no-depth-node"]), timeout=120)
    finally:
        code, dt = stop_node(node, signal.SIGTERM)
    record_property("exit_s", round(dt, 3))
    assert rc == 0, doc.get("_stderr", "") + log.read_text()
    mk = _mesh_markers(doc["frames"][0])
    assert len(mk) == 1 and doc["frames"][0]["detections"]["min_score"] == 0.0
    assert 1000 * np.array(mk[0]["position"]) == pytest.approx(_blob_t_mm(depth), abs=0.01)
    assert code == 0 and dt < EXIT_S and "shutting down" in log.read_text(), log.read_text()


@pytest.mark.parametrize("phase,sig", [("estimate", signal.SIGTERM), ("estimate", signal.SIGINT),
                                       ("loading", signal.SIGTERM)])
def test_a_signal_mid_estimate_or_mid_loading_ends_the_node_with_0_within_seconds(tmp_path, phase, sig,
                                                                                   record_property):
    """SIGTERM / SIGINT while the estimator is 60 s into numpy work (an estimate in flight, or still loading):
    exit code 0 within EXIT_S, the estimate abandoned and said so, no traceback."""
    env = ros_env(tmp_path)
    log = tmp_path / "node.log"
    node = start_node(env, log, "--method", f"{SLOW}:{'SlowEstimate' if phase == 'estimate' else 'SlowLoad'}",
                      "--min-score", "0")
    client = start_client(env, tmp_path / "r.json", "--frames", "1", "--timeout", "60") if phase == "estimate" else None
    try:
        wait_for_line(log, f"slow_estimator: {phase} started", timeout=90)
        code, dt = stop_node(node, sig)
    finally:
        node.kill()
        if client is not None:  # SIGINT: rclpy ends it cleanly (a kill would leave its segment in /dev/shm)
            stop_node(client, signal.SIGINT, timeout=10)
    text = log.read_text()
    record_property("exit_s", round(dt, 3))
    assert code == 0 and dt < EXIT_S, (code, dt, text)
    assert "Traceback" not in text and "shutdown step" not in text and "callback failed" not in text, text
    if phase == "estimate":
        assert "shutting down ({'frames': 1, 'estimates': 0" in text and "an estimate in flight is abandoned" in text
    else:
        assert "interrupted while starting" in text and "shutting down" not in text


def test_node_on_the_bundled_real_frame_finds_the_parts_in_metres_in_the_image_frame(tmp_path, record_property):
    """The Done-when test: the README preset on the real LM-O frame over the default topics and QoS. Every
    MESH_RESOURCE marker is a right part (ADD(-S) < 0.1 d against the ground truth), in metres, in the image's
    frame and stamp, the PoseArray holds the same poses, the side channel names them with their confidences."""
    from scipy.spatial.transform import Rotation

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.eval.pose_error import add, adi
    from partpose.geometry.pose import Pose

    env = ros_env(tmp_path)
    log = tmp_path / "node.log"
    node = start_node(env, log, "--method", "rgbd-registration+refine", "--cell", str(MINI / "cell.json"))
    try:
        rc, doc = run_client(env, tmp_path / "r.json", "--frames", "1", "--timeout", "300", timeout=400)
    finally:
        code, dt = stop_node(node, signal.SIGTERM)
    record_property("exit_s", round(dt, 3))
    assert rc == 0, doc.get("_stderr", "") + log.read_text()
    f = doc["frames"][0]
    mk, poses = _mesh_markers(f), f["poses"]["poses"]
    assert f["markers"][0]["action"] == 3 and len(poses) == len(mk)
    cat = Catalog.from_dir(MINI / "models_eval")
    gt = {g.obj_id: g.cam_from_obj for g in BopDataset(MINI, "test").gt(2, 3)}
    right, wrong = [], []
    for m, p in zip(mk, poses):
        assert re.fullmatch(r"obj_\d{6}", m["ns"]) and m["mesh_resource"].startswith("file://")
        assert Path(m["mesh_resource"][7:]).is_file() and m["frame_id"] == "camera_color_optical_frame"
        assert m["stamp"] == [int(x) for x in f["stamp"].split(".")]
        assert p["position"] == pytest.approx(m["position"]) and p["orientation"] == pytest.approx(m["orientation"])
        oid = int(m["ns"][4:])
        est = Pose(Rotation.from_quat(m["orientation"]).as_matrix(), 1000.0 * np.array(m["position"]))
        info = cat.info(oid)
        sym = info.get("symmetries_discrete") or info.get("symmetries_continuous")
        err = (adi if sym else add)(est.R, est.t, gt[oid].R, gt[oid].t, np.asarray(cat[oid].vertices, np.float64))
        (right if err < 0.1 * info["diameter"] else wrong).append((oid, round(err / info["diameter"], 3)))
    det = f["detections"]
    confident = [p for p in det["poses"] if p["confident"]]
    assert [int(p["marker"]["ns"][4:]) for p in confident] == [int(m["ns"][4:]) for m in mk]
    assert all(p["score"] >= det["min_score"] for p in confident)
    # 7 of the 8 parts right and published as confident (the ape, wrong, is held back); nothing wrong is published
    assert wrong == [] and len(right) >= 7, (right, wrong)
    grasps = det["grasps"]
    assert len(grasps) >= 4 and {g["obj_id"] for g in grasps} <= {p["obj_id"] for p in confident}
    assert code == 0 and dt < EXIT_S and "abandoned" not in log.read_text()
