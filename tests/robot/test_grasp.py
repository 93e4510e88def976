import json
from pathlib import Path

import numpy as np
import pytest

from partpose.errors import InputError
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.robot.cell import Cell
from partpose.robot.collision import box, cylinder, separation
from partpose.robot.grasping import ObjectDetection, expand_grasps, plan_grasps

CELL = Path(__file__).resolve().parents[2] / "examples" / "cell.json"


@pytest.fixture(scope="module")
def cell():
    return Cell.from_json(CELL)


def _det(cell, obj_id, base_from_obj, score=0.9):
    return ObjectDetection(obj_id, score, cell.X.inverse() @ base_from_obj)


def _rz(deg, t):
    return Pose(axis_angle_to_rotmat(np.array([0, 0, np.radians(deg)])), t)


def test_separation_known_gaps():
    a = box([10, 10, 10])
    b = box([10, 10, 10], Pose(np.eye(3), [25, 0, 0]))
    assert separation(a, b) == pytest.approx(5.0)
    c = box([10, 10, 10], _rz(45, [10 + 10 * np.sqrt(2) + 3, 0, 0]))  # corner of c points at a's face
    assert separation(a, c) == pytest.approx(3.0)
    assert separation(a, box([10, 10, 10], Pose(np.eye(3), [15, 5, 0]))) < 0
    # a box moving down along -z onto another one collides only when swept far enough
    top = box([5, 5, 5], Pose(np.eye(3), [0, 0, 30]))
    assert separation(top.swept([0, 0, -10]), a) == pytest.approx(5.0)
    assert separation(top.swept([0, 0, -20]), a) < 0
    cyl = cylinder(5, 0, 10, Pose(np.eye(3), [0, 0, 12]))
    assert separation(cyl, a) == pytest.approx(2.0)


def test_chosen_grasp_equals_hand_computed_transform(cell):
    bfo = Pose(np.eye(3), [500.0, 0.0, 10.0])  # part 1 lying flat in the middle of the bin
    acc, rej = plan_grasps(cell, [_det(cell, 1, bfo)])
    best = acc[0]
    # suction from the top: best clearance (cup lip 20 mm above the floor), approach straight down
    expected = np.array([[1, 0, 0, 500], [0, -1, 0, 0], [0, 0, -1, 20], [0, 0, 0, 1]], float)
    assert best.gripper == "suction" and best.symmetry_index == 0
    np.testing.assert_allclose(best.base_from_gripper.matrix, expected, atol=1e-6)
    np.testing.assert_allclose(best.pre_grasp.t, [500, 0, 120], atol=1e-6)  # 100 mm back along the approach
    assert best.approach_angle_deg == pytest.approx(0.0, abs=1e-6)
    # the taught two-finger grasp: base_from_gripper = base_from_obj @ obj_from_grasp (seed 000 Eq. 8)
    tf = [c for c in acc if c.gripper == "two_finger" and c.symmetry_index == 0][0]
    G = Pose.from_matrix([0, 1, 0, 0, 1, 0, 0, 0, 0, 0, -1, -5, 0, 0, 0, 1])
    assert tf.base_from_gripper.allclose(bfo @ G, 1e-9, 1e-6)
    assert tf.clearance_mm == pytest.approx(5.0, abs=1e-6)  # finger tips 5 mm above the bin floor
    assert not rej


def test_grasp_hitting_a_neighbour_is_rejected(cell):
    target = Pose(np.eye(3), [500.0, 0.0, 10.0])
    # neighbour's box spans y in [25, 65]: the fingers (y in +-[25, 35]) would enter it
    near = Pose(np.eye(3), [500.0, 45.0, 10.0])
    acc, rej = plan_grasps(cell, [_det(cell, 1, target), _det(cell, 1, near)])
    rej0 = [c for c in rej if c.instance == 0]
    assert {c.gripper for c in rej0} == {"two_finger"} and len(rej0) == 2
    assert all("collision" in c.rejected and "part 1" in c.rejected for c in rej0)
    assert {c.gripper for c in acc if c.instance == 0} == {"suction"}
    # moved away, the same grasps are fine
    far = Pose(np.eye(3), [500.0, 110.0, 10.0])
    acc2, rej2 = plan_grasps(cell, [_det(cell, 1, target), _det(cell, 1, far)])
    assert not [c for c in rej2 if c.instance == 0]
    assert {c.gripper for c in acc2 if c.instance == 0} == {"two_finger", "suction"}


def test_bin_wall_and_approach_angle(cell):
    # part rotated 90 deg so that its finger axis is along base x, 28 mm from the +x wall: fingers hit the wall
    bfo = _rz(90, [500.0 + 200 - 28, 0.0, 10.0])
    acc, rej = plan_grasps(cell, [_det(cell, 1, bfo)])
    assert any(c.gripper == "two_finger" and "bin wall +x" in c.rejected for c in rej)
    # part on its side: top-down approach angle 90 deg > 75 -> rejected
    side = Pose(axis_angle_to_rotmat(np.array([np.pi / 2, 0, 0])), [500.0, 0.0, 30.0])
    acc, rej = plan_grasps(cell, [_det(cell, 1, side)])
    assert not acc and all("approach angle" in c.rejected for c in rej)


