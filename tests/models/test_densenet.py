"""Dense-correspondence network (seed 003): parameterisations, losses, weights I/O."""

import numpy as np
import pytest
import torch

from partpose.errors import InputError
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.models.dense import (
    DENSE_PRESETS,
    DenseCorrNet,
    allo_to_ego,
    cell_pixels,
    crop_affine,
    ego_to_allo,
    get_dense_preset,
    load_dense_weights,
    occlusion_losses,
    point_matching_loss,
    project_torch,
    r6d_to_rotmat_torch,
    rotmat_to_r6d_torch,
    save_dense_weights,
    site_decode,
    site_encode,
    view_rotation,
)


def _random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    return torch.tensor(np.stack([axis_angle_to_rotmat(rng.normal(size=3)) for _ in range(n)]), dtype=torch.float64)


def _K(n):
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], dtype=torch.float64)
    return K.expand(n, 3, 3).clone()


def test_site_decoding_inverts_encoding():
    rng = np.random.default_rng(1)
    n = 64
    t = torch.tensor(np.c_[rng.uniform(-200, 200, (n, 2)), rng.uniform(300, 2000, n)], dtype=torch.float64)
    box = torch.tensor(np.c_[rng.uniform(0, 640, n), rng.uniform(0, 480, n), rng.uniform(20, 300, n)])
    K = _K(n)
    diam = torch.tensor(rng.uniform(50, 300, n))
    site = site_encode(t, box, K, diam)
    assert torch.allclose(site_decode(site, box, K, diam), t, atol=1e-9)
    # closed form: an object centred in its box gives dx = dy = 0; dz = t_z * s / (f * diameter)
    o = (K[0] @ t[0]) / t[0, 2]
    b = torch.tensor([[o[0], o[1], 100.0]], dtype=torch.float64)
    s0 = site_encode(t[:1], b, K[:1], diam[:1])[0]
    assert abs(s0[0]) < 1e-12 and abs(s0[1]) < 1e-12
    f = float(torch.sqrt(K[0, 0, 0] * K[0, 1, 1]))
    assert float(s0[2]) == pytest.approx(float(t[0, 2]) * 100.0 / (f * float(diam[0])), rel=1e-12)


