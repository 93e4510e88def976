"""A tiny BOP-format dataset for tests: coloured boxes drawn with OpenCV (painter's algorithm) at known poses.

No renderer needed. Layout matches ``partpose synth``: ``ROOT/models/obj_*.ply`` + ``models_info.json``,
``ROOT/<split>/000000/{rgb,mask_visib}`` and the three scene JSON files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose


def _box_mesh(size):
    import trimesh

    return trimesh.creation.box(extents=size)


def make_fixture(root, n_images: int = 4, width: int = 160, height: int = 128, obj_sizes=None,
                 split: str = "train_synth", seed: int = 0, scene_id: int = 0, with_targets: bool = False) -> Path:
    """Write the fixture under ``root`` and return it. Objects: boxes of ``obj_sizes`` (mm) with ids 1, 2, ..."""
    import cv2

    from partpose.data.bop import BopSceneWriter
    from partpose.data.catalog import compute_model_info
    from partpose.data.io import write_image_atomic, write_json_atomic
    from partpose.geometry.rotations import axis_angle_to_rotmat

    root = Path(root)
    rng = np.random.default_rng(seed)
    obj_sizes = obj_sizes or [(60, 40, 30), (50, 50, 20)]
    (root / "models").mkdir(parents=True, exist_ok=True)
    meshes = {}
    infos = {}
    for i, size in enumerate(obj_sizes, start=1):
        m = _box_mesh(size)
        m.export(root / "models" / f"obj_{i:06d}.ply")
        meshes[i] = m
        infos[str(i)] = compute_model_info(np.asarray(m.vertices))
    write_json_atomic(root / "models" / "models_info.json", infos)
    f = 1.2 * width
    K = np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])
    cam = Camera(K, width, height)
    writer = BopSceneWriter(root / split, scene_id)
    d = writer.dir
    (d / "rgb").mkdir(parents=True, exist_ok=True)
    (d / "mask_visib").mkdir(parents=True, exist_ok=True)
    targets = []
    for im in range(n_images):
        img = np.full((height, width, 3), rng.integers(0, 80, 3), np.uint8)
        zbuf = np.full((height, width), np.inf)
        inst = np.full((height, width), -1, np.int32)
        poses = []
        for k, oid in enumerate(meshes):
            R = axis_angle_to_rotmat(rng.normal(0, 1.0, 3))
            x = (k - (len(meshes) - 1) / 2) * 70 + rng.uniform(-10, 10)
            t = np.array([x, rng.uniform(-15, 15), rng.uniform(380, 450)])
            pose = Pose(R, t)
            poses.append((oid, pose))
            mesh = meshes[oid]
            v = np.asarray(mesh.vertices)
            pc = pose.apply(v)
            uv = pc[:, :2] / pc[:, 2:3] * [f, f] + K[:2, 2]
            for fi, face in enumerate(np.asarray(mesh.faces)):
                zf = pc[face, 2].mean()
                poly = np.round(uv[face] * 16).astype(np.int32)
                fm = np.zeros((height, width), np.uint8)
                cv2.fillConvexPoly(fm, poly, 1, lineType=cv2.LINE_8, shift=4)
                sel = (fm > 0) & (zf < zbuf)
                zbuf[sel] = zf
                inst[sel] = k
                col = np.array([60 + 150 * (oid % 2), 60 + 40 * (fi // 2), 200 - 120 * (oid % 2)]) % 256
                img[sel] = col
        write_image_atomic(d / "rgb" / f"{im:06d}.png", img)
        infos_im = []
        for k in range(len(poses)):
            m = (inst == k).astype(np.uint8) * 255
            write_image_atomic(d / "mask_visib" / f"{im:06d}_{k:06d}.png", m)
            infos_im.append({"px_count_visib": int((m > 0).sum()), "visib_fract": 1.0})
        writer.add_image(im, cam, poses, infos_im)
        targets += [{"scene_id": scene_id, "im_id": im, "obj_id": oid, "inst_count": 1} for oid, _ in poses]
    writer.flush()
    write_json_atomic(root / "camera.json", {"fx": f, "fy": f, "cx": K[0, 2], "cy": K[1, 2], "width": width,
                                             "height": height, "depth_scale": 1.0})
    if with_targets:
        write_json_atomic(root / "test_targets_bop19.json", targets)
    return root
