"""VSD and AR against bop_toolkit's numbers on the real depth frame of examples/lmo_mini (scene 2, image 3).

``vsd_bop_toolkit.json`` holds the result files (one estimate per part, perturbed) and bop_toolkit's per-target VSD
(every tau) and AR of each, with the command that computed them (``benchmarks/bench_eval.py --fixture``).
"""

import json
from pathlib import Path

import numpy as np
import pytest

from partpose.data.catalog import ObjectModel
from partpose.errors import InputError
from partpose.eval import pose_error as pe
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose

pytest.importorskip("moderngl")

REPO = Path(__file__).resolve().parents[2]
MINI = REPO / "examples" / "lmo_mini"
FIXTURE = json.loads((Path(__file__).parent / "vsd_bop_toolkit.json").read_text())
#: bop_toolkit reads its depth renders back from a 24-bit z-buffer (partpose: float32 z), a few um apart: a
#: handful of pixels of a target can fall on the other side of a tau. The masks themselves are identical.
VSD_TOL = 1e-3


def _renderer(w, h):
    from partpose.render import Renderer

    try:
        r = Renderer(w, h)
        r._context()
    except InputError as e:  # no EGL here
        pytest.skip(str(e))
    return r


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    """examples/lmo_mini with the fixture's targets (image 3 only) as ``targets.json``."""
    root = tmp_path_factory.mktemp("bop") / "lmo"
    root.mkdir()
    for name in ("models_eval", "test", "camera.json"):
        (root / name).symlink_to(MINI / name)
    (root / "targets.json").write_text(json.dumps(FIXTURE["targets"]))
    return root


@pytest.fixture(scope="module")
def evaluated(mini, tmp_path_factory):
    """csv name -> (EvalResult with the bop_toolkit convention, one with the geometric one)."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import read_results_csv
    from partpose.eval.bop19 import EvalOptions, evaluate

    _renderer(64, 48).release()
    ds = BopDataset(mini)
    cat = Catalog.from_dir(ds.models_eval_dir)
    out = {}
    for name, f in FIXTURE["files"].items():
        csv = tmp_path_factory.mktemp("csv") / name
        csv.write_text(f["csv"])
        res = [evaluate(ds, read_results_csv(csv), cat, EvalOptions(targets_name="targets.json", visib_gt_min=-1,
                                                                     vsd_pixel_convention=c))
               for c in ("bop_toolkit", "geometric")]
        out[name] = res
    return out


def _vsd(res) -> dict:
    return {(r["im_id"], r["obj_id"]): r["errors"]["vsd"] for r in res.records if r["errors"]}


def test_fixture_spans_the_thresholds():
    """The fixture means something: GT (all 0), and perturbations whose VSD lie between the thresholds."""
    files = FIXTURE["files"].values()
    assert len(files) >= 4 and {f["level"] for f in files} >= {0}
    ars = sorted(f["bop_toolkit"]["scores"]["ar_vsd"] for f in files)
    assert ars[-1] == 1.0 and 0.0 < ars[0] < 0.6 and len(set(ars)) == len(ars)
    assert all(len(f["bop_toolkit"]["vsd"]) == 8 for f in files)


def test_ar_equals_bop_toolkit(evaluated):
    for name, f in FIXTURE["files"].items():
        s = evaluated[name][0].scores
        for k, v in f["bop_toolkit"]["scores"].items():
            assert s[k] == pytest.approx(v, abs=1e-6), (name, k)


def test_per_target_vsd_close_to_bop_toolkit(evaluated):
    n = 0
    for name, f in FIXTURE["files"].items():
        ours = _vsd(evaluated[name][0])
        for e in f["bop_toolkit"]["vsd"]:
            mine = ours[(e["im_id"], e["obj_id"])]
            assert len(mine) == len(e["vsd"]) == 10
            assert np.max(np.abs(np.subtract(mine, e["vsd"]))) <= VSD_TOL, (name, e["obj_id"], mine, e["vsd"])
            n += 1
    assert n == 8 * len(FIXTURE["files"])


def test_geometric_convention_is_measurably_off(evaluated):
    """The old convention (pixel (u, v) at (u, v)) misses bop_toolkit's per-target VSD by far more."""
    worst_geo, worst_bop = 0.0, 0.0
    for name, f in FIXTURE["files"].items():
        bop, geo = _vsd(evaluated[name][0]), _vsd(evaluated[name][1])
        for e in f["bop_toolkit"]["vsd"]:
            k = (e["im_id"], e["obj_id"])
            worst_bop = max(worst_bop, float(np.max(np.abs(np.subtract(bop[k], e["vsd"])))))
            worst_geo = max(worst_geo, float(np.max(np.abs(np.subtract(geo[k], e["vsd"])))))
    assert worst_geo > 5 * worst_bop and worst_geo > 5e-3


