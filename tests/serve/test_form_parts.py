"""``camera``, ``depth_scale`` and ``base_from_gripper`` may be sent as text fields or as file parts
(``curl -F camera=@camera.json``), over real HTTP to the real app; a malformed part is a 422 naming the field."""

import json
import shutil
import subprocess

import numpy as np
import pytest
import requests

from partpose.geometry.pose import Pose


def _post(url, image, **parts):
    """``parts``: name -> str (text field) or (filename, bytes) (file part)."""
    files = {"image": ("rgb.png", image, "image/png")}
    data = {}
    for k, v in parts.items():
        if isinstance(v, tuple):
            files[k] = (v[0], v[1], "application/octet-stream")
        else:
            data[k] = v
    return requests.post(url + "/v1/estimate", files=files, data=data, timeout=60)


def _assert_422(r, field):
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and detail.startswith(field + ":"), detail
    return detail


def test_camera_as_file_part_gives_poses(server, lmo_image_bytes, camera_json):
    """The shipped rgb-dense preset answers the same poses whether the camera comes as a file or a text field."""
    r_file = _post(server.url, lmo_image_bytes, camera=("camera.json", camera_json.encode()))
    assert r_file.status_code == 200, r_file.text
    poses = r_file.json()["poses"]
    assert poses and all(len(p["cam_from_obj"]) == 16 for p in poses)
    r_text = _post(server.url, lmo_image_bytes, camera=camera_json)
    assert r_text.status_code == 200
    assert [p["cam_from_obj"] for p in r_text.json()["poses"]] == [p["cam_from_obj"] for p in poses]


def test_malformed_file_parts_name_the_field(server, lmo_image_bytes, camera_json):
    d = _assert_422(_post(server.url, lmo_image_bytes, camera=("cam.json", b"{not json")), "camera")
    assert "not valid JSON" in d
    d = _assert_422(_post(server.url, lmo_image_bytes, camera=("cam.json", b"")), "camera")
    assert "'cam.json' is empty" in d
    d = _assert_422(_post(server.url, lmo_image_bytes, camera=("cam.json", b"\xff\xfe{\x00")), "camera")
    assert "not UTF-8" in d
    bad_nan = json.dumps(dict(json.loads(camera_json), fx=float("nan"))).encode()
    assert "nan" in _assert_422(_post(server.url, lmo_image_bytes, camera=("c.json", bad_nan)), "camera").lower()
    cam = ("camera.json", camera_json.encode())
    d = _assert_422(_post(server.url, lmo_image_bytes, camera=cam, depth_scale=("s.txt", b"abc")), "depth_scale")
    assert "not a number" in d and "'abc'" in d
    d = _assert_422(_post(server.url, lmo_image_bytes, camera=cam, depth_scale=("s.txt", b"-2")), "depth_scale")
    assert "positive" in d
    d = _assert_422(_post(server.url, lmo_image_bytes, camera=cam, depth_scale="-2"), "depth_scale")
    assert "greater than 0" in d and "UploadFile" not in d  # the file branch of the union is not shown
    d = _assert_422(_post(server.url, lmo_image_bytes, camera=cam, base_from_gripper=("p.json", b"[1, 2, 3]")),
                    "base_from_gripper")
    assert "16 numbers" in d
    assert requests.get(server.url + "/v1/health", timeout=10).json()["status"] == "ok"


class RecordingEstimator:
    """A plain ``PoseEstimator``: one fixed pose; keeps the observations it was given."""

    name = "recording"

    def __init__(self):
        self.seen = []

    def estimate(self, observation, catalog, detections=None):
        from partpose.estimators.base import PoseEstimates

        self.seen.append(observation)
        out = PoseEstimates()
        out.append(catalog.obj_ids[0], Pose(np.eye(3), [10.0, -20.0, 700.0]), 0.9)
        return out


def test_depth_scale_and_pose_as_file_parts_are_used(mini_catalog, lmo_image_bytes, lmo_depth_bytes, camera_json):
    """depth_scale "0.25" sent as a file part scales the depth PNG exactly as the text field does; the camera file
    part's intrinsics reach the estimator."""
    import cv2
    from serve_helpers import LiveServer

    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.service import PoseService

    est = RecordingEstimator()
    pose16 = json.dumps(Pose(np.eye(3), [400.0, 0.0, 300.0]).to_list16()).encode()
    with LiveServer(create_app(PoseService(est, mini_catalog), ServeSettings(warmup=False))) as s:
        files = {"image": ("rgb.png", lmo_image_bytes, "image/png"), "depth": ("d.png", lmo_depth_bytes, "image/png"),
                 "camera": ("camera.json", camera_json.encode(), "application/json"),
                 "depth_scale": ("scale.txt", b"0.25\n", "text/plain"),
                 "base_from_gripper": ("pose.json", pose16, "application/json")}
        r = requests.post(s.url + "/v1/estimate", files=files, timeout=30)
        assert r.status_code == 200, r.text
        assert r.json()["poses"][0]["cam_from_obj"][3::4] == [10.0, -20.0, 700.0, 1.0]
    obs = est.seen[0]
    png = cv2.imdecode(np.frombuffer(lmo_depth_bytes, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(obs.depth, png.astype(np.float32) * np.float32(0.25))
    cam = json.loads(camera_json)
    np.testing.assert_array_equal(obs.camera.K, [[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])


def test_openapi_allows_file_or_text(server):
    spec = requests.get(server.url + "/openapi.json", timeout=10).json()
    ref = spec["paths"]["/v1/estimate"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]["$ref"]
    props = spec["components"]["schemas"][ref.rsplit("/", 1)[1]]["properties"]
    for name in ("camera", "depth_scale", "base_from_gripper"):
        kinds = [(b.get("type"), b.get("format")) for b in props[name]["anyOf"]]
        assert ("string", "binary") in kinds and len(kinds) >= 2, (name, kinds)
    assert {"type": "number", "exclusiveMinimum": 0.0} in props["depth_scale"]["anyOf"]


@pytest.mark.skipif(shutil.which("curl") is None, reason="the curl binary is not installed")
def test_curl_file_part(server, lmo_image_bytes, camera_json, tmp_path):
    """What people try first: ``curl -F image=@img.png -F camera=@cam.json .../v1/estimate``."""
    (tmp_path / "img.png").write_bytes(lmo_image_bytes)
    (tmp_path / "cam.json").write_text(camera_json)
    for cam_arg in ("camera=@cam.json", "camera=<cam.json"):  # file part, and a text field read from the file
        p = subprocess.run(["curl", "-sS", "-w", "\n%{http_code}", "-F", "image=@img.png", "-F", cam_arg,
                            server.url + "/v1/estimate"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
        body, code = p.stdout.rsplit("\n", 1)
        assert p.returncode == 0 and code == "200", (cam_arg, p.stderr, body[:300])
        poses = json.loads(body)["poses"]
        assert poses and all(len(q["cam_from_obj"]) == 16 for q in poses)