def test_allocentric_round_trip_and_view_rotation():
    R = _random_rotations(16)
    rng = np.random.default_rng(2)
    t = torch.tensor(np.c_[rng.uniform(-300, 300, (16, 2)), rng.uniform(400, 1500, 16)])
    assert torch.allclose(allo_to_ego(ego_to_allo(R, t), t), R, atol=1e-12)
    V = view_rotation(t)
    z = V @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert torch.allclose(z, t / t.norm(dim=1, keepdim=True), atol=1e-12)
    assert torch.allclose(V.transpose(1, 2) @ V, torch.eye(3, dtype=torch.float64).expand(16, 3, 3), atol=1e-12)
    on_axis = view_rotation(torch.tensor([[0.0, 0.0, 700.0]], dtype=torch.float64))
    assert torch.allclose(on_axis[0], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(r6d_to_rotmat_torch(rotmat_to_r6d_torch(R)), R, atol=1e-12)


def test_cell_pixels_match_crop_affine():
    """Output cell centres mapped through the crop affine land on the crop's stride-4 cell centres."""
    box = torch.tensor([[300.3, 200.7, 97.0]], dtype=torch.float64)
    pix = cell_pixels(box, 32)[0].numpy().reshape(2, -1)
    A = crop_affine(box[0].numpy(), 128)
    crop = A[:, :2] @ pix + A[:, 2:]
    j = np.arange(32) * 4 + 1.5  # centre of a 4x4 block of crop pixels
    assert np.allclose(crop[0].reshape(32, 32), j[None, :].repeat(32, 0), atol=1e-9)
    assert np.allclose(crop[1].reshape(32, 32), j[:, None].repeat(32, 1), atol=1e-9)


def _occ_setup(seed=0):
    rng = np.random.default_rng(seed)
    b, n = 4, 200
    R = _random_rotations(b, seed)
    t = torch.tensor(np.c_[rng.uniform(-100, 100, (b, 2)), rng.uniform(600, 1000, b)])
    X = torch.tensor(rng.uniform(-50, 50, (b, 3, n)))
    K = _K(b)
    pix = project_torch(X, R, t, K)  # the GT pixel of each point: d^ in Eq. 7
    inv = torch.ones(b, n, dtype=torch.bool)
    side = torch.full((b,), 120.0, dtype=torch.float64)
    diam = torch.full((b,), 150.0, dtype=torch.float64)
    return X, pix, inv, R, t, K, side, diam


def test_occlusion_losses_zero_at_gt_and_grow_with_perturbation():
    X, pix, inv, R, t, K, side, diam = _occ_setup()
    l2d, l3d = occlusion_losses(X, X, pix, inv, R, t, R, t, K, side, diam)
    assert float(l2d) < 1e-9 and float(l3d) < 1e-9
    # coordinates off by a known offset along x
    prev = (0.0, 0.0)
    for d in (1.0, 3.0, 9.0):
        Xp = X.clone()
        Xp[:, 0] += d
        a, c = occlusion_losses(Xp, X, pix, inv, R, t, R, t, K, side, diam)
        assert float(a) > prev[0] and float(c) > prev[1]
        prev = (float(a), float(c))
    # L_mc-3D at the GT pose is |dX * D_c| / (diameter * t_z): closed form for a pure x offset
    Xp = X.clone()
    Xp[:, 0] += 2.0
    _, c = occlusion_losses(Xp, X, pix, inv, R, t, R, t, K, side, diam)
    Dc = R @ X + t.unsqueeze(2)
    dX = torch.zeros_like(X)
    dX[:, 0] = 2.0
    expect = ((R.transpose(1, 2) @ torch.zeros_like(Dc) + dX) * Dc).abs().sum(1) / (150.0 * t[:, 2:3])
    assert float(c) == pytest.approx(float(expect.mean()), rel=1e-9)
    # a wrong predicted pose (right coordinates) also grows both terms
    prev = (0.0, 0.0)
    for ang in (0.01, 0.03, 0.1):
        dR = torch.tensor(axis_angle_to_rotmat([0.0, ang, 0.0])).expand_as(R)
        a, c = occlusion_losses(X, X, pix, inv, dR @ R, t + 5 * ang, R, t, K, side, diam)
        assert float(a) > prev[0] and float(c) > prev[1]
        prev = (float(a), float(c))


def test_occlusion_losses_only_use_invisible_cells():
    X, pix, inv, R, t, K, side, diam = _occ_setup(3)
    inv[:, :100] = False
    Xp = X.clone()
    Xp[:, :, :100] += 20.0  # wrong only on visible cells: no occlusion loss
    a, c = occlusion_losses(Xp, X, pix, inv, R, t, R, t, K, side, diam)
    assert float(a) < 1e-9 and float(c) < 1e-9


def test_point_matching_is_symmetry_aware():
    R = _random_rotations(2, 5)
    pts = torch.tensor(np.random.default_rng(0).uniform(-40, 40, (2, 100, 3)))
    S = torch.tensor(axis_angle_to_rotmat([0, 0, np.pi])).expand(2, 3, 3)  # 2-fold symmetry about z
    sym_R = torch.stack([torch.eye(3, dtype=torch.float64).expand(2, 3, 3), S], 1)
    sym_t = torch.zeros(2, 2, 3, dtype=torch.float64)
    diam = torch.full((2,), 100.0, dtype=torch.float64)
    assert float(point_matching_loss(R, R, pts, sym_R, sym_t, diam)) < 1e-12
    assert float(point_matching_loss(R @ S, R, pts, sym_R, sym_t, diam)) < 1e-12  # the symmetric twin
    assert float(point_matching_loss(R @ S, R, pts, sym_R[:, :1], sym_t[:, :1], diam)) > 0.1  # without symmetry


def test_forward_shapes_and_weights_round_trip(tmp_path):
    cfg = get_dense_preset("dense_lite0").replace(pretrained=False, input_size=64)
    m = DenseCorrNet(cfg, [3, 7]).eval()
    x = torch.randint(0, 255, (2, 3, 64, 64)).float()
    oi = torch.tensor([0, 1])
    box = torch.tensor([[100.0, 100.0, 80.0], [300.0, 200.0, 50.0]])
    K = _K(2).float()
    out = m(x, oi, box, K)
    assert out["xyz_amo"].shape == (2, 3, 16, 16) and out["mask_vis"].shape == (2, 16, 16)
    assert out["r6d"].shape == (2, 6) and out["site"].shape == (2, 3)
    save_dense_weights(tmp_path / "w.pt", m, half=False)
    m2, payload = load_dense_weights(tmp_path / "w.pt")
    assert payload["obj_ids"] == [3, 7]
    with torch.no_grad():
        assert torch.allclose(m2(x, oi, box, K)["xyz_amo"], out["xyz_amo"], atol=1e-6)


def test_bad_inputs():
    with pytest.raises(InputError, match="unknown dense preset"):
        get_dense_preset("dense_nope")
    with pytest.raises(InputError, match="not found"):
        load_dense_weights("/nonexistent/w.pt")
    from partpose.estimators.coarse.keypoint import DEFAULT_WEIGHTS

    with pytest.raises(InputError, match="not a partpose dense"):
        load_dense_weights(DEFAULT_WEIGHTS)
    assert set(DENSE_PRESETS) >= {"dense_lite0", "dense_lite0_noocc"}
