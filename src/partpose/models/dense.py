"""OA-Pose-style occlusion-aware dense-correspondence network (seed 003), on the keypoint network's encoder.

Input: a zoomed-in square crop (``input_size`` px, dynamic zoom-in as CDPN/GDR-Net) of one detected object and
that object's index. Outputs at stride ``out_stride`` (``input_size / 4`` cells per side), for the crop's object:

- BGF (basic geometric features, visible part): ``mask_vis`` logits (B, h, w), ``xyz_vis`` (B, 3, h, w);
- OGA (occlusion-aware geometry alignment, the whole object): ``mask_amo`` amodal logits, ``xyz_amo`` (B, 3, h, w)
  -- model coordinates of the object's first surface along each cell's ray, visible or hidden;
- Patch-PnP (GDR-Net): ``r6d`` (B, 6) allocentric rotation and ``site`` (B, 3) scale-invariant translation.

XYZ maps are normalised by the model's bounding box: ``(X - min) / size`` in [0, 1] (X in mm, object frame).
Output channels are object-specific (one set per object), selected by the crop's object index.

Losses (:func:`dense_losses`): seed 003 Eq. 11-13 -- ``L_p`` (GDR-Net: visible masks + XYZ L1, point matching on
the rotation, SITE L1), ``L_coor-o`` (Eq. 13, L1 of the amodal XYZ map) and ``L_occ-a = L_mi-2D + L_mc-3D``
(Eq. 7, 10) on the invisible cells, switched on after ``occ_start`` of the training as the paper does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from partpose.models.blocks import ConvBNReLU, SeparableConv
from partpose.models.config import ConfigMixin
from partpose.models.encoders import INPUT_MEAN, INPUT_STD, build_encoder


@dataclass(frozen=True)
class DenseNetConfig(ConfigMixin):
    """Architecture, crop geometry and loss settings (saved in every checkpoint)."""

    name: str = "dense_lite0"
    encoder: str = "efficientnet_lite0"  # or "resnet18"
    pretrained: bool = True
    freeze_stem: bool = True  # no gradients for the pretrained stem + stride-2/4 blocks (CPU budget)
    # 128 px crops -> 32x32 maps: a quarter of seed 003's 256 -> 64 pixels, what 2 CPU cores train in hours
    input_size: int = 128
    out_stride: int = 4
    pad_scale: float = 1.5  # crop side = pad_scale * max(box w, h) (GDR-Net)
    dzi_scale: float = 0.25  # dynamic zoom-in: crop side x U(1 -/+ dzi_scale), centre shift U(-/+ dzi_shift) x box
    dzi_shift: float = 0.25
    decoder_channels: tuple[int, int, int] = (96, 64, 48)  # at strides 16, 8, 4
    head_channels: int = 64
    pnp_channels: int = 128  # Patch-PnP conv width
    occlusion_losses: bool = True  # L_mi-2D + L_mc-3D (seed 003 Eq. 7, 10)
    occ_start: float = 0.5  # fraction of training after which they are added (seed 003: half the epochs)
    occ_weight: float = 1.0
    pose_weight: float = 1.0  # point matching + SITE
    n_points: int = 300  # model points for the point-matching loss
    max_symmetries: int = 64


    @property
    def out_size(self) -> int:
        return self.input_size // self.out_stride


#: Named presets (every one trains 2 steps on a tiny fixture in tests/train).
DENSE_PRESETS: dict[str, DenseNetConfig] = {
    "dense_lite0": DenseNetConfig(name="dense_lite0"),
    "dense_lite0_noocc": DenseNetConfig(name="dense_lite0_noocc", occlusion_losses=False),
    "dense_resnet18": DenseNetConfig(name="dense_resnet18", encoder="resnet18", pretrained=False, freeze_stem=False),
}


def get_dense_preset(name: str) -> DenseNetConfig:
    if name not in DENSE_PRESETS:
        from partpose.errors import InputError

        raise InputError(f"unknown dense preset {name!r}; choose from {', '.join(DENSE_PRESETS)}")
    return DENSE_PRESETS[name]


# --- rotation / translation parameterisations (torch, batched) ------------------------------------------------

def r6d_to_rotmat_torch(r6: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> (B, 3, 3): first two columns, Gram-Schmidt (Zhou et al. 2019; GDR-Net, seed 003)."""
    a1, a2 = r6[:, :3], r6[:, 3:]
    b1 = F.normalize(a1, dim=1, eps=1e-8)
    b2 = F.normalize(a2 - (b1 * a2).sum(1, keepdim=True) * b1, dim=1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=1)
    return torch.stack([b1, b2, b3], dim=2)


