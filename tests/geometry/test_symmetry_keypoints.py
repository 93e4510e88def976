import numpy as np
import pytest

from partpose.geometry.keypoints import bbox_corners, farthest_point_sampling, fps_keypoints
from partpose.geometry.symmetry import symmetry_transforms


def test_discrete_symmetry_included():
    flip = np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()
    syms = symmetry_transforms({"diameter": 100.0, "symmetries_discrete": [flip]})
    assert len(syms) == 2
    np.testing.assert_allclose(syms[0].matrix, np.eye(4))
    np.testing.assert_allclose(syms[1].matrix, np.array(flip).reshape(4, 4))


def test_continuous_symmetry_step():
    info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetry_transforms(info, max_sym_disc_step=0.01)
    # ceil(pi / 0.01) = 315 steps; rim point at radius d/2 moves at most 0.01 * d per step
    assert len(syms) == 315
    p = np.array([50.0, 0, 0])
    step = np.linalg.norm(syms[1].apply(p) - syms[0].apply(p))
    assert step <= 0.01 * 100.0 + 1e-9
    for s in syms[:5]:
        assert s.apply([0, 0, 7.0])[2] == pytest.approx(7.0)  # points on the axis stay


def test_lmo_symmetries(lmo_root):
    import json

    infos = json.loads((lmo_root / "models_eval" / "models_info.json").read_text())
    assert len(symmetry_transforms(infos["10"])) >= 2  # eggbox
    assert len(symmetry_transforms(infos["1"])) == 1


def test_fps_spreads_points():
    pts = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [0, 10, 0], [0.5, 0.5, 0]], float)
    idx = farthest_point_sampling(pts, 3, start=np.zeros(3))
    assert set(idx.tolist()) == {2, 3, 0} or set(idx.tolist()) == {2, 3, 1}
    kp = fps_keypoints(np.random.default_rng(0).normal(size=(500, 3)), 8)
    assert kp.shape == (9, 3)


def _cube_surface(half: float = 1.0, n: int = 21) -> np.ndarray:
    """Grid points on the 6 faces of the cube [-half, half]^3, shuffled (ties must not depend on the order)."""
    g = np.linspace(-half, half, n)
    a, b = (x.ravel() for x in np.meshgrid(g, g))
    faces = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for side in (-half, half):
            f = np.empty((a.size, 3))
            f[:, axis], f[:, others[0]], f[:, others[1]] = side, a, b
            faces.append(f)
    pts = np.unique(np.concatenate(faces).round(9), axis=0)
    return pts[np.random.default_rng(3).permutation(len(pts))]


def test_fps_keypoints_of_a_cube_are_its_corners():
    """Closed form: started from the centre, the 8 FPS keypoints of a cube's surface are its 8 corners (min
    pairwise distance = the side), and the centre is the last row."""
    from scipy.spatial.distance import pdist

    kp = fps_keypoints(_cube_surface(half=15.0) + [100.0, -20.0, 5.0], 8)
    corners = {tuple(c) for c in bbox_corners({"min_x": 85.0, "min_y": -35.0, "min_z": -10.0,
                                               "size_x": 30.0, "size_y": 30.0, "size_z": 30.0})}
    assert {tuple(np.round(p, 9)) for p in kp[:8]} == corners
    assert pdist(kp[:8]).min() == pytest.approx(30.0)
    np.testing.assert_allclose(kp[8], [100.0, -20.0, 5.0], atol=1e-12)


def test_fps_spread_beats_random_samples_on_a_sphere():
    """8 FPS points on a unit sphere: min pairwise distance above that of every one of 500 random 8-subsets and
    within 25 % of the Tammes optimum for 8 points (chord 1.2156, Schuette and van der Waerden 1951); greedy FPS
    guarantees half of it."""
    from scipy.spatial.distance import pdist

    rng = np.random.default_rng(0)
    s = rng.normal(size=(2000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    fps = pdist(s[farthest_point_sampling(s, 8)]).min()
    rand = [pdist(s[rng.choice(len(s), 8, replace=False)]).min() for _ in range(500)]
    assert fps > max(rand) and fps >= 0.75 * 1.2156 and fps <= 1.2156 + 1e-9


def test_bbox_corners():
    info = {"min_x": -1, "min_y": -2, "min_z": -3, "size_x": 2, "size_y": 4, "size_z": 6}
    c = bbox_corners(info)
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c.min(0), [-1, -2, -3])
    np.testing.assert_allclose(c.max(0), [1, 2, 3])
