"""``partpose refine``: a BOP results CSV of GT poses perturbed by 5 deg / 5 mm / 1 % on rendered RGB-D images of an
LM-O part comes back closer to the GT (ADD), one row per input row, confidence as score, time added; bad rows name
the file and line and leave no output."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from partpose.data.results import PoseResult, read_results_csv, write_results_csv
from partpose.eval.pose_error import add

OBJ = 5  # LM-O "can": no symmetry, ~200 mm
VIEWS = "200"  # a cheap viewpoint model (~3 s to build) instead of the refiner's 2000 views
HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def _render_dataset(root: Path, lmo_root: Path, n_images: int = 2, seed: int = 0):
    """A BOP test split of ``n_images`` 320x240 RGB-D renders of obj 5 at ~700 mm on a blurred-noise background
    (depth: the part in front of a plane at 900 mm) -> GT poses."""
    import cv2

    from partpose.data.bop import BopSceneWriter
    from partpose.data.catalog import Catalog
    from partpose.data.io import write_depth_atomic, write_image_atomic, write_json_atomic
    from partpose.geometry.camera import Camera
    from partpose.geometry.pose import Pose
    from partpose.render import Renderer

    (root / "models").mkdir(parents=True)
    shutil.copy(lmo_root / "models" / f"obj_{OBJ:06d}.ply", root / "models")
    info = json.loads((lmo_root / "models" / "models_info.json").read_text())[str(OBJ)]
    write_json_atomic(root / "models" / "models_info.json", {str(OBJ): info})
    model = Catalog.from_dir(root / "models")[OBJ]
    cam = Camera(np.array([[286.2, 0, 159.5], [0, 286.8, 119.5], [0, 0, 1]]), 320, 240)
    r = Renderer(320, 240)
    r.add_model(model)
    rng = np.random.default_rng(seed)
    centre = (model.vertices.max(0) + model.vertices.min(0)) / 2
    w = BopSceneWriter(root / "test", 1)
    for d in ("rgb", "depth"):
        (w.dir / d).mkdir(parents=True)
    gts = []
    for im in range(n_images):
        axis = rng.normal(size=3)
        R = cv2.Rodrigues(axis * 1.2 / np.linalg.norm(axis))[0]
        gt = Pose(R, np.array([rng.uniform(-20, 20), rng.uniform(-15, 15), 700.0]) - R @ centre)
        bg = cv2.GaussianBlur(np.clip(rng.normal(110, 25, (240, 320, 3)), 0, 255).astype(np.uint8), (0, 0), 3)
        out = r.render([(OBJ, gt)], cam, depth=True, masks=False, background=bg)
        depth = np.where(out.depth > 0, out.depth, 900.0).astype(np.float32)
        write_image_atomic(w.dir / "rgb" / f"{im:06d}.png", out.rgb)
        write_depth_atomic(w.dir / "depth" / f"{im:06d}.png", depth, 0.1)
        w.add_image(im, cam, [(OBJ, gt)], depth_scale=0.1)
        gts.append(gt)
    w.flush()
    write_json_atomic(root / "camera.json", cam.to_dict())
    r.release()
    return gts, model, centre.astype(np.float64)


def perturb(pose, centre, deg: float, shift_mm: float, along_frac: float, rng):
    """``pose`` turned by ``deg`` about a random axis through the model ``centre`` (object frame, mm), its centre
    shifted ``shift_mm`` perpendicular to the viewing ray and ``along_frac`` x the distance along it (the issue's
    convergence-basin protocol)."""
    import cv2

    from partpose.geometry.pose import Pose

    axis = rng.normal(size=3)
    dR = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))[0]
    c = pose.apply(centre[None])[0]
    ray = c / np.linalg.norm(c)
    perp = np.cross(ray, rng.normal(size=3))
    c_new = c + shift_mm * perp / np.linalg.norm(perp) + rng.choice([-1.0, 1.0]) * along_frac * np.linalg.norm(c) * ray
    R = dR @ pose.R
    return Pose(R, c_new - R @ centre)


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory, lmo_root):
    """(dataset root, input CSV, GT poses, model vertices (N, 3) mm, input rows)."""
    root = tmp_path_factory.mktemp("refine_ds")
    gts, model, centre = _render_dataset(root, lmo_root)
    rng = np.random.default_rng(1)
    rows = [PoseResult(1, im, OBJ, 0.4, perturb(gt, centre, 5, 5, 0.01, rng), 0.25) for im, gt in enumerate(gts)]
    write_results_csv(root / "in.csv", rows)
    return root, root / "in.csv", gts, model.vertices.astype(np.float64), rows


def _add(p, gt, pts) -> float:
    return float(add(p.R, p.t, gt.R, gt.t, pts))


def test_refine_brings_perturbed_poses_closer(perturbed, tmp_path, capsys):
    from partpose.cli.main import main

    root, csv_in, gts, pts, rows = perturbed
    before = [_add(r.cam_from_obj, gts[r.im_id], pts) for r in rows]
    assert min(before) > 6.0  # 5 deg + 5 mm + 7 mm along the ray: ~8-10 mm ADD
    out = tmp_path / "out.csv"
    assert main(["refine", "--dataset", str(root), "--poses", str(csv_in), "--out", str(out), "--views", VIEWS]) == 0
    res = read_results_csv(out)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in res] == [(1, 0, OBJ), (1, 1, OBJ)]
    after = [_add(r.cam_from_obj, gts[r.im_id], pts) for r in res]
    # measured (200 views, RGB + depth): 10.1 -> 2.1 and 11.0 -> 1.0 mm (0.3-2.1 mm on 8 such images)
    assert all(a < 3.5 and a < b / 3 for a, b in zip(after, before)), (before, after)
    for r in res:
        assert 0.0 <= r.score <= 1.0 and r.score != 0.4  # the verifier's confidence, not the input score
        assert r.time > 0.25  # input time + the image's refine/verify time
    text = capsys.readouterr().out
    assert "2 estimates in, 2 out, 0 dropped" in text and "ms per image" in text and "confident" in text


def test_refine_without_verifier_keeps_the_input_scores(perturbed, tmp_path):
    from partpose.cli.main import main

    root, csv_in, gts, pts, rows = perturbed
    out = tmp_path / "out.csv"
    assert main(["refine", "--dataset", str(root), "--poses", str(csv_in), "--out", str(out), "--views", VIEWS,
                 "--no-verify"]) == 0
    res = read_results_csv(out)
    assert [r.score for r in res] == [0.4, 0.4]
    assert max(_add(r.cam_from_obj, gts[r.im_id], pts) for r in res) < 3.5


def test_refine_drops_a_pose_outside_the_working_range_with_its_reason(perturbed, tmp_path, capsys):
    from partpose.cli.refine import Config, run
    from partpose.geometry.pose import Pose

    root, _, gts, _, rows = perturbed
    far = PoseResult(1, 0, OBJ, 0.9, Pose(gts[0].R, gts[0].t * 200.0), 0.1)  # ~140 m away: outside 0.1-3 m
    write_results_csv(tmp_path / "in.csv", [rows[0], far])
    out_rows, s = run(Config(root, tmp_path / "in.csv", tmp_path / "out.csv", views=int(VIEWS)))
    assert s.n_in == 2 and s.n_out == 1 and len(out_rows) == 1
    assert list(s.dropped.items()) == [("outside the working range 100-3000 mm", 1)]


GOOD = "1,0,5,0.5,1 0 0 0 1 0 0 0 1,0 0 700,0.1"


@pytest.mark.parametrize("bad,what", [
    ("1,0,5,0.5,1 0 0 0 1 0 0 0 1,0 0 700", "expected 7 columns"),
    ("1,0,5,high,1 0 0 0 1 0 0 0 1,0 0 700,0.1", "not a number"),
    ("1,0,5,0.5,2 0 0 0 1 0 0 0 1,0 0 700,0.1", "R is not a rotation"),
    ("1,0,5,0.5,1 0 0 0 1 0 0 0 -1,0 0 700,0.1", "R is not a rotation"),
    ("1,0,7,0.5,1 0 0 0 1 0 0 0 1,0 0 700,0.1", "obj_id 7 is not in the models"),
    ("1,9,5,0.5,1 0 0 0 1 0 0 0 1,0 0 700,0.1", "image 9 is not in scene 1"),
    ("4,0,5,0.5,1 0 0 0 1 0 0 0 1,0 0 700,0.1", "scene 4 is not in"),
])
def test_bad_rows_name_the_file_and_line_and_write_nothing(perturbed, tmp_path, capsys, bad, what):
    from partpose.cli.main import main

    root = perturbed[0]
    csv_in = tmp_path / "bad.csv"
    csv_in.write_text(f"{HEADER}\n{GOOD}\n\n{bad}\n{GOOD}\n")  # the bad row is on line 4 (after a blank line)
    out = tmp_path / "out.csv"
    assert main(["refine", "--dataset", str(root), "--poses", str(csv_in), "--out", str(out), "--views", VIEWS]) == 2
    err = capsys.readouterr().err
    assert f"{csv_in}:4: " in err and what in err, err
    assert not out.exists() and not list(tmp_path.glob(".*out*"))


def test_refine_refuses_overwriting_its_input(perturbed, capsys):
    from partpose.cli.main import main

    root, csv_in = perturbed[:2]
    before = csv_in.read_text()
    assert main(["refine", "--dataset", str(root), "--poses", str(csv_in), "--out", str(csv_in)]) == 2
    assert "must differ from --poses" in capsys.readouterr().err and csv_in.read_text() == before
