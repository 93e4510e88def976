"""The cell around the bundled LM-O frame (``examples/lmo_mini/cell.json``, ``scripts/make_lmo_cell.py``): the
table plane fitted to the frame's depth, taught grasps, and grasps planned only for confident poses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from partpose.data.bop import BopDataset
from partpose.data.catalog import Catalog
from partpose.geometry.pose import Pose
from partpose.robot.cell import Cell
from partpose.robot.grasping import ObjectDetection, expand_grasps
from partpose.robot.plan import plan_confident

REPO = Path(__file__).resolve().parents[2]
MINI = REPO / "examples" / "lmo_mini"
CELL = MINI / "cell.json"


@pytest.fixture(scope="module")
def cell():
    return Cell.from_json(CELL)


@pytest.fixture(scope="module")
def gt():
    return BopDataset(MINI, "test").gt(2, 3)


def test_the_saved_cell_is_what_the_script_writes(tmp_path):
    """Rerunning scripts/make_lmo_cell.py reproduces examples/lmo_mini/cell.json exactly (fit and teaching are
    deterministic)."""
    out = tmp_path / "cell.json"
    subprocess.run([sys.executable, str(REPO / "scripts" / "make_lmo_cell.py"), "--out", str(out)], check=True,
                   cwd=REPO, capture_output=True, env={"PYTHONPATH": str(REPO / "src"), "PATH": "/usr/bin:/bin"})
    assert json.loads(out.read_text()) == json.loads(CELL.read_text())


def test_fitted_table_carries_the_parts(cell, gt):
    """In the base frame the table is z = 0: every ground-truth part's lowest model point lies within 15 mm of
    it (the real parts stand on the table) and its highest point well above; the camera looks down at them."""
    cat = Catalog.from_dir(MINI / "models")
    base_from_cam = cell.base_from_cam()
    for g in gt:
        z = (base_from_cam @ g.cam_from_obj).apply(cat[g.obj_id].vertices)[:, 2]
        assert abs(z.min()) < 15.0 and z.max() > 55.0, (g.obj_id, z.min(), z.max())
    assert base_from_cam.t[2] > 500 and base_from_cam.R[:, 2] @ [0, 0, 1] < -0.8  # camera above, looking down
    fit = json.loads(CELL.read_text())["table_fit"]
    assert fit["rms_mm"] < 4.0 and fit["inlier_fraction"] > 0.2


def test_every_part_has_suction_and_two_finger_grasps_expanded_over_its_symmetries(cell):
    for oid, part in cell.parts.items():
        kinds = {g.gripper for g in part.grasps}
        assert kinds == {"suction", "two_finger"}, (oid, kinds)
        for g in part.grasps:  # TCP z = the approach, a proper rotation
            assert np.allclose(g.approach, [0, 0, 1]) and np.linalg.det(g.obj_from_grasp.R) == pytest.approx(1)
    glue = cell.parts[11]  # one discrete symmetry (a half turn): every taught grasp appears twice
    assert glue.symmetry_info.get("symmetries_discrete")
    assert len(expand_grasps([g.obj_from_grasp for g in glue.grasps], glue.symmetry_info)) == 2 * len(glue.grasps)


def test_suction_grasps_sit_on_the_model_surface(cell):
    """Each taught suction TCP lies on the CAD surface (within 1 mm of a vertex-dense mesh) and its approach
    points into the part (the surface normal there is opposite to TCP z)."""
    import open3d as o3d

    cat = Catalog.from_dir(MINI / "models")
    for oid, part in cell.parts.items():
        m = cat[oid]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
        for g in (g for g in part.grasps if g.gripper == "suction"):
            p, z = g.obj_from_grasp.t, g.obj_from_grasp.R[:, 2]
            d = scene.compute_distance(o3d.core.Tensor(p[None].astype(np.float32))).numpy()[0]
            assert d < 1.0, (oid, d)
            ray = np.hstack([p - 5 * z, z]).astype(np.float32)[None]  # from 5 mm outside, along the approach
            assert scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0] == pytest.approx(5.0, abs=1.0)


def test_ground_truth_poses_give_collision_free_grasps_and_never_one_for_a_non_confident_pose(cell, gt):
    """All 8 parts at their true poses, the ape (obj 1) not confident: >= 4 collision-free grasps, none for the
    ape, which is refused with the reason, and is no obstacle either (only confident poses are)."""
    dets = [ObjectDetection(g.obj_id, 0.2 if g.obj_id == 1 else 0.9, g.cam_from_obj) for g in gt]
    plan = plan_confident(cell, dets, 0.5)
    assert len(plan.accepted) >= 4 and len({c.obj_id for c in plan.accepted}) >= 4
    assert all(c.obj_id != 1 for c in plan.accepted + plan.rejected)
    assert [r["obj_id"] for r in plan.refused] == [1] and "not confident" in plan.refused[0]["reason"]
    assert all(c.clearance_mm >= cell.planning.min_clearance_mm for c in plan.accepted)
    ape = next(d for d in dets if d.obj_id == 1)
    assert all("obj 1)" not in c.nearest for c in plan.accepted + plan.rejected)
    # a part moved into the best grasp's gripper path makes that grasp collide
    best = plan.accepted[0]
    cam_from_tcp = cell.base_from_cam().inverse() @ best.base_from_gripper
    blocker = ObjectDetection(1, 0.9, Pose(ape.cam_from_obj.R, cam_from_tcp.apply([[0, 0, -60.0]])[0]))
    again = plan_confident(cell, [*dets, blocker], 0.5)
    same = [c for c in again.accepted if (c.instance, c.grasp_index, c.symmetry_index) ==
            (best.instance, best.grasp_index, best.symmetry_index)]
    assert same == []


def test_grasps_are_drawn_on_the_overlay(cell, gt):
    from partpose.robot.draw import BEST, draw_grasps

    dets = [ObjectDetection(g.obj_id, 0.9, g.cam_from_obj) for g in gt]
    plan = plan_confident(cell, dets, 0.5)
    img = np.zeros((480, 640, 3), np.uint8)
    out = draw_grasps(img, plan.accepted, cell, cell.base_from_cam().inverse(), cell.camera)
    yellow = np.all(out == BEST, axis=2)
    assert yellow.sum() > 200 and img.sum() == 0  # drawn on a copy
    from partpose.geometry.camera import project_points

    for c in plan.best_per_instance().values():  # an outline/arrow around every best grasp's TCP
        uv = project_points(np.zeros((1, 3)), cell.base_from_cam().inverse() @ c.base_from_gripper, cell.camera)[0]
        u, v = int(round(uv[0])), int(round(uv[1]))
        assert yellow[max(v - 6, 0): v + 7, max(u - 6, 0): u + 7].any(), c.obj_id