def rotmat_to_r6d_torch(R: torch.Tensor) -> torch.Tensor:
    return torch.cat([R[:, :, 0], R[:, :, 1]], dim=1)


def view_rotation(t: torch.Tensor) -> torch.Tensor:
    """(B, 3) translations -> (B, 3, 3) rotation taking the optical axis (0, 0, 1) onto the ray through ``t``.

    ``R_ego = view_rotation(t) @ R_allo`` (allocentric -> egocentric, GDR-Net): an allocentric rotation looks the
    same wherever the object sits in the image, which is what a zoomed-in crop sees."""
    z = F.normalize(t, dim=1, eps=1e-8)
    e = torch.zeros_like(z)
    e[:, 2] = 1.0
    axis = torch.cross(e, z, dim=1)
    s = axis.norm(dim=1, keepdim=True)  # sin(angle)
    c = z[:, 2:3]  # cos(angle)
    k = axis / s.clamp(min=1e-8)
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    zero = torch.zeros_like(kx)
    Kx = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], 1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand_as(Kx)
    s3, c3 = s.view(-1, 1, 1), c.view(-1, 1, 1)
    return eye + s3 * Kx + (1 - c3) * (Kx @ Kx)  # Rodrigues


def allo_to_ego(R_allo: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return view_rotation(t) @ R_allo


def ego_to_allo(R_ego: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return view_rotation(t).transpose(1, 2) @ R_ego


def _focal(K: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(K[:, 0, 0] * K[:, 1, 1])


def site_encode(t: torch.Tensor, box: torch.Tensor, K: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    """SITE (CDPN / GDR-Net, seed 003): translation ``t`` (B, 3) mm -> (B, 3) ``(dx, dy, dz)``.

    ``box`` (B, 3) = crop centre ``(cx, cy)`` and side ``s`` in full-image pixels. ``dx, dy = (o - c) / s`` with
    ``o`` the projected object centre; ``dz = t_z * s / (f * diameter)``: the crop side shrinks as 1/t_z, so dz is
    about ``pad_scale`` for every object at every distance (scale-invariant; f = sqrt(fx fy))."""
    o = (K @ t.unsqueeze(2)).squeeze(2)
    o = o[:, :2] / o[:, 2:3]
    c, s = box[:, :2], box[:, 2:3]
    dxy = (o - c) / s
    dz = t[:, 2:3] * s / (_focal(K).unsqueeze(1) * diameter.view(-1, 1))
    return torch.cat([dxy, dz], dim=1)


def site_decode(site: torch.Tensor, box: torch.Tensor, K: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`site_encode` -> ``t`` (B, 3) mm."""
    c, s = box[:, :2], box[:, 2:3]
    o = c + site[:, :2] * s
    tz = site[:, 2:3] * _focal(K).unsqueeze(1) * diameter.view(-1, 1) / s
    ones = torch.ones_like(tz)
    ray = torch.linalg.solve(K, torch.cat([o, ones], dim=1).unsqueeze(2)).squeeze(2)  # (u, v, 1) -> K^-1
    return ray / ray[:, 2:3] * tz


def cell_pixels(box: torch.Tensor, out_size: int) -> torch.Tensor:
    """Full-image pixel coordinates (B, 2, h, w) of the output cells' centres of crops ``box`` (B, 3).

    Pixel-centre convention: the crop's ``out_size`` cells split the square ``[c - s/2, c + s/2]`` (in the
    continuous frame where pixel ``i`` covers ``[i - 0.5, i + 0.5]``) evenly."""
    n = out_size
    g = (torch.arange(n, dtype=box.dtype, device=box.device) + 0.5) / n - 0.5  # cell centres in (-0.5, 0.5)
    s = box[:, 2].view(-1, 1, 1)
    u = box[:, 0].view(-1, 1, 1) + s * g.view(1, 1, n)
    v = box[:, 1].view(-1, 1, 1) + s * g.view(1, n, 1)
    return torch.stack([u.expand(-1, n, n), v.expand(-1, n, n)], dim=1)


def crop_affine(box, input_size: int) -> np.ndarray:
    """2x3 affine: full-image pixel -> crop pixel, for ``box`` = (cx, cy, s) (pixel-centre convention)."""
    cx, cy, s = (float(b) for b in box)
    k = input_size / s  # the square's edge cx - s/2 maps to the crop's edge -0.5
    return np.array([[k, 0, -(cx - s / 2) * k - 0.5], [0, k, -(cy - s / 2) * k - 0.5]], np.float64)


# --- the network -----------------------------------------------------------------------------------------------

class PatchPnP(nn.Module):
    """GDR-Net's Patch-PnP: 3 stride-2 convs (GroupNorm + ReLU) on the geometric maps, 3 FC layers -> per-object
    R6d + SITE."""

    def __init__(self, cin: int, channels: int, out_size: int, n_obj: int):
        super().__init__()
        layers = []
        c = cin
        for _ in range(3):
            layers += [nn.Conv2d(c, channels, 3, 2, 1, bias=False), nn.GroupNorm(32 if channels % 32 == 0 else 1,
                                                                                   channels), nn.ReLU(inplace=True)]
            c = channels
        self.conv = nn.Sequential(*layers)
        side = -(-out_size // 8)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(channels * side * side, 256), nn.LeakyReLU(0.1, inplace=True),
                                nn.Linear(256, 256), nn.LeakyReLU(0.1, inplace=True))
        self.rot = nn.Linear(256, 6 * n_obj)
        self.trans = nn.Linear(256, 3 * n_obj)
        with torch.no_grad():  # start at the identity rotation and a centred object at the typical depth
            self.rot.weight.mul_(0.01)
            self.rot.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1, 0]).repeat(n_obj))
            self.trans.weight.mul_(0.01)
            self.trans.bias.copy_(torch.tensor([0.0, 0.0, 1.5]).repeat(n_obj))

    def forward(self, x):
        h = self.fc(self.conv(x))
        return self.rot(h), self.trans(h)


class DenseCorrNet(nn.Module):
    """Encoder (as the keypoint network) + BGF decoder + OGA module + Patch-PnP. See the module docstring.

    Buffers describe the objects (mm, object frame): ``obj_min``/``obj_size`` (n, 3) XYZ normalisation,
    ``obj_diameter`` (n,), ``obj_points`` (n, P, 3) for point matching, ``sym_R`` (n, S, 3, 3) / ``sym_t``
    (n, S, 3) symmetry transforms padded with the identity."""

    def __init__(self, config: DenseNetConfig, obj_ids: list[int], objects: dict | None = None):
        super().__init__()
        self.config = config
        self.obj_ids = [int(o) for o in obj_ids]
        n = len(self.obj_ids)
        self.encoder = build_encoder(config.encoder, config.pretrained, False)
        if config.freeze_stem:
            self.encoder.freeze_stem()
        c4, c8, c16, c32 = self.encoder.channels
        d16, d8, d4 = config.decoder_channels
        hc = config.head_channels
        # BGF: U-Net decoder to stride 4 -> visible mask + visible XYZ
        self.lat32 = ConvBNReLU(c32, d16, 1)
        self.dec16 = SeparableConv(d16 + c16, d16)
        self.dec8 = SeparableConv(d16 + c8, d8)
        self.dec4 = SeparableConv(d8 + c4, d4)
        self.bgf = nn.Sequential(ConvBNReLU(d4, hc, 3), ConvBNReLU(hc, hc, 3))
        self.bgf_out = nn.Conv2d(hc, 4 * n, 1)
        # OGA: from the BGF features + the visible geometry, the whole object's mask and XYZ
        self.oga = nn.Sequential(ConvBNReLU(hc + 4 + d8, hc, 3), ConvBNReLU(hc, hc, 3), ConvBNReLU(hc, hc, 3))
        self.oga_out = nn.Conv2d(hc, 4 * n, 1)
        # Patch-PnP on [xyz_vis * m_vis, xyz_amo, m_vis, m_amo, normalised 2D coordinates]
        self.pnp_conv = PatchPnP(3 + 3 + 1 + 1 + 2, config.pnp_channels, config.out_size, n)
        self.register_buffer("mean", torch.tensor(INPUT_MEAN), persistent=False)
        self.register_buffer("std", torch.tensor(INPUT_STD), persistent=False)
        P, S = config.n_points, config.max_symmetries
        self.register_buffer("obj_min", torch.zeros(n, 3))
        self.register_buffer("obj_size", torch.ones(n, 3))
        self.register_buffer("obj_diameter", torch.ones(n))
        self.register_buffer("obj_points", torch.zeros(n, P, 3))
        self.register_buffer("sym_R", torch.eye(3).repeat(n, S, 1, 1))
        self.register_buffer("sym_t", torch.zeros(n, S, 3))
        if objects is not None:
            self.set_objects(objects)

    def set_objects(self, objects: dict) -> None:
        """``objects``: obj_id -> dict(min (3,), size (3,), diameter, points (P, 3), symmetries [(R, t)])."""
        S = self.config.max_symmetries
        for i, oid in enumerate(self.obj_ids):
            o = objects[oid]
            self.obj_min[i] = torch.as_tensor(np.asarray(o["min"], np.float32))
            self.obj_size[i] = torch.as_tensor(np.asarray(o["size"], np.float32))
            self.obj_diameter[i] = float(o["diameter"])
            self.obj_points[i] = torch.as_tensor(np.asarray(o["points"], np.float32)[: self.config.n_points])
            syms = list(o.get("symmetries") or [])[:S]
            for j in range(S):
                R, t = syms[j] if j < len(syms) else syms[0] if syms else (np.eye(3), np.zeros(3))
                self.sym_R[i, j] = torch.as_tensor(np.asarray(R, np.float32))
                self.sym_t[i, j] = torch.as_tensor(np.asarray(t, np.float32))

    @property
    def n_obj(self) -> int:
        return len(self.obj_ids)

    def index_of(self, obj_id: int) -> int:
        return self.obj_ids.index(int(obj_id))

    def denormalise_xyz(self, xyz: torch.Tensor, obj_idx: torch.Tensor) -> torch.Tensor:
        """(B, 3, h, w) in [0, 1] -> mm in the object frame."""
        return xyz * self.obj_size[obj_idx].view(-1, 3, 1, 1) + self.obj_min[obj_idx].view(-1, 3, 1, 1)

    @staticmethod
    def _pick(t: torch.Tensor, obj_idx: torch.Tensor, per: int) -> torch.Tensor:
        b, _, h, w = t.shape
        t = t.view(b, -1, per, h, w)
        return t[torch.arange(b, device=t.device), obj_idx]

    def forward(self, image: torch.Tensor, obj_idx: torch.Tensor, box: torch.Tensor, K: torch.Tensor) -> dict:
        """``image`` (B, 3, S, S) RGB in [0, 255]; ``obj_idx`` (B,) long; ``box`` (B, 3) crop (cx, cy, side) px;
        ``K`` (B, 3, 3). -> dict of per-crop outputs for the crop's object (module docstring)."""
        x = (image.float() - self.mean) / self.std
        f4, f8, f16, f32 = self.encoder(x)
        y = self.lat32(f32)
        y = self.dec16(torch.cat([F.interpolate(y, size=f16.shape[-2:], mode="bilinear", align_corners=False), f16], 1))
        y8 = self.dec8(torch.cat([F.interpolate(y, size=f8.shape[-2:], mode="bilinear", align_corners=False), f8], 1))
        y = self.dec4(torch.cat([F.interpolate(y8, size=f4.shape[-2:], mode="bilinear", align_corners=False), f4], 1))
        fb = self.bgf(y)
        ob = self._pick(self.bgf_out(fb), obj_idx, 4)
        mask_vis, xyz_vis = ob[:, 0], torch.sigmoid(ob[:, 1:])
        y8u = F.interpolate(y8, size=fb.shape[-2:], mode="bilinear", align_corners=False)
        fo = self.oga(torch.cat([fb, torch.sigmoid(mask_vis).unsqueeze(1), xyz_vis, y8u], 1))
        oo = self._pick(self.oga_out(fo), obj_idx, 4)
        mask_amo, xyz_amo = oo[:, 0], torch.sigmoid(oo[:, 1:])
        pix = cell_pixels(box.float(), fb.shape[-1])
        fK = K.float()
        coords = torch.stack([(pix[:, 0] - fK[:, 0, 2].view(-1, 1, 1)) / fK[:, 0, 0].view(-1, 1, 1),
                              (pix[:, 1] - fK[:, 1, 2].view(-1, 1, 1)) / fK[:, 1, 1].view(-1, 1, 1)], 1)
        mv, ma = torch.sigmoid(mask_vis).unsqueeze(1), torch.sigmoid(mask_amo).unsqueeze(1)
        geo = torch.cat([xyz_vis * mv, xyz_amo, mv, ma, coords], 1)
        rot, trans = self.pnp_conv(geo)
        b = image.shape[0]
        ar = torch.arange(b, device=image.device)
        r6d = rot.view(b, -1, 6)[ar, obj_idx]
        site = trans.view(b, -1, 3)[ar, obj_idx]
        return {"mask_vis": mask_vis, "xyz_vis": xyz_vis, "mask_amo": mask_amo, "xyz_amo": xyz_amo,
                "r6d": r6d, "site": site}

    def decode_pose(self, out: dict, obj_idx: torch.Tensor, box: torch.Tensor, K: torch.Tensor):
        """Patch-PnP outputs -> (R (B, 3, 3) egocentric, t (B, 3) mm) ``cam_from_obj``."""
        t = site_decode(out["site"].float(), box.float(), K.float(), self.obj_diameter[obj_idx])
        R = allo_to_ego(r6d_to_rotmat_torch(out["r6d"].float()), t)
        return R, t


# --- losses ---------------------------------------------------------------------------------------------------

def project_torch(X: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Points X (B, 3, N) mm in the object frame -> pixels (B, 2, N) under (R, t) and K (Eq. 5)."""
    Xc = R @ X + t.unsqueeze(2)
    uvw = K @ Xc
    return uvw[:, :2] / uvw[:, 2:3].clamp(min=1.0)


def occlusion_losses(X_pred: torch.Tensor, X_gt: torch.Tensor, pix: torch.Tensor, inv: torch.Tensor,
                     R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, K: torch.Tensor,
                     box_side: torch.Tensor, diameter: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Seed 003 Eq. 7 (``L_mi-2D``) and Eq. 10 (``L_mc-3D``) on the invisible cells, as batch means.

    ``X_pred``/``X_gt`` (B, 3, N) mm predicted / GT model coordinates of the cells, ``pix`` (B, 2, N) their image
    pixels (= the GT projection d^), ``inv`` (B, N) the invisible-cell mask (amodal and not visible), (R, t) the
    predicted pose (Patch-PnP), (R_gt, t_gt) the GT. Units: L_mi-2D in crop widths (pixels / ``box_side``), and
    L_mc-3D divided by ``diameter * t_gt_z`` so both are O(1) for every object size and distance.

    Eq. 10 with the same pose on both sides vanishes identically (D_m = R^T(R D_m + t) - R^T t), so the camera
    point D_c is the observed one, ``R_gt X_gt + t_gt``, and R, t, D_m are the network's: the residual
    ``(D_m - R^T D_c + R^T t) * D_c`` (element-wise, Eq. 9) is zero exactly when the predicted coordinates and
    pose explain the GT camera point. Per-cell errors are clipped at 2 crop widths / 2 diameters so that the
    terms cannot explode while the pose head is still far off."""
    w = inv.float()
    n = w.sum(1).clamp(min=1.0)
    s = box_side.view(-1, 1, 1)
    p_gt_pred = project_torch(X_gt, R, t, K)
    p_pred_pred = project_torch(X_pred, R, t, K)
    p_pred_gt = project_torch(X_pred, R_gt, t_gt, K)
    e1 = ((p_gt_pred - p_pred_pred).abs() / s).clamp(max=2.0).sum(1)
    e2 = ((p_pred_pred - pix).abs() / s).clamp(max=2.0).sum(1)
    e3 = ((p_pred_gt - pix).abs() / s).clamp(max=2.0).sum(1)
    l2d = ((e1 + e2 + e3) * w).sum(1) / n
    Dc = R_gt @ X_gt + t_gt.unsqueeze(2)
    Rt = R.transpose(1, 2)
    res = (X_pred - Rt @ Dc + Rt @ t.unsqueeze(2)) * Dc
    scale = (diameter * t_gt[:, 2].abs().clamp(min=1.0)).view(-1, 1, 1)
    l3d = ((res.abs() / scale).clamp(max=2.0).sum(1) * w).sum(1) / n
    valid = (inv.sum(1) > 0).float()
    denom = valid.sum().clamp(min=1.0)
    return (l2d * valid).sum() / denom, (l3d * valid).sum() / denom


def point_matching_loss(R: torch.Tensor, R_gt: torch.Tensor, pts: torch.Tensor, sym_R: torch.Tensor,
                        sym_t: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    """Symmetry-aware point matching (GDR-Net): mean |R x - R_gt (S x)| over model points, min over the object's
    symmetries S, in diameters. ``pts`` (B, P, 3), ``sym_R`` (B, S, 3, 3), ``sym_t`` (B, S, 3)."""
    pe = pts @ R.transpose(1, 2)  # (B, P, 3)
    xs = torch.einsum("bsij,bpj->bspi", sym_R, pts) + sym_t.unsqueeze(2)  # (B, S, P, 3)
    pg = torch.einsum("bij,bspj->bspi", R_gt, xs)
    d = (pe.unsqueeze(1) - pg).abs().sum(-1).mean(-1)  # (B, S)
    return (d.min(1).values / diameter).mean()


def dense_losses(model: DenseCorrNet, out: dict, batch: dict, progress: float = 1.0) -> dict:
    """Seed 003 Eq. 11: ``L_all = L_p + L_occ-a + L_coor-o``.

    ``batch``: ``obj_idx`` (B,), ``mask_vis``/``mask_amo`` (B, h, w) {0, 1}, ``xyz`` (B, 3, h, w) normalised GT
    coordinates (valid on the amodal mask), ``R`` (B, 3, 3) / ``t`` (B, 3) mm GT ``cam_from_obj`` (already mapped to
    the canonical symmetric equivalent), ``K`` (B, 3, 3), ``box`` (B, 3). ``progress`` in [0, 1]: the fraction of
    training done (the occlusion terms start at ``config.occ_start``)."""
    cfg = model.config
    oi = batch["obj_idx"]
    mv, ma, xyz = batch["mask_vis"].float(), batch["mask_amo"].float(), batch["xyz"].float()
    K, box, R_gt, t_gt = batch["K"].float(), batch["box"].float(), batch["R"].float(), batch["t"].float()
    diam = model.obj_diameter[oi]
    l_mask = F.binary_cross_entropy_with_logits(out["mask_vis"].float(), mv) + \
        F.binary_cross_entropy_with_logits(out["mask_amo"].float(), ma)
    nv = mv.sum().clamp(min=1.0)
    na = ma.sum().clamp(min=1.0)
    l_xyz = ((out["xyz_vis"].float() - xyz).abs().sum(1) * mv).sum() / (3 * nv)
    l_coor_o = ((out["xyz_amo"].float() - xyz).abs().sum(1) * ma).sum() / (3 * na)  # Eq. 13
    R, t = model.decode_pose(out, oi, box, K)
    l_pm = point_matching_loss(R, R_gt, model.obj_points[oi], model.sym_R[oi], model.sym_t[oi], diam)
    site_gt = site_encode(t_gt, box, K, diam)
    l_c = (out["site"][:, :2].float() - site_gt[:, :2]).abs().sum(1).mean()
    l_z = (out["site"][:, 2].float() - site_gt[:, 2]).abs().mean()
    total = l_mask + l_xyz + l_coor_o + cfg.pose_weight * (l_pm + l_c + l_z)
    zero = total.detach() * 0
    l2d, l3d = zero, zero
    if cfg.occlusion_losses and progress >= cfg.occ_start:
        b, _, h, w = xyz.shape
        inv = (ma > 0.5) & (mv < 0.5)
        X_pred = model.denormalise_xyz(out["xyz_amo"].float(), oi).view(b, 3, -1)
        X_gt = model.denormalise_xyz(xyz, oi).view(b, 3, -1)
        pix = cell_pixels(box, w).view(b, 2, -1)
        l2d, l3d = occlusion_losses(X_pred, X_gt, pix, inv.view(b, -1), R, t, R_gt, t_gt, K, box[:, 2], diam)
        total = total + cfg.occ_weight * (l2d + l3d)
    return {"loss": total, "mask": l_mask.detach(), "xyz": l_xyz.detach(), "coor_o": l_coor_o.detach(),
            "pm": l_pm.detach(), "site": (l_c + l_z).detach(), "mi2d": l2d.detach(), "mc3d": l3d.detach()}


# --- weights ----------------------------------------------------------------------------------------------------

def object_table(catalog, config: DenseNetConfig, seed: int = 0) -> dict:
    """obj_id -> the per-object tensors the network needs (see :meth:`DenseCorrNet.set_objects`)."""
    from partpose.geometry.symmetry import symmetry_transforms

    table = {}
    for oid in catalog.obj_ids:
        m = catalog[oid]
        info = m.info
        mn = np.array([info["min_x"], info["min_y"], info["min_z"]], np.float64)
        size = np.array([info["size_x"], info["size_y"], info["size_z"]], np.float64)
        syms = symmetry_transforms(info, max_sym_disc_step=0.05)
        table[int(oid)] = {"min": mn.tolist(), "size": size.tolist(), "diameter": float(m.diameter),
                           "points": m.sample_points(config.n_points, seed=seed).tolist(),
                           "symmetries": [(s.R.tolist(), s.t.tolist()) for s in syms[: config.max_symmetries]]}
    return table


def save_dense_weights(path, model: DenseCorrNet, extra: dict | None = None, half: bool = True) -> None:
    """Inference weights: state dict (fp16 floats except the object buffers) + config + obj_ids."""
    from partpose.data.io import atomic_path

    keep32 = ("obj_", "sym_")
    sd = {k: (v.half() if half and v.is_floating_point() and not k.startswith(keep32) else v)
          for k, v in model.state_dict().items()}
    payload = {"format": "partpose.densecorrnet/1", "config": model.config.to_dict(), "obj_ids": model.obj_ids,
               "state_dict": sd, "extra": extra or {}}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_dense_weights(path, map_location="cpu") -> tuple[DenseCorrNet, dict]:
    """-> (model in eval mode, float32; payload). Accepts inference weights or a training checkpoint."""
    from partpose.models.pvnet import load_network

    return load_network(path, "dense-correspondence", "sym_R", DenseNetConfig, DenseCorrNet, map_location)
