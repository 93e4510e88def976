"""A tiny synthetic BOP dataset (two cubes, three images, no depth) for the protocol tests."""

import json
from pathlib import Path

import numpy as np

from partpose.data.bop import BopSceneWriter
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat

K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
FLIP_Z = np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()  # 180 deg about z: a box's symmetry


def box_mesh(sx, sy, sz):
    import trimesh

    return trimesh.creation.box(extents=(sx, sy, sz))


def gt_poses():
    """image id -> [(obj_id, cam_from_obj, visib_fract)]."""
    R1 = axis_angle_to_rotmat(np.array([0.3, -0.2, 0.1]))
    R2 = axis_angle_to_rotmat(np.array([-0.1, 0.5, 0.2]))
    return {
        1: [(1, Pose(R1, [-40.0, 10.0, 700.0]), 0.9), (2, Pose(R2, [60.0, -20.0, 800.0]), 0.8)],
        2: [(1, Pose(R2, [30.0, 30.0, 650.0]), 0.95), (1, Pose(R1, [-80.0, 0.0, 750.0]), 0.05)],
        3: [(2, Pose(R1, [0.0, 0.0, 900.0]), 0.5)],
    }


def make_dataset(root: Path, width=640, height=480, units_scale=1.0) -> Path:
    """Write the dataset; ``units_scale`` = 0.001 writes the meshes in metres (a unit mistake)."""
    root = Path(root)
    for sub in ("models", "test"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    infos = {}
    for oid, ext in ((1, (60.0, 40.0, 30.0)), (2, (50.0, 50.0, 80.0))):
        m = box_mesh(*ext)
        m.apply_scale(units_scale)
        m.export(root / "models" / f"obj_{oid:06d}.ply")
        e = np.array(ext)
        info = {"diameter": float(np.linalg.norm(e))}
        info.update({f"min_{a}": float(-e[i] / 2) for i, a in enumerate("xyz")})
        info.update({f"size_{a}": float(e[i]) for i, a in enumerate("xyz")})
        if oid == 2:
            info["symmetries_discrete"] = [FLIP_Z]
        infos[str(oid)] = info
    (root / "models" / "models_info.json").write_text(json.dumps(infos))
    (root / "camera.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                                  "width": width, "height": height, "depth_scale": 1.0}))
    w = BopSceneWriter(root / "test", 1)
    targets = []
    for im, insts in gt_poses().items():
        info = [{"visib_fract": v, "px_count_visib": 100} for _, _, v in insts]
        w.add_image(im, Camera(K, width, height), [(o, p) for o, p, _ in insts], info)
        counts = {}
        for o, _, v in insts:
            if v >= 0.1:
                counts[o] = counts.get(o, 0) + 1
        targets += [{"scene_id": 1, "im_id": im, "obj_id": o, "inst_count": c} for o, c in sorted(counts.items())]
    w.flush()
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    return root
