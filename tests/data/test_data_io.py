"""Data I/O: BOP round trip, results CSV round trip and errors, catalog models_info vs the shipped file."""

import json

import numpy as np
import pytest

from partpose.data.bop import BopDataset, BopSceneWriter
from partpose.data.catalog import Catalog, compute_model_info
from partpose.data.io import write_depth_atomic
from partpose.data.results import PoseResult, read_results_csv, write_results_csv
from partpose.errors import FormatError, InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])


def _pose(seed):
    rng = np.random.default_rng(seed)
    return Pose(axis_angle_to_rotmat(rng.normal(size=3)), rng.uniform(-100, 100, 3) + [0, 0, 900])


def test_bop_round_trip(tmp_path):
    root = tmp_path / "ds"
    (root / "test").mkdir(parents=True)
    (root / "camera.json").write_text(json.dumps({"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0,
                                                  "width": 640, "height": 480}))
    w = BopSceneWriter(root / "test", 7)
    insts = {3: [(1, _pose(1)), (5, _pose(2))], 10: [(5, _pose(3))]}
    for im, ins in insts.items():
        w.add_image(im, Camera(K, 640, 480), ins, [{"visib_fract": 0.5}] * len(ins), depth_scale=0.1)
    w.flush()
    depth = np.zeros((480, 640), np.float32)
    depth[100:200, 50:60] = 812.3
    write_depth_atomic(root / "test" / "000007" / "depth" / "000003.png", depth, 0.1)

    ds = BopDataset(root)
    assert ds.scene_ids() == [7]
    assert ds.image_ids(7) == [3, 10]
    cam = ds.camera(7, 3)
    np.testing.assert_allclose(cam.K, K)
    assert (cam.width, cam.height) == (640, 480)
    for im, ins in insts.items():
        gts = ds.gt(7, im)
        assert [g.obj_id for g in gts] == [o for o, _ in ins]
        for g, (_, p) in zip(gts, ins, strict=True):
            assert g.cam_from_obj.allclose(p, 1e-9, 1e-9)
            assert g.info["visib_fract"] == 0.5
    d = ds.depth(7, 3)
    assert d[150, 55] == pytest.approx(812.3, abs=0.05) and d[0, 0] == 0
    assert ds.depth(7, 10) is None and not ds.has_depth(7, 10)
    # without a targets file every annotated (image, object) is a target
    assert [(t.im_id, t.obj_id, t.inst_count) for t in ds.targets()] == [(3, 1, 1), (3, 5, 1), (10, 5, 1)]
    # resume: a new writer keeps what was flushed
    w2 = BopSceneWriter(root / "test", 7)
    w2.add_image(11, Camera(K, 640, 480), [(1, _pose(4))])
    w2.flush()
    assert BopDataset(root).image_ids(7) == [3, 10, 11]


def test_results_csv_round_trip(tmp_path):
    rs = [PoseResult(2, i, 1 + i % 3, 0.5 + 0.01 * i, _pose(i), 0.123) for i in range(10)]
    p = tmp_path / "r.csv"
    write_results_csv(p, rs)
    back = read_results_csv(p)
    assert len(back) == 10
    for a, b in zip(rs, back, strict=True):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert a.score == pytest.approx(b.score, abs=1e-6)
        assert a.cam_from_obj.allclose(b.cam_from_obj, atol_R=1e-8, atol_t=1e-6)
        assert b.time == pytest.approx(0.123)
    assert not list(tmp_path.glob(".*"))


@pytest.mark.parametrize("bad,what", [
    ("2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 700", "7 columns"),
    ("2,3,1,1.0,1 0 0 0 1 0 0 0,0 0 700,0.1", "9 numbers"),
    ("2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0,0.1", "3 numbers"),
    ("2,x,1,1.0,1 0 0 0 1 0 0 0 1,0 0 700,0.1", "not a number"),
    ("2,3,1,nan,1 0 0 0 1 0 0 0 1,0 0 700,0.1", "NaN"),
    ("2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 inf 700,0.1", "NaN"),
])
def test_malformed_row_reports_path_and_line(tmp_path, bad, what):
    p = tmp_path / "r.csv"
    good = "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 700,0.1"
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + good + "\n" + bad + "\n")
    with pytest.raises(FormatError) as e:
        read_results_csv(p)
    assert str(e.value).startswith(f"{p}:3:")
    assert what in str(e.value)
    assert e.value.line == 3


def test_bad_header_and_missing(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("a,b,c\n")
    with pytest.raises(FormatError, match=":1:"):
        read_results_csv(p)
    with pytest.raises(InputError, match="not found"):
        read_results_csv(tmp_path / "nope.csv")


def test_catalog_info_matches_shipped_models_info(lmo_root):
    shipped = json.loads((lmo_root / "models" / "models_info.json").read_text())
    # the eval meshes (fast, resampled): diameter within 0.5 %, extents within 1.5 % of the shipped models_info
    cat = Catalog.from_dir(lmo_root / "models_eval")
    assert cat.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    for oid in cat.obj_ids:
        info = compute_model_info(cat[oid].vertices)
        ref = shipped[str(oid)]
        assert info["diameter"] == pytest.approx(ref["diameter"], rel=0.005), oid
        for a in "xyz":
            assert info[f"size_{a}"] == pytest.approx(ref[f"size_{a}"], rel=0.015), (oid, a)
    # two full-resolution models (the ones models_info.json was computed from): same to 0.01 %
    full = Catalog.from_dir(lmo_root / "models")
    for oid in (1, 11):
        info = compute_model_info(full[oid].vertices)
        assert info["diameter"] == pytest.approx(shipped[str(oid)]["diameter"], rel=1e-4)
    # symmetries come through from models_info.json
    assert cat[10].symmetric and cat[11].symmetric and not cat[1].symmetric
