"""The real server on 127.0.0.1 over HTTP: good requests return poses, bad ones a 4xx JSON message, and the
server keeps answering after each."""

import json
import threading
import time

import numpy as np
import pytest
import requests

from partpose.geometry.pose import Pose


def post(server, image, camera, depth=None, ctype="image/png", **data):
    files = {"image": ("rgb.png", image, ctype)}
    if depth is not None:
        files["depth"] = ("depth.png", depth, "image/png")
    return requests.post(server.url + "/v1/estimate", files=files, data={"camera": camera, **data}, timeout=60)


def assert_alive(server):
    r = requests.get(server.url + "/v1/health", timeout=10)
    assert r.status_code == 200 and r.json()["status"] == "ok"


def assert_json_4xx(r, status):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert isinstance(body["detail"], str) and body["detail"]


def test_health_objects_openapi(server, mini_catalog):
    h = requests.get(server.url + "/v1/health", timeout=10).json()
    assert h["warm"] is True and h["capacity"] == 3 and h["objects"] == len(mini_catalog)
    objs = requests.get(server.url + "/v1/objects", timeout=10).json()["objects"]
    assert [o["obj_id"] for o in objs] == mini_catalog.obj_ids
    assert objs[0]["diameter"] == pytest.approx(102.099)
    spec = requests.get(server.url + "/openapi.json", timeout=10).json()
    assert "/v1/estimate" in spec["paths"] and "multipart/form-data" in json.dumps(spec["paths"]["/v1/estimate"])


def _check_poses(body, catalog):
    assert body["poses"], body
    for p in body["poses"]:
        assert len(p["cam_from_obj"]) == 16 and np.isfinite(p["cam_from_obj"]).all()
        T = Pose.from_matrix(p["cam_from_obj"])
        assert np.allclose(T.R @ T.R.T, np.eye(3), atol=1e-6)
        # in front of the camera; no upper bound: the shipped early weights misjudge depth (issue 4)
        assert T.t[2] > 0
        assert p["obj_id"] in catalog
        assert np.isfinite(p["score"])
    assert body["timing_ms"]["estimate"] > 0 and "grasps" not in body


def test_lmo_image_returns_poses_preset_pipeline(server, lmo_image_bytes, camera_json):
    """The real LM-O image through the shipped rgb-dense preset pipeline (the server fixture's estimator)."""
    assert server.service.name == "rgb-dense"
    r = post(server, lmo_image_bytes, camera_json)
    assert r.status_code == 200, r.text
    _check_poses(r.json(), server.service.catalog)


def test_lmo_image_returns_poses_blob_estimator(mini_catalog, lmo_image_bytes, camera_json):
    from blob_estimator import BlobEstimator
    from serve_helpers import LiveServer

    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.service import PoseService

    with LiveServer(create_app(PoseService(BlobEstimator(), mini_catalog), ServeSettings(warmup=False))) as s:
        r = post(s, lmo_image_bytes, camera_json)
        assert r.status_code == 200, r.text
        _check_poses(r.json(), mini_catalog)
        assert r.json()["poses"][0]["cam_from_obj"][:3] == [1.0, 0.0, 0.0]  # the blob estimator's identity R


class FixedPoseEstimator:
    """A plain ``PoseEstimator``: always the same estimates; records the observations it was given."""

    def __init__(self, estimates):
        self.estimates = estimates
        self.seen = []

    def estimate(self, observation, catalog, detections=None):
        self.seen.append(observation)
        return self.estimates


def _fixed_estimates(catalog):
    from scipy.spatial.transform import Rotation

    from partpose.estimators.base import PoseEstimates

    est = PoseEstimates()
    rng = np.random.default_rng(7)
    ids = catalog.obj_ids
    for k, score in enumerate((0.31, 0.97, 0.5)):
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        est.append(ids[k], Pose(R, rng.uniform(-150, 150, 3) + [0.0, 0.0, 800.0]), score, {"k": k})
    est.append(ids[3], Pose(np.eye(3), [0.0, 0.0, 500.0]), float("nan"))  # no finite score: never answered
    return est


