"""The CPU ray caster: known depths of a cube, ROI and stride, occlusion in a multi-object scene, in-image fraction."""

import numpy as np
import pytest
import trimesh

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.render.raycast import RaycastRenderer

CAM = Camera(np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]]), 320, 240)


def cube(obj_id: int = 1, side: float = 100.0, subdivisions: int = 0) -> ObjectModel:
    m = trimesh.creation.box((side, side, side))
    for _ in range(subdivisions):
        m = m.subdivide()
    v = np.asarray(m.vertices, np.float32)
    return ObjectModel(obj_id, v, np.asarray(m.faces, np.int32), np.asarray(m.vertex_normals, np.float32),
                       info=compute_model_info(v))


def test_cube_front_face_depth_and_roi():
    r = RaycastRenderer()
    r.add_model(cube(), 1)
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    d = r.render_depth(1, pose, CAM)
    assert d[120, 160] == pytest.approx(450.0, abs=1e-3)  # the front face z = 500 - 50
    # front face spans u in cx +- f * 50 / 450 = 159.5 +- 55.6: pixel 160 + 55 is on it, 160 + 57 is not
    assert d[120, 160 + 55] == pytest.approx(450.0, abs=1e-3) and d[120, 160 + 57] == 0.0
    assert d[0, 0] == 0.0 and np.count_nonzero(d) == pytest.approx((2 * 55.6) ** 2, rel=0.03)
    u0, v0, w, h = r.roi(1, pose, CAM)
    assert u0 <= 159.5 - 55.6 and u0 + w >= 159.5 + 55.6 and u0 >= 159.5 - 55.6 - 4
    assert r.roi(1, Pose(np.eye(3), np.array([5000.0, 0.0, 500.0])), CAM) is None  # far off the image


def test_strided_roi_render_is_the_subsampled_full_render():
    r = RaycastRenderer()
    r.add_model(cube(), 1)
    pose = Pose(np.eye(3), np.array([10.0, -5.0, 600.0]))
    full, roi = r.render_depth_roi(1, pose, CAM)
    half, roi2 = r.render_depth_roi(1, pose, CAM, stride=2)
    assert roi2 == roi and half.shape == ((roi[3] + 1) // 2, (roi[2] + 1) // 2)
    assert np.allclose(half, full[::2, ::2], atol=1e-3)


def test_scene_instances_and_occlusion():
    r = RaycastRenderer()
    r.add_model(cube(1, 100.0), 1)
    r.add_model(cube(2, 40.0), 2)
    far, near = Pose(np.eye(3), np.array([0.0, 0.0, 800.0])), Pose(np.eye(3), np.array([0.0, 0.0, 400.0]))
    depth, inst = r.render_scene([(1, far), (2, near)], CAM)
    assert inst[120, 160] == 1 and depth[120, 160] == pytest.approx(380.0, abs=1e-3)  # the small near cube
    # the far cube spans +- 500 * 50 / 750 = 33 px, the near one +- 500 * 20 / 380 = 26 px
    assert inst[120, 160 + 30] == 0 and depth[120, 160 + 30] == pytest.approx(750.0, abs=1e-3)
    assert inst[0, 0] == -1 and depth[0, 0] == 0.0


def test_in_image_fraction_and_decimation():
    r = RaycastRenderer(max_faces=200)
    fine = cube(1, 100.0, subdivisions=3)  # 768 triangles
    assert len(fine.faces) > 200
    r.add_model(fine, 1)
    assert len(r._meshes[1][1]) <= 200  # decimated for speed
    centre = Pose(np.eye(3), np.array([0.0, 0.0, 600.0]))
    assert r.in_image_fraction(1, centre, CAM) == 1.0
    assert r.in_image_fraction(1, Pose(np.eye(3), np.array([0.0, 0.0, -600.0])), CAM) == 0.0
    # centre on the left border (u = -0.5): the plane through the camera and the centre halves a centrally
    # symmetric surface exactly, so half of the area-weighted samples are outside (2000 samples: +- 0.011)
    border = Pose(np.eye(3), np.array([(-0.5 - CAM.cx) / CAM.fx * 600.0, 0.0, 600.0]))
    assert r.in_image_fraction(1, border, CAM) == pytest.approx(0.5, abs=0.04)


def test_repeated_renders_are_handed_out_again_read_only():
    r = RaycastRenderer()
    r.add_model(cube(), 1)
    a = Pose(np.eye(3), np.array([10.0, -5.0, 600.0]))
    d1, roi1 = r.render_depth_roi(1, a, CAM, stride=2)
    d2, roi2 = r.render_depth_roi(1, Pose(a.R.copy(), a.t.copy()), CAM, stride=2)  # equal arguments: the same render
    assert d2 is d1 and roi2 == roi1 and not d1.flags.writeable
    with pytest.raises(ValueError):
        d1[0, 0] = 1.0
    moved, _ = r.render_depth_roi(1, Pose(a.R, a.t + [0.0, 0.0, 50.0]), CAM, stride=2)  # 50 mm farther
    assert moved is not d1 and moved.max() == pytest.approx(d1.max() + 50.0, abs=1e-2)
    for k in range(RaycastRenderer.MEMO + 1):  # the memo stays bounded and keeps the latest
        r.render_depth_roi(1, Pose(a.R, a.t + [float(k), 0.0, 0.0]), CAM)
    assert len(r._last) == RaycastRenderer.MEMO
    fresh = RaycastRenderer()
    fresh.add_model(cube(), 1)
    assert np.array_equal(fresh.render_depth_roi(1, a, CAM, stride=2)[0], d1)
