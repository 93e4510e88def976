import json

import numpy as np
import pytest

from partpose.train.fixture import make_fixture


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    from partpose.data.catalog import Catalog
    from partpose.models import KeypointNet, save_weights
    from partpose.models.pvnet import PRESETS

    root = tmp_path_factory.mktemp("pred")
    make_fixture(root, n_images=2, split="test", seed=3, with_targets=True)
    cat = Catalog.from_dir(root / "models")
    model = KeypointNet(PRESETS["lite0"].replace(pretrained=False, input_scale=1.0), cat.obj_ids)
    w = root / "w.pt"
    save_weights(w, model, {o: cat[o].keypoints for o in cat.obj_ids})
    return root, w


def test_predict_dataset_writes_valid_csv(tiny_weights, tmp_path):
    from partpose.cli.main import main
    from partpose.data.results import read_results_csv

    root, w = tiny_weights
    out = tmp_path / "results.csv"
    assert main(["predict", "--dataset", str(root), "--out", str(out), "--weights", str(w)]) == 0
    rows = read_results_csv(out)  # raises on any malformed line
    assert out.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    for r in rows:
        assert r.obj_id in (1, 2) and 0 <= r.score <= 1
        assert np.allclose(r.cam_from_obj.R @ r.cam_from_obj.R.T, np.eye(3), atol=1e-5)


def test_predict_image_writes_json_and_overlay(tiny_weights, tmp_path):
    from partpose.cli.main import main

    root, w = tiny_weights
    out = tmp_path / "o"
    img = root / "test" / "000000" / "rgb" / "000000.png"
    assert main(["predict", "--image", str(img), "--camera", str(root / "camera.json"), "--out", str(out),
                 "--weights", str(w), "--models", str(root / "models")]) == 0
    doc = json.loads((out / "poses.json").read_text())
    assert "poses" in doc and (out / "overlay.png").stat().st_size > 0


def test_predict_bad_input_is_one_line_error(tmp_path, capsys):
    from partpose.cli.main import main

    assert main(["predict", "--image", str(tmp_path / "missing.png"), "--camera", "x.json", "--out",
                 str(tmp_path / "o"), "--weights", str(tmp_path / "none.pt")]) == 2
    assert "error" in capsys.readouterr().err


def test_estimator_on_synthetic_field_recovers_pose():
    """End to end without a trained network: a fake network output built from the GT gives the GT pose."""
    import torch

    from partpose.estimators.base import Observation
    from partpose.estimators.keypoint import KeypointPoseEstimator
    from partpose.geometry.camera import Camera, project_points
    from partpose.geometry.pose import Pose
    from partpose.geometry.rotations import axis_angle_to_rotmat, rotation_angle_deg

    K = np.array([[500.0, 0, 159.5], [0, 500.0, 127.5], [0, 0, 1]])
    cam = Camera(K, 320, 256)
    kp3d = np.random.default_rng(0).uniform(-40, 40, (9, 3))
    kp3d[-1] = 0
    pose = Pose(axis_angle_to_rotmat([0.3, -0.5, 0.2]), np.array([10.0, -5.0, 500.0]))
    uv = project_points(kp3d, pose, cam)

    class FakeNet(torch.nn.Module):
        obj_ids = [7]

        class config:  # noqa: N801
            input_scale = 1.0
            out_stride = 4

        def __init__(self):
            super().__init__()
            self.p = torch.nn.Parameter(torch.zeros(1))

        def forward(self, x):
            h, w = x.shape[-2] // 4, x.shape[-1] // 4
            ys, xs = np.mgrid[0:h, 0:w]
            u, v = xs * 4 + 1.5, ys * 4 + 1.5
            m = (np.hypot(u - uv[-1, 0], v - uv[-1, 1]) < 30)
            seg = torch.full((1, 2, h, w), -10.0)
            seg[0, 0][torch.tensor(~m)] = 10.0
            seg[0, 1][torch.tensor(m)] = 10.0
            d = np.stack([uv[:, 0, None, None] - u, uv[:, 1, None, None] - v], 1)
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
            return {"seg": seg, "vec": torch.tensor(d, dtype=torch.float32).view(1, 1, 9, 2, h, w)}

    est = KeypointPoseEstimator(FakeNet(), {7: kp3d})
    res = est.estimate(Observation(np.zeros((256, 320, 3), np.uint8), cam))
    assert res.obj_ids == [7]
    assert rotation_angle_deg(res.poses[0].R, pose.R) < 0.5 and np.linalg.norm(res.poses[0].t - pose.t) < 3.0
    assert 0.5 < res.scores[0] <= 1.0


@pytest.mark.parametrize("pose", ["pnp", "patch"])
def test_predict_dense_dataset_and_image(tiny_weights, tmp_path, pose):
    """``--method dense``: boxes from the keypoint weights, dense weights on the crops -> valid CSV / JSON."""
    from partpose.cli.main import main
    from partpose.data.catalog import Catalog
    from partpose.data.results import read_results_csv
    from partpose.models.dense import DenseCorrNet, get_dense_preset, object_table, save_dense_weights

    root, w = tiny_weights
    cat = Catalog.from_dir(root / "models")
    cfg = get_dense_preset("dense_lite0").replace(pretrained=False, input_size=64)
    dw = tmp_path / "dense.pt"
    save_dense_weights(dw, DenseCorrNet(cfg, cat.obj_ids, object_table(cat, cfg)))
    out = tmp_path / "dense.csv"
    args = ["--method", "dense", "--weights", str(dw), "--detector-weights", str(w), "--dense-pose", pose]
    assert main(["predict", "--dataset", str(root), "--out", str(out), *args]) == 0
    for r in read_results_csv(out):
        assert r.obj_id in cat.obj_ids and 0 <= r.score <= 1
    img = next((root / "test").glob("*/rgb/*"))
    assert main(["predict", "--image", str(img), "--out", str(tmp_path / "one"), *args]) == 0
    doc = json.loads((tmp_path / "one" / "poses.json").read_text())
    assert all(len(p["box"]) == 3 for p in doc["poses"])
    assert (tmp_path / "one" / "overlay.png").exists()