def test_fixed_pose_estimator_comes_back_exactly(mini_catalog, lmo_image_bytes, lmo_depth_bytes, camera_json):
    """What the estimator returns is what the client reads: every finite pose bit for bit (16 numbers, row-major
    cam_from_obj, mm), its obj_id and score, best score first; and the estimator sees the uploaded RGB (not BGR),
    the camera and the depth in mm (PNG value x depth_scale)."""
    import cv2
    from serve_helpers import LiveServer

    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.service import PoseService

    fixed = _fixed_estimates(mini_catalog)
    est = FixedPoseEstimator(fixed)
    cam = dict(json.loads(camera_json), depth_scale=0.5)
    with LiveServer(create_app(PoseService(est, mini_catalog), ServeSettings(warmup=False))) as s:
        r = post(s, lmo_image_bytes, json.dumps(cam), depth=lmo_depth_bytes)
    assert r.status_code == 200, r.text
    got = r.json()["poses"]
    order = [1, 2, 0]  # scores 0.97, 0.5, 0.31; the NaN score is dropped
    assert [p["obj_id"] for p in got] == [fixed.obj_ids[i] for i in order]
    assert [p["score"] for p in got] == [fixed.scores[i] for i in order]
    for p, i in zip(got, order):
        assert p["cam_from_obj"] == fixed.poses[i].to_list16()  # exact: no float lost on the way
        assert p.get("base_from_obj") is None
    assert len(est.seen) == 1
    obs = est.seen[0]
    bgr = cv2.imdecode(np.frombuffer(lmo_image_bytes, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(obs.image, bgr[:, :, ::-1])
    np.testing.assert_array_equal(obs.camera.K, [[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
    png = cv2.imdecode(np.frombuffer(lmo_depth_bytes, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(obs.depth, png.astype(np.float32) * np.float32(0.5))


def test_depth_accepted_and_used(server, lmo_image_bytes, lmo_depth_bytes, camera_json):
    r = post(server, lmo_image_bytes, camera_json, depth=lmo_depth_bytes)
    assert r.status_code == 200, r.text
    assert r.json()["poses"]


def test_jpeg_accepted(server, lmo_image_bytes, camera_json):
    import cv2

    im = cv2.imdecode(np.frombuffer(lmo_image_bytes, np.uint8), cv2.IMREAD_COLOR)
    ok, jpg = cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])
    r = post(server, jpg.tobytes(), camera_json, ctype="image/jpeg")
    assert r.status_code == 200, r.text


def test_corrupt_image(server, lmo_image_bytes, camera_json):
    truncated = lmo_image_bytes[: len(lmo_image_bytes) // 3]
    assert_json_4xx(post(server, truncated, camera_json), 400)
    flipped = bytearray(lmo_image_bytes)
    flipped[16:24] = b"\xff" * 8  # IHDR width/height -> nonsense
    r = post(server, bytes(flipped), camera_json)
    assert 400 <= r.status_code < 500 and isinstance(r.json()["detail"], str)
    assert_json_4xx(post(server, b"GIF89a not an image", camera_json), 415)
    assert_alive(server)


def test_wrong_content_type(server, lmo_image_bytes, camera_json):
    assert_json_4xx(post(server, lmo_image_bytes, camera_json, ctype="text/plain"), 415)
    r = requests.post(server.url + "/v1/estimate", json={"camera": camera_json}, timeout=10)
    assert_json_4xx(r, 415)
    r = requests.post(server.url + "/v1/estimate", data=lmo_image_bytes, headers={"Content-Type": "image/png"},
                      timeout=10)
    assert_json_4xx(r, 415)
    assert_alive(server)


def test_nan_and_bad_intrinsics(server, lmo_image_bytes, camera_json):
    cam = json.loads(camera_json)
    bad = dict(cam, fx=float("nan"))
    r = post(server, lmo_image_bytes, json.dumps(bad))  # json.dumps writes NaN
    assert_json_4xx(r, 422)
    assert "nan" in r.json()["detail"].lower()
    assert_json_4xx(post(server, lmo_image_bytes, json.dumps(dict(cam, fy=-5))), 422)
    assert_json_4xx(post(server, lmo_image_bytes, "{not json"), 422)
    assert_json_4xx(post(server, lmo_image_bytes, json.dumps(dict(cam, width=320))), 422)  # size mismatch
    r = requests.post(server.url + "/v1/estimate", files={"image": ("a.png", lmo_image_bytes, "image/png")},
                      timeout=10)
    assert_json_4xx(r, 422)  # camera missing
    assert_alive(server)


def test_oversized_upload(server, lmo_image_bytes, camera_json):
    limit = server.service.limits.max_body_bytes
    big = lmo_image_bytes + b"\0" * (limit + 1)
    r = post(server, big, camera_json)
    assert_json_4xx(r, 413)

    def chunks():  # no Content-Length: the limit is enforced while streaming
        yield (b'--xyz\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n'
               b"Content-Type: image/png\r\n\r\n")
        for _ in range(limit // 65536 + 2):
            yield b"\0" * 65536

    r = requests.post(server.url + "/v1/estimate", data=chunks(),
                      headers={"Content-Type": "multipart/form-data; boundary=xyz"}, timeout=30)
    assert_json_4xx(r, 413)
    assert_alive(server)


def test_image_pixel_limit(server, camera_json):
    import cv2

    im = np.zeros((4200, 4200), np.uint8)  # 17.6 Mpx > 16.8 Mpx; compresses to a few kB
    ok, png = cv2.imencode(".png", im)
    r = post(server, png.tobytes(), camera_json)
    assert_json_4xx(r, 413)
    assert_alive(server)


def test_busy_gives_503_quickly_and_recovers(mini_catalog, lmo_image_bytes, camera_json):
    """1 worker + 1 queue slot and a slow estimator: of 6 simultaneous requests some get a fast 503."""
    from blob_estimator import BlobEstimator
    from serve_helpers import LiveServer

    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.service import PoseService

    svc = PoseService(BlobEstimator(sleep_s=1.0), mini_catalog)
    app = create_app(svc, ServeSettings(workers=1, queue=1, timeout_s=30, warmup=False))
    results = []
    with LiveServer(app) as s:
        def one():
            t0 = time.perf_counter()
            r = post(s, lmo_image_bytes, camera_json)
            results.append((r.status_code, time.perf_counter() - t0, r))

        ts = [threading.Thread(target=one) for _ in range(6)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        codes = sorted(c for c, _, _ in results)
        assert set(codes) <= {200, 503} and codes.count(200) >= 1 and codes.count(503) >= 1, codes
        for c, dt, r in results:
            if c == 503:
                assert dt < 1.0 and r.headers.get("retry-after") == "1" and r.json()["detail"]
        r = post(s, lmo_image_bytes, camera_json)
        assert r.status_code == 200
        assert requests.get(s.url + "/v1/health", timeout=10).json()["in_flight"] == 0


def test_timeout_gives_504_and_keeps_capacity_honest(mini_catalog, lmo_image_bytes, camera_json):
    from blob_estimator import BlobEstimator
    from serve_helpers import LiveServer

    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.service import PoseService

    svc = PoseService(BlobEstimator(sleep_s=1.5), mini_catalog)
    app = create_app(svc, ServeSettings(workers=1, queue=0, timeout_s=0.3, warmup=False))
    with LiveServer(app) as s:
        r = post(s, lmo_image_bytes, camera_json)
        assert_json_4xx_or_5xx = r.status_code == 504 and isinstance(r.json()["detail"], str)
        assert assert_json_4xx_or_5xx, r.text
        # the timed-out inference still runs: capacity stays taken until it ends, so no pile-up
        assert post(s, lmo_image_bytes, camera_json).status_code == 503
        time.sleep(1.6)
        assert requests.get(s.url + "/v1/health", timeout=10).json()["in_flight"] == 0


def test_cell_adds_base_poses_and_grasps(mini_catalog, lmo_image_bytes, lmo_depth_bytes, camera_json, tmp_path):
    from lmo_cell import write_lmo_cell
    from serve_helpers import MINI, REPO, LiveServer, make_estimator

    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.cell import CellAdapter
    from partpose.serve.service import PoseService

    cell_path = write_lmo_cell(tmp_path / "cell.json", MINI / "models", REPO / "examples" / "camera_lmo.json",
                               MINI / "test" / "000002" / "depth" / "000003.png")
    cell = CellAdapter.from_json(cell_path)
    svc = PoseService(make_estimator(mini_catalog), mini_catalog, cell=cell)
    with LiveServer(create_app(svc, ServeSettings(warmup=False))) as s:
        body = post(s, lmo_image_bytes, camera_json, depth=lmo_depth_bytes).json()
    assert body["poses"] and "grasps" in body and "grasp" in body["timing_ms"]
    bfc = cell.base_from_cam()
    for p in body["poses"]:
        expect = (bfc @ Pose.from_matrix(p["cam_from_obj"])).matrix
        assert np.allclose(np.reshape(p["base_from_obj"], (4, 4)), expect, atol=1e-6)
    for g in body["grasps"]:
        assert 0 <= g["instance"] < len(body["poses"]) and len(g["base_from_gripper"]) == 16


class FixedPoses:
    """A PoseEstimator that answers two fixed poses (the LM-O frame's GT of obj 5 with score 0.9, of obj 1 with
    0.2) and, as a verified pipeline, has a confidence threshold ``min_score`` of 0.5."""

    name = "fixed"
    min_score = 0.5

    def __init__(self, gts):
        self.gts = gts

    def estimate(self, observation, catalog, detections=None):
        from partpose.estimators.base import PoseEstimates

        out = PoseEstimates()
        for (oid, pose), score in zip(self.gts, (0.9, 0.2)):
            out.append(oid, pose, score, {"source": "fixed"})
        return out


def test_cell_plans_grasps_only_for_confident_poses(mini_catalog, lmo_image_bytes, camera_json, tmp_path):
    """Below the estimator's threshold a pose is answered with confident: false and gets no grasp, with the
    reason; --min-score (PoseService.min_score) overrides the threshold."""
    from lmo_cell import write_lmo_cell
    from serve_helpers import MINI, REPO, LiveServer

    from partpose.data.bop import BopDataset
    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.cell import CellAdapter
    from partpose.serve.service import PoseService

    gt = {g.obj_id: g.cam_from_obj for g in BopDataset(MINI, "test").gt(2, 3)}
    est = FixedPoses([(5, gt[5]), (1, gt[1])])
    cell_path = write_lmo_cell(tmp_path / "cell.json", MINI / "models", REPO / "examples" / "camera_lmo.json",
                               MINI / "test" / "000002" / "depth" / "000003.png")
    cell = CellAdapter.from_json(cell_path, max_grasps=50)
    svc = PoseService(est, mini_catalog, cell=cell)
    with LiveServer(create_app(svc, ServeSettings(warmup=False))) as s:
        body = post(s, lmo_image_bytes, camera_json).json()
    assert body["min_score"] == 0.5
    assert [(p["obj_id"], p["confident"]) for p in body["poses"]] == [(5, True), (1, False)]
    assert body["grasps"] and {g["instance"] for g in body["grasps"]} == {0}
    assert "no_grasp" not in body["poses"][0]
    assert body["poses"][1]["no_grasp"].startswith("not confident (score 0.200 < min_score 0.5)")
    # a lower threshold: both poses are confident and both get grasps
    low = PoseService(est, mini_catalog, cell=cell, min_score=0.1).run(lmo_image_bytes, camera_json).to_json()
    assert [p["confident"] for p in low["poses"]] == [True, True] and low["min_score"] == 0.1
    assert {g["instance"] for g in low["grasps"]} == {0, 1} and all("no_grasp" not in p for p in low["poses"])
    # without a cell the poses are still marked, and no grasp field is sent
    plain = PoseService(est, mini_catalog).run(lmo_image_bytes, camera_json).to_json()
    assert [p["confident"] for p in plain["poses"]] == [True, False] and "grasps" not in plain
