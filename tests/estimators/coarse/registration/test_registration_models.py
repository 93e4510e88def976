"""Per-model data of the registration estimator: surface sampling, voxel size, visible points, ICP rounds; and the
masked registration of a rendered frame through the dataset runner."""

import numpy as np
import pytest
import trimesh
from reg_helpers import DictCatalog, add_error, l_part

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.estimators.coarse.registration import ModelConfig, ModelStore, make_point_set
from partpose.geometry.camera import Camera, backproject_depth
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat

CAM = Camera(np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]]), 320, 240)


def box(obj_id=1, size=(80.0, 30.0, 20.0), rgb=None) -> ObjectModel:
    m = trimesh.creation.box(size)
    v = np.asarray(m.vertices, np.float32)
    colors = None if rgb is None else np.tile(np.array([rgb], np.uint8), (len(v), 1))
    return ObjectModel(obj_id, v, np.asarray(m.faces, np.int32), np.asarray(m.vertex_normals, np.float32),
                       colors=colors, info=compute_model_info(v))


def test_sample_surface_is_area_weighted_with_face_normals():
    m = box()
    pts, nrm = m.sample_surface(20000, seed=3)
    assert pts.shape == nrm.shape == (20000, 3)
    half = np.array([40.0, 15.0, 10.0])
    on = np.isclose(np.abs(pts), half, atol=1e-4)  # which face pair each point lies on
    assert np.all(on.any(axis=1))
    axis = np.argmax(np.abs(nrm), axis=1)
    assert np.allclose(np.abs(nrm).max(axis=1), 1.0) and np.all(on[np.arange(len(pts)), axis])
    assert np.all(np.sign(nrm[np.arange(len(pts)), axis]) == np.sign(pts[np.arange(len(pts)), axis]))  # outwards
    # x faces hold 2 * 30 * 20 of the 2 * (80 * 30 + 80 * 20 + 30 * 20) mm^2
    assert np.mean(axis == 0) == pytest.approx(1200 / 9200, abs=0.01)
    again, _ = m.sample_surface(20000, seed=3)
    assert np.array_equal(again, pts) and not np.array_equal(m.sample_surface(20000, seed=4)[0], pts)
    assert np.array_equal(m.sample_points(500, seed=1), m.sample_surface(500, seed=1)[0])
    assert m.sample_surface_colors(10) is None
    cp, cc = box(rgb=(10, 20, 30)).sample_surface_colors(100, seed=1)
    assert np.array_equal(cp, box().sample_surface(100, seed=1)[0]) and np.allclose(cc, [10, 20, 30])


def test_voxel_is_a_clamped_fraction_of_the_diameter():
    store = ModelStore(DictCatalog(), ModelConfig(voxel_frac_d=0.04, voxel_min_mm=2.5, voxel_max_mm=8.0))
    assert [store.voxel(d) for d in (10.0, 100.0, 1000.0)] == [2.5, 4.0, 8.0]


def test_visible_points_are_the_front_face():
    cube = box(size=(100.0, 100.0, 100.0))
    store = ModelStore(DictCatalog({1: cube}))
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))  # seen face-on: only the z = -50 face faces the camera
    vis = store.visible_points(1, pose, CAM, store.get(1).voxel_mm)
    assert np.mean(vis.points[:, 2] < -45.0) > 0.9
    front = np.mean(store.get(1).point_set.points[:, 2] < -45.0)  # ~1/6 of the downsampled cube
    assert len(vis) == pytest.approx(front * len(store.get(1).point_set), rel=0.25)


def test_refine_converges_from_a_perturbed_pose():
    part = l_part()
    store = ModelStore(DictCatalog({1: part}))
    gt = Pose(axis_angle_to_rotmat([0.4, -0.3, 0.2]), np.array([10.0, -5.0, 450.0]))
    store.get(1)  # registers the mesh with the ray caster
    depth = store.renderer.render_depth(1, gt, CAM)
    pts, _ = backproject_depth(depth, CAM.K)
    vox = store.get(1).voxel_mm
    target = make_point_set(pts, None)
    init = Pose(axis_angle_to_rotmat([0.0, 0.08, 0.0]) @ gt.R, gt.t + np.array([4.0, -3.0, 5.0]))
    assert add_error(init, gt, part.vertices) > 8.0
    est = store.refine(1, init, target, CAM, vox)
    assert add_error(est, gt, part.vertices) < 1.0


def test_runner_with_mask_detections_registers_the_masked_part(tmp_path):
    """A BOP set of one rendered depth frame through the dataset runner, with the instance mask as the detection
    (the masked registration path): the row is the part's pose within 0.1 d."""
    from partpose.data.bop import BopSceneWriter
    from partpose.data.catalog import Catalog
    from partpose.data.io import write_depth_atomic, write_json_atomic
    from partpose.estimators.coarse.registration import RegistrationEstimator, mask_detections
    from partpose.estimators.runner import predict_dataset
    from partpose.synth.depth_scenes import NoiseConfig, make_scene

    part = l_part(3)
    (tmp_path / "models").mkdir()
    trimesh.Trimesh(part.vertices, part.faces).export(tmp_path / "models" / "obj_000003.ply")
    sc = make_scene([part], np.random.default_rng(3), n_objects=1, distance_mm=600, spread_mm=40,
                    noise=NoiseConfig(sigma_mm=1.0))
    w = BopSceneWriter(tmp_path / "test", 0)
    (w.dir / "depth").mkdir(parents=True)
    write_depth_atomic(w.dir / "depth" / "000000.png", sc.depth, depth_scale=0.1)
    w.add_image(0, sc.camera, [(3, sc.poses[0])], depth_scale=0.1)
    w.flush()
    write_json_atomic(tmp_path / "camera.json", sc.camera.to_dict())
    cat = Catalog.from_dir(tmp_path / "models")
    given = []

    def masks(ds, sid, im):
        given.append(mask_detections([sc.masks[0]], [3]))
        return given[-1]

    est = RegistrationEstimator(cat)
    rows, _ = predict_dataset(est, tmp_path, detections=masks, catalog=cat, needs_depth=True)
    assert [(r.im_id, r.obj_id) for r in rows] == [(0, 3)] and given[0][0].mask is not None
    assert add_error(rows[0].cam_from_obj, sc.poses[0], part.vertices) < 0.1 * part.diameter