def test_box_renders_equal_full_renders(mini):
    """bop19's VSD renders only the object's pixel box: the same errors as full-image vsd() on the fixture."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import read_results_csv

    ds = BopDataset(mini)
    depth, cam = ds.depth(2, 3), ds.camera(2, 3)
    cat = Catalog.from_dir(ds.models_eval_dir)
    r = _renderer(cam.width, cam.height)
    name = max(FIXTURE["files"], key=lambda n: FIXTURE["files"][n]["level"])
    csv = mini.parent / name
    csv.write_text(FIXTURE["files"][name]["csv"])
    taus = list(np.arange(0.05, 0.51, 0.05))
    n = 0
    for est in read_results_csv(csv):
        g = next(g for g in ds.gt(2, 3) if g.obj_id == est.obj_id).cam_from_obj
        m = cat[est.obj_id]
        if not r.has_model(est.obj_id):
            r.add_model(m, key=est.obj_id)
        d, P = cat.info(est.obj_id)["diameter"], est.cam_from_obj
        full = pe.vsd(P.R, P.t, g.R, g.t, depth, cam.K, 15, taus, True, d, r, est.obj_id)
        corners = pe.box_corners(m.vertices)
        parts = [(b, pe.render_depth_box(r, est.obj_id, Q.R, Q.t, cam.K, b))
                 for Q in (P, g) for b in [pe.render_box(corners, Q.R, Q.t, cam.K, cam.width, cam.height)]]
        boxed = pe.vsd_from_boxes(parts[0], parts[1], depth, cam.K, 15, taus, True, d)
        assert boxed == pytest.approx(full, abs=1e-12)
        n += 1
    assert n == 8
    r.release()


def test_pixel_conventions_on_a_square():
    """A 100 mm square at z = 1000 mm, f = 500 px, cx = cy = 320.2 / 240.2: its edges project to u = 295.2 and
    345.2 (v = 215.2, 265.2). The geometric convention covers the pixel centres u = 296..345, bop_toolkit's
    (pixel u at u + 0.5) u = 295..344."""
    v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], np.float32)
    quad = ObjectModel(1, v, np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.tile(np.float32([0, 0, 1]), (4, 1)))
    K = np.array([[500.0, 0, 320.2], [0, 500.0, 240.2], [0, 0, 1]])
    r = _renderer(640, 480)
    r.add_model(quad, key=1)
    pose = Pose(np.eye(3), [0, 0, 1000.0])
    cols, rows = {}, {}
    for conv in pe.PIXEL_CONVENTIONS:
        m = pe._render_depth(r, 1, pose.R, pose.t, K, 480, 640, conv) > 0
        us, vs = np.nonzero(m.any(axis=0))[0], np.nonzero(m.any(axis=1))[0]
        cols[conv], rows[conv] = (us[0], us[-1]), (vs[0], vs[-1])
        assert m.sum() == 50 * 50
    assert cols["geometric"] == (296, 345) and rows["geometric"] == (216, 265)
    assert cols["bop_toolkit"] == (295, 344) and rows["bop_toolkit"] == (215, 264)
    # the box of the projected corners holds every rendered pixel, in both conventions
    box = pe.render_box(pe.box_corners(v), pose.R, pose.t, K, 640, 480)
    assert box[0] <= 295 and box[2] >= 346
    cam = pe.vsd_camera(K, 640, 480)
    assert isinstance(cam, Camera) and cam.K[0, 2] == pytest.approx(319.7) and cam.K[1, 2] == pytest.approx(239.7)
    with pytest.raises(ValueError):
        pe.vsd_camera(K, 640, 480, "centre")
    r.release()


def test_options_checked_and_bop_toolkit_gt_validity(mini):
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.eval.bop19 import EvalOptions, _valid_gts, evaluate

    ds = BopDataset(mini)
    with pytest.raises(InputError, match="pixel convention"):
        evaluate(ds, [], Catalog.from_dir(ds.models_eval_dir), EvalOptions(vsd_pixel_convention="centre"))
    visib = [0.05, 0.9, 0.3, 0.02]
    assert _valid_gts(visib, 0.1, 2).tolist() == [False, True, True, False]
    # bop_toolkit's visib_gt_min = -1: the inst_count most visible, however little they show
    assert _valid_gts(visib, -1, 3).tolist() == [True, True, True, False]
    assert _valid_gts(visib, -1, 0).tolist() == [False] * 4