def test_symmetric_parts_get_equivalent_grasps(cell):
    bfo = _rz(20, [480.0, -30.0, 10.0])
    acc, _ = plan_grasps(cell, [_det(cell, 1, bfo)])
    tf = sorted([c for c in acc if c.gripper == "two_finger"], key=lambda c: c.symmetry_index)
    assert [c.symmetry_index for c in tf] == [0, 1]
    # the second is the first turned 180 deg about the part's z axis (through the part centre)
    flip = bfo @ Pose(np.diag([-1.0, -1.0, 1.0]), np.zeros(3)) @ bfo.inverse()
    assert tf[1].base_from_gripper.allclose(flip @ tf[0].base_from_gripper, 1e-9, 1e-6)
    # continuous symmetry (cylinder, 12 steps): 12 grasps, same TCP position, 30 deg apart about z
    cyl = Pose(np.eye(3), [520.0, 20.0, 0.0])
    acc, _ = plan_grasps(cell, [_det(cell, 2, cyl)])
    assert len(acc) == 12
    for c in acc:
        np.testing.assert_allclose(c.base_from_gripper.t, [520, 20, 40], atol=1e-6)
    yaw = sorted(np.degrees(np.arctan2(c.base_from_gripper.R[1, 0], c.base_from_gripper.R[0, 0])) % 360 for c in acc)
    assert np.allclose(np.diff(yaw), 30.0, atol=1e-6)
    np.testing.assert_allclose([c.base_from_gripper.R[:, 2] for c in acc], [[0, 0, -1]] * 12, atol=1e-9)
    # explicit expansion without symmetries keeps the taught grasp only
    assert len(expand_grasps([Pose.identity()], {})) == 1


def test_eye_in_hand_chain(cell):
    d = json.loads(CELL.read_text())
    X = Pose(axis_angle_to_rotmat(np.array([0.1, 0.2, 1.5])), [30.0, -50.0, 80.0])
    d["handeye"] = {"gripper_from_cam": X.to_list16()}
    c = Cell.from_dict(d, CELL.parent)
    capture = Pose(axis_angle_to_rotmat(np.array([np.pi, 0, 0])), [450.0, 20.0, 600.0])
    bfo = Pose(np.eye(3), [500.0, 0.0, 10.0])
    det = ObjectDetection(1, 1.0, (capture @ X).inverse() @ bfo)
    acc, _ = plan_grasps(c, [det], capture)
    np.testing.assert_allclose(acc[0].base_from_gripper.t, [500, 0, 20], atol=1e-6)
    with pytest.raises(InputError, match="robot pose at capture"):
        plan_grasps(c, [det])


def test_grasp_cli(tmp_path, cell):
    from partpose.cli.main import main

    bfo = Pose(np.eye(3), [500.0, 0.0, 10.0])
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps([{"obj_id": 1, "score": 0.8, "cam_from_obj": (cell.X.inverse() @ bfo).to_list16()}]))
    out = tmp_path / "grasps.json"
    assert main(["grasp", "--cell", str(CELL), "--poses", str(poses), "--out", str(out)]) == 0
    g = json.loads(out.read_text())["grasps"][0]
    np.testing.assert_allclose(np.reshape(g["base_from_gripper"], (4, 4))[:3, 3], [500, 0, 20], atol=1e-4)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"obj_id": 7, "score": 1, "cam_from_obj": Pose.identity().to_list16()}]))
    assert main(["grasp", "--cell", str(CELL), "--poses", str(bad), "--out", str(out)]) == 2
    bad.write_text(json.dumps([{"obj_id": 1, "cam_from_obj": [1, 2, 3]}]))
    assert main(["grasp", "--cell", str(CELL), "--poses", str(bad), "--out", str(out)]) == 2


def test_grasp_cli_refuses_poses_below_the_threshold(tmp_path, cell, capsys):
    """Threshold: the poses file's confidence_threshold (as predict writes it), else 0.5, else --min-score; a
    refused pose is listed with its reason and gets no grasp; none left -> "no confident pose found", exit 1."""
    from partpose.cli.main import main

    def pose(x):
        return (cell.X.inverse() @ Pose(np.eye(3), [x, 0.0, 10.0])).to_list16()

    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"confidence_threshold": 0.6, "poses": [
        {"obj_id": 1, "score": 0.8, "cam_from_obj": pose(500.0)},
        {"obj_id": 1, "score": 0.55, "cam_from_obj": pose(400.0)}]}))
    out = tmp_path / "grasps.json"
    assert main(["grasp", "--cell", str(CELL), "--poses", str(poses), "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["min_score"] == 0.6 and {g["instance"] for g in res["grasps"]} == {0}
    assert res["refused_poses"] == [{"index": 1, "obj_id": 1, "score": 0.55,
                                     "reason": "not confident: score 0.550 < min_score 0.6"}]
    assert "refused pose 1 (obj 1)" in capsys.readouterr().out
    # --min-score overrides the file: both planned, instance indexes the poses file
    assert main(["grasp", "--cell", str(CELL), "--poses", str(poses), "--out", str(out), "--min-score", "0.5"]) == 0
    res = json.loads(out.read_text())
    assert {g["instance"] for g in res["grasps"]} == {0, 1} and res["refused_poses"] == []
    x1 = [g for g in res["grasps"] if g["instance"] == 1][0]
    np.testing.assert_allclose(np.reshape(x1["base_from_gripper"], (4, 4))[0, 3], 400.0, atol=1e-4)
    # a plain list has no threshold: 0.5
    low = tmp_path / "low.json"
    low.write_text(json.dumps([{"obj_id": 1, "score": 0.3, "cam_from_obj": pose(500.0)}]))
    capsys.readouterr()
    assert main(["grasp", "--cell", str(CELL), "--poses", str(low), "--out", str(out)]) == 1
    assert "no confident pose found: all 1 poses score below 0.5 (the default)" in capsys.readouterr().out
    assert json.loads(out.read_text())["grasps"] == []
