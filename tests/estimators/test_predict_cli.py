"""``partpose predict``: one poses.json schema and an overlay for every method, dataset CSVs with real rows, the
registration preset through the CLI (known answer on rendered RGB-D), --min-score, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
from pipeline_cases import write_depth_dataset

from partpose.errors import InputError
from partpose.train.fixture import make_fixture

POSE_KEYS = {"obj_id", "score", "confident", "cam_from_obj", "R", "t_mm", "source", "extras"}
DOC_KEYS = {"image", "depth", "camera", "method", "models", "min_score", "confidence_threshold", "time_s", "timings_s",
            "poses", "dropped"}


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    """A fixture dataset (RGB) + untrained keypoint and dense weights for its objects; the keypoint network's class
    head is set to say "object 1" everywhere, so that both methods find (meaningless) instances."""
    import torch

    from partpose.data.catalog import Catalog
    from partpose.models import KeypointNet, save_weights
    from partpose.models.dense import DenseCorrNet, get_dense_preset, object_table, save_dense_weights
    from partpose.models.pvnet import PRESETS

    root = tmp_path_factory.mktemp("pred")
    make_fixture(root, n_images=2, split="test", seed=3, with_targets=True)
    cat = Catalog.from_dir(root / "models")
    torch_seed()
    model = KeypointNet(PRESETS["lite0"].replace(pretrained=False, input_scale=1.0), cat.obj_ids)
    with torch.no_grad():
        model.seg_out.weight.zero_()
        model.seg_out.bias.copy_(torch.tensor([0.0, 6.0, 0.0]))
    w = root / "w.pt"
    save_weights(w, model, {o: cat[o].keypoints for o in cat.obj_ids})
    cfg = get_dense_preset("dense_lite0").replace(pretrained=False, input_size=64)
    dw = root / "dense.pt"
    save_dense_weights(dw, DenseCorrNet(cfg, cat.obj_ids, object_table(cat, cfg)))
    return root, w, dw


def torch_seed():
    import torch

    torch.manual_seed(0)


@pytest.fixture(scope="module")
def rgbd(tmp_path_factory):
    return write_depth_dataset(tmp_path_factory.mktemp("rgbd_cli"), n_images=2)


def _check_doc(out, method):
    doc = json.loads((out / "poses.json").read_text())
    assert set(doc) == DOC_KEYS and doc["method"] == method
    assert {"detect", "coarse", "refine", "verify", "total"} <= set(doc["timings_s"])
    assert len(doc["camera"]["cam_K"]) == 9 and doc["time_s"] > 0
    for p in doc["poses"]:
        assert set(p) == POSE_KEYS
        T = np.reshape(p["cam_from_obj"], (4, 4))
        assert np.allclose(T[:3, :3].reshape(-1), p["R"]) and np.allclose(T[:3, 3], p["t_mm"])
    assert [p["score"] for p in doc["poses"]] == sorted((p["score"] for p in doc["poses"]), reverse=True)
    assert (out / "overlay.png").stat().st_size > 0
    if doc["confidence_threshold"] is None:  # no verifier: the scores are not calibrated confidences
        assert all(p["confident"] is None for p in doc["poses"]) and doc["min_score"] >= 0
    return doc


@pytest.mark.parametrize("method", ["rgb-keypoint", "rgb-dense", "rgbd-registration"])
def test_predict_image_same_schema_and_overlay_for_every_method(tiny_weights, rgbd, tmp_path, method):
    from partpose.cli.main import main

    root, w, dw = tiny_weights
    if method == "rgbd-registration":
        img = rgbd[0] / "test" / "000000" / "rgb" / "000000.png"
        args = ["--depth", str(rgbd[0] / "test" / "000000" / "depth" / "000000.png"),
                "--camera", str(rgbd[0] / "camera.json")]
    else:
        img = root / "test" / "000000" / "rgb" / "000000.png"
        args = ["--camera", str(root / "camera.json"), "--weights", str(w if method == "rgb-keypoint" else dw)]
        args += ["--detector-weights", str(w)] if method == "rgb-dense" else []
    out = tmp_path / "o"
    assert main(["predict", "--method", method, "--image", str(img), "--out", str(out), *args]) == 0
    doc = _check_doc(out, method)
    if method == "rgbd-registration":  # the known answer: the rendered part's GT pose, ADD < 0.05 d
        from partpose.eval.pose_error import add

        gt, part = rgbd[1][0], rgbd[2]
        p = doc["poses"][0]
        err = add(np.reshape(p["R"], (3, 3)), p["t_mm"], gt.R, gt.t, part.vertices.astype(np.float64))
        assert len(doc["poses"]) == 1 and err < 0.05 * part.diameter
        assert doc["depth"].endswith("000000.png") and p["source"] == "registration"


def test_predict_registration_default_and_min_score(rgbd, tmp_path, capsys):
    """--method rgbd-registration, the default method with depth beside a BOP image, --min-score."""
    from partpose.cli.main import main

    root = rgbd[0]
    img = root / "test" / "000000" / "rgb" / "000001.png"
    out = tmp_path / "a"
    assert main(["predict", "--method", "rgbd-registration", "--image", str(img), "--out", str(out)]) == 0
    doc = _check_doc(out, "rgbd-registration")
    assert doc["depth"].endswith("depth/000001.png")  # found beside the image; camera from scene_camera.json
    out2 = tmp_path / "b"  # the default method with depth: the verified preset
    assert main(["predict", "--image", str(img), "--out", str(out2), "--min-score", "0"]) == 0
    doc2 = _check_doc(out2, "rgbd-registration+refine")
    score = max(p["score"] for p in doc2["poses"])
    out3 = tmp_path / "c"
    capsys.readouterr()
    assert main(["predict", "--image", str(img), "--out", str(out3), "--min-score", repr(score + 1e-9)]) == 0
    text = capsys.readouterr().out
    assert "rgbd-registration+refine" in text and "no confident pose found" in text
    assert json.loads((out3 / "poses.json").read_text())["poses"] == []


def test_predict_dataset_registration_csv_rows_are_right(rgbd, tmp_path):
    from partpose.cli.main import main
    from partpose.data.results import read_results_csv
    from partpose.eval.pose_error import add

    root, gts, part = rgbd
    out = tmp_path / "r.csv"
    assert main(["predict", "--dataset", str(root), "--out", str(out), "--method", "rgbd-registration"]) == 0
    rows = read_results_csv(out)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in rows] == [(0, 0, 1), (0, 1, 1)]
    for r, gt in zip(rows, gts):
        assert add(r.cam_from_obj.R, r.cam_from_obj.t, gt.R, gt.t, part.vertices.astype(np.float64)) < 5.0
        assert 0.3 < r.score <= 1 and r.time > 0


@pytest.mark.parametrize("method", ["rgb-keypoint", "rgb-dense"])
def test_predict_dataset_rgb_csv_rows(tiny_weights, tmp_path, method):
    """Untrained weights find (meaningless) instances whose poses miss the image: the rows must be valid BOP rows of
    the targets inside the working range -- here none -- and each image predicted alone returns the same poses
    and lists every refused hypothesis with its reason (the runner and --image agree)."""
    from partpose.cli.main import main
    from partpose.data.results import read_results_csv

    root, w, dw = tiny_weights
    args = ["--method", method, "--weights", str(w if method == "rgb-keypoint" else dw)]
    args += ["--detector-weights", str(w)] if method == "rgb-dense" else []
    out = tmp_path / "r.csv"
    assert main(["predict", "--dataset", str(root), "--out", str(out), *args]) == 0
    assert out.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    rows = read_results_csv(out)
    for r in rows:
        assert r.obj_id in (1, 2) and 0 <= r.score <= 1 and 100 <= r.cam_from_obj.t[2] <= 3000
        assert np.allclose(r.cam_from_obj.R @ r.cam_from_obj.R.T, np.eye(3), atol=1e-5)
    seen = 0
    for im_id in (0, 1):
        one = tmp_path / f"one{im_id}"
        img = root / "test" / "000000" / "rgb" / f"{im_id:06d}.png"
        assert main(["predict", "--image", str(img), "--camera", str(root / "camera.json"), "--out", str(one),
                     *args]) == 0
        doc = json.loads((one / "poses.json").read_text())
        mine = sorted((r.obj_id, round(r.score, 5)) for r in rows if r.im_id == im_id)
        assert sorted((p["obj_id"], round(p["score"], 5)) for p in doc["poses"]) == mine
        far = [d for d in doc["dropped"] if d["source"] == "working-range"]
        assert all("working range" in d["reason"] or "misses the image" in d["reason"] for d in far)
        seen += len(doc["poses"]) + len(far)
    assert seen > 0, "the fixture network (class head forced to object 1) found nothing"


def test_working_range_drops_far_and_outside_poses_with_reasons():
    """The gate every pipeline ends with: a pose 177 m away, one behind the camera and one projecting beside the
    image are refused with their reasons; a pose at 1 m in front of the camera, and one whose centre is just off
    the image but whose part reaches into it, pass."""
    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation, PoseEstimates
    from partpose.estimators.pipeline import WorkingRange
    from partpose.geometry.camera import Camera
    from partpose.geometry.pose import Pose

    cat = Catalog.from_dir(Path(__file__).resolve().parents[2] / "examples" / "lmo_mini" / "models")
    oid = cat.obj_ids[0]
    m = cat[oid]
    c_obj = m.bbox_corners.mean(axis=0)
    cam = Camera(np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]), 640, 480)
    obs = Observation(np.zeros((480, 640, 3), np.uint8), cam)

    def at(centre_cam):  # identity rotation, the model's box centre at ``centre_cam`` (mm)
        return Pose(np.eye(3), np.asarray(centre_cam, float) - c_obj)

    r_px_1m = 600.0 * 0.5 * m.diameter / 1000.0
    x_edge = (640 - 320 + 0.8 * r_px_1m) / 600.0 * 1000.0  # centre beyond the right border, sphere still inside
    x_out = (640 - 320 + 1.2 * r_px_1m) / 600.0 * 1000.0
    est = PoseEstimates()
    for p in (at([0, 0, 1000]), at([0, 0, 177000]), at([0, 0, -500]), at([x_out, 0, 1000]), at([x_edge, 0, 1000])):
        est.append(oid, p, 0.5, {"source": "test"})
    got = WorkingRange().apply(obs, cat, est)
    assert [round(float(p.t[0] + c_obj[0]), 3) for p in got.poses] == [0.0, round(x_edge, 3)]
    reasons = [h.extras["reason"] for h in got.dropped]
    assert len(reasons) == 3
    assert "177000 mm outside the working range 100-3000" in reasons[0] and "-500 mm" in reasons[1]
    assert "misses the image" in reasons[2]
    wide = WorkingRange(0, 1e6).apply(obs, cat, PoseEstimates([at([0, 0, 177000])], [oid], [0.5], [{}]))
    assert len(wide) == 1
    with pytest.raises(InputError, match="min < max"):
        WorkingRange(3000, 100)


def test_predict_bad_input_is_one_line_error(tmp_path, capsys):
    from partpose.cli.main import main

    assert main(["predict", "--image", str(tmp_path / "missing.png"), "--camera", "x.json", "--out",
                 str(tmp_path / "o")]) == 2
    assert "error" in capsys.readouterr().err
    img = tmp_path / "i.png"
    from partpose.data.io import write_image_atomic

    write_image_atomic(img, np.zeros((48, 64, 3), np.uint8))
    cam = tmp_path / "c.json"
    cam.write_text(json.dumps({"fx": 50, "fy": 50, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48}))
    assert main(["predict", "--method", "rgbd-registration", "--image", str(img), "--camera", str(cam),
                 "--out", str(tmp_path / "o")]) == 2
    assert "needs depth" in capsys.readouterr().err


@pytest.fixture
def verified_preset(monkeypatch):
    """``f(threshold)`` -> the name of a registered rgbd-registration+refine preset with cheap 200-view viewpoint
    models and that verifier threshold (None: the calibration's); the registry is restored after the test."""
    from partpose.estimators.presets import registry as pl
    from partpose.estimators.presets.factories import refined, rgbd_registration
    from partpose.estimators.refine.region import RefineConfig
    from partpose.estimators.verify.verifier import VerifyConfig
    from partpose.render.viewpoints import ViewpointConfig

    vp = ViewpointConfig(n_views=200)

    def make(threshold):
        name = f"test-verified-{threshold}"

        def factory(catalog, weights=None):
            return refined(rgbd_registration)(catalog, weights, refine=RefineConfig(viewpoints=vp),
                                              verify=VerifyConfig(viewpoints=vp, threshold=threshold))

        monkeypatch.setitem(pl._PRESETS, name, pl.Preset(name, factory, "test", needs_depth=True, needs_rgb=False))
        return name

    return make


def test_predict_with_a_verifier_gates_by_its_threshold(rgbd, tmp_path, capsys, verified_preset):
    """The default --min-score is the verifier's threshold; each pose is printed with its confidence; a threshold
    above every confidence leaves no pose ("no confident pose found"), and --min-score 0 lists it, not confident."""
    from partpose.cli.predict import Config, main
    from partpose.estimators.verify.verifier import PoseVerifier

    img = rgbd[0] / "test" / "000000" / "rgb" / "000000.png"
    thr = PoseVerifier().threshold
    assert main(Config(out=tmp_path / "a", method=verified_preset(None), image=img)) == 0
    doc = _check_doc(tmp_path / "a", "test-verified-None")
    assert doc["confidence_threshold"] == doc["min_score"] == thr
    assert len(doc["poses"]) == 1 and doc["poses"][0]["confident"] is True and doc["poses"][0]["score"] >= thr
    assert "verify" in doc["poses"][0]["extras"]
    text = capsys.readouterr().out
    assert "confidence" in text and " confident" in text and "no confident pose found" not in text
    name = verified_preset(1.01)  # no confidence reaches it
    assert main(Config(out=tmp_path / "b", method=name, image=img)) == 0
    assert json.loads((tmp_path / "b" / "poses.json").read_text())["poses"] == []
    assert "no confident pose found (1 poses below --min-score 1.01" in capsys.readouterr().out
    assert main(Config(out=tmp_path / "c", method=name, image=img, min_score=0.0)) == 0
    doc = json.loads((tmp_path / "c" / "poses.json").read_text())
    assert [p["confident"] for p in doc["poses"]] == [False] and doc["confidence_threshold"] == 1.01
    text = capsys.readouterr().out
    assert "not confident" in text and "no confident pose found" in text


def test_predict_rgb_only_ignores_the_depth_beside_the_image(rgbd, tmp_path, capsys):
    from partpose.cli.main import main

    img = rgbd[0] / "test" / "000000" / "rgb" / "000001.png"
    assert main(["predict", "--method", "rgbd-registration", "--rgb-only", "--image", str(img),
                 "--out", str(tmp_path / "a")]) == 2
    assert "needs depth" in capsys.readouterr().err
    assert main(["predict", "--rgb-only", "--depth", str(img), "--image", str(img), "--out", str(tmp_path / "b")]) == 2
    assert "contradict" in capsys.readouterr().err
