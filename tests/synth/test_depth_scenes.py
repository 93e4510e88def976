"""Synthetic depth table scenes: the table geometry, parts resting on it, the noise model."""

import numpy as np
import pytest
import trimesh

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.geometry.camera import backproject_depth
from partpose.synth import depth_scenes, sampling
from partpose.synth.depth_scenes import NoiseConfig, add_noise, make_scene, table_plane

CLEAN = NoiseConfig(sigma_mm=0.0, dropout=0.0, edge_dropout=0.0)


def box_part(obj_id=1) -> ObjectModel:
    m = trimesh.creation.box((60, 40, 20))
    v = np.asarray(m.vertices, np.float32)
    return ObjectModel(obj_id, v, np.asarray(m.faces, np.int32), np.asarray(m.vertex_normals, np.float32),
                       info=compute_model_info(v))


def test_rotations_come_from_synth_sampling():
    assert depth_scenes.random_rotation is sampling.random_rotation
    p = table_plane(1000.0)
    assert len(p.faces) == 2 and p.diameter == pytest.approx(1000.0 * np.sqrt(2))


def test_parts_rest_on_the_table_seen_from_the_given_distance():
    part = box_part()
    sc = make_scene([part], np.random.default_rng(2), n_objects=3, distance_mm=700.0, noise=CLEAN)
    assert sc.obj_ids == [1, 1, 1] and len(sc.masks) == 3 and all(0.0 <= v <= 1.0 for v in sc.visib)
    table = (sc.depth > 0) & ~np.any(sc.masks, axis=0)
    pts, _ = backproject_depth(sc.depth, sc.camera.K, table)
    c = pts.mean(axis=0)
    n = np.linalg.svd(pts - c, full_matrices=False)[2][2]  # the table plane (noise-free depth)
    n = n if n @ c < 0 else -n  # towards the camera
    d = -n @ c
    assert np.abs(pts @ n + d).max() < 0.5  # flat
    assert abs(n @ np.array([0.0, 0.0, 700.0]) + d) < 0.5  # through the world origin the camera looks at
    assert np.degrees(np.arccos(-n[2])) == pytest.approx(30.0, abs=0.1)  # 30-degree camera tilt
    for pose in sc.poses:
        low = (pose.apply(part.vertices) @ n + d).min()
        assert low == pytest.approx(0.5, abs=0.1)  # lowest point 0.5 mm above the table


def test_noise_grows_with_z_squared_and_drops_pixels():
    rng = np.random.default_rng(0)
    flat = np.full((200, 200), 1000.0, np.float32)
    noisy = add_noise(flat, rng, NoiseConfig(sigma_mm=1.0, dropout=0.02, edge_dropout=0.0))
    ok = noisy > 0
    assert (~ok).mean() == pytest.approx(0.02, abs=0.005)
    assert np.std(noisy[ok] - 1000.0) == pytest.approx(1.0, rel=0.03)
    far = add_noise(flat * 2, rng, NoiseConfig(sigma_mm=1.0, dropout=0.0, edge_dropout=0.0))
    assert np.std(far - 2000.0) == pytest.approx(4.0, rel=0.03)  # (2 m / 1 m)^2
    step = np.full((100, 100), 800.0, np.float32)
    step[:, 50:] = 900.0  # a 100 mm depth edge between columns 49 and 50
    e = add_noise(step, rng, NoiseConfig(sigma_mm=0.0, dropout=0.0, edge_dropout=0.5))
    assert (e[:, 49:51] == 0).mean() == pytest.approx(0.5, abs=0.08) and np.all(e[:, :48] == 800.0)
