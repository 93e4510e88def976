"""One-stage anchor-free part detector with surface keypoints (seed 000's keypoint detector, CenterNet-style head).

Seed 000 ("Monocular 6DOF positioning and grasping of metal parts") adds keypoint heads to YOLOv7, GAM attention in
the neck's left ELAN blocks, parameter-free SimAM in the right ones, and a GeIoU keypoint-polygon loss (its Eq. 4).
Here the backbone is the shared ImageNet-pretrained EfficientNet-Lite0 (``models/encoders.py``; ultralytics needs
torchvision, which needs the 5.5 GB CUDA torch build), the neck a small top-down FPN to stride 4, and the head
anchor-free as in "Objects as Points" (Zhou et al., CenterNet): per part a centre heatmap, and at the centre cell the
box size, the sub-cell centre offset and K surface-keypoint offsets. GAM ("Global Attention Mechanism", Liu et al.)
and SimAM ("SimAM: a simple, parameter-free attention module", Yang et al.) are options on the neck levels.

Shapes: input (B, 3, H, W) float in [0, 255] RGB at ``input_scale`` times the camera resolution; outputs at stride
``out_stride`` (H/4, W/4): ``heatmap`` (B, C, h, w) logits, ``size`` (B, 2, h, w) log(box w, h / stride),
``offset`` (B, 2, h, w) centre offset in cells, ``keypoints`` (B, 2K, h, w) keypoint minus centre over sqrt(w*h)
of the box (scale-free).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from partpose.models.encoders import INPUT_MEAN, INPUT_STD, build_encoder


@dataclass(frozen=True)
class DetectorConfig:
    encoder: str = "efficientnet_lite0"
    pretrained: bool = True
    input_scale: float = 0.5  # network input = camera image x this (640x480 -> 320x240)
    out_stride: int = 4  # in network-input pixels (one cell = 8 full-resolution pixels at input_scale 0.5)
    neck_channels: int = 64
    num_keypoints: int = 9  # Catalog.keypoints: 8 FPS surface points + box centre
    attention: str = "none"  # none | simam | gam | gam+simam (seed 000: GAM on the coarse levels, SimAM on the fine)
    freeze_stem: bool = True  # no gradients for the stride-2/4 backbone blocks (the costliest backward on a CPU)
    heatmap_sigma_frac: float = 0.12  # Gaussian sigma of the centre heatmap, fraction of sqrt(w*h) of the box
    size_weight: float = 0.1
    offset_weight: float = 1.0
    keypoint_weight: float = 1.0
    geiou_weight: float = 0.0  # seed 000 Eq. 4 on the keypoint polygons (convex hulls); 0 = plain L1 only
    keypoint_radius_cells: int = 0  # keypoint offsets supervised at every cell within this Chebyshev radius of the
    # centre cell (inside the box), not only at it: 0 = CenterNet (one cell per part). The shipped det_lite0's
    # keypoint loss stayed at 0.31 for 30k crops, the level of predicting the box centre for every keypoint (0.325):
    # one supervised cell per part per crop was too little signal on a CPU budget
    crop_size: tuple[int, int] = (320, 240)  # training crop (w, h) in network-input pixels

    def replace(self, **kw) -> DetectorConfig:
        return replace(self, **kw)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> DetectorConfig:
        d = dict(d)
        if "crop_size" in d:
            d["crop_size"] = tuple(d["crop_size"])
        known = DetectorConfig.__dataclass_fields__
        return DetectorConfig(**{k: v for k, v in d.items() if k in known})


DETECTOR_PRESETS: dict[str, DetectorConfig] = {
    "det_lite0": DetectorConfig(),
    "det_lite0_seed000": DetectorConfig(attention="gam+simam", geiou_weight=1.0),
    "det_lite0_simam": DetectorConfig(attention="simam"),
    "det_lite0_kpdense": DetectorConfig(keypoint_radius_cells=2),
}


def get_detector_preset(name: str) -> DetectorConfig:
    if name not in DETECTOR_PRESETS:
        raise ValueError(f"unknown detector preset {name!r}; choose from {sorted(DETECTOR_PRESETS)}")
    return DETECTOR_PRESETS[name]


class SimAM(nn.Module):
    """Parameter-free 3D attention: weight = sigmoid(1 / E*), the inverse minimal neuron energy (SimAM, Eq. 5-6)."""

    def __init__(self, lam: float = 1e-4):
        super().__init__()
        self.lam = lam

    def forward(self, x):
        n = x.shape[2] * x.shape[3] - 1
        d = (x - x.mean(dim=(2, 3), keepdim=True)).pow(2)
        v = d.sum(dim=(2, 3), keepdim=True) / max(n, 1)
        e_inv = d / (4 * (v + self.lam)) + 0.5
        return x * torch.sigmoid(e_inv)


class GAM(nn.Module):
    """Global attention: channel MLP over the permuted features, then 7x7 spatial convolutions (GAM, Liu et al.)."""

    def __init__(self, c: int, rate: int = 4):
        super().__init__()
        self.channel = nn.Sequential(nn.Linear(c, c // rate), nn.ReLU(inplace=True), nn.Linear(c // rate, c))
        self.spatial = nn.Sequential(nn.Conv2d(c, c // rate, 7, padding=3), nn.BatchNorm2d(c // rate),
                                     nn.ReLU(inplace=True), nn.Conv2d(c // rate, c, 7, padding=3), nn.BatchNorm2d(c))

    def forward(self, x):
        att = self.channel(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        x = x * torch.sigmoid(att)
        return x * torch.sigmoid(self.spatial(x))


def _conv(cin, cout, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class KeypointDetector(nn.Module):
    """Backbone -> top-down FPN (strides 32..4) -> CenterNet heads. ``obj_ids`` fixes the heatmap channel order."""

    def __init__(self, cfg: DetectorConfig, obj_ids: list[int]):
        super().__init__()
        if cfg.out_stride != 4:
            raise ValueError("the detector's head is at stride 4")
        self.cfg = cfg
        self.obj_ids = list(obj_ids)
        self.encoder = build_encoder(cfg.encoder, cfg.pretrained, cbam=False)
        if cfg.freeze_stem:
            self.encoder.freeze_stem()
        chans = self.encoder.channels
        c = cfg.neck_channels
        self.lateral = nn.ModuleList(nn.Conv2d(ch, c, 1) for ch in chans)
        self.smooth = nn.ModuleList(_conv(c, c) for _ in chans[:-1])
        att = cfg.attention
        if att not in ("none", "simam", "gam", "gam+simam"):
            raise ValueError(f"unknown attention {att!r}")
        # seed 000: GAM where the neck aggregates (coarse levels), SimAM where it outputs (fine levels)
        self.att = nn.ModuleList([
            SimAM() if att in ("simam", "gam+simam") else nn.Identity(),  # stride 4
            SimAM() if att in ("simam", "gam+simam") else nn.Identity(),  # stride 8
            GAM(c) if att in ("gam", "gam+simam") else nn.Identity(),  # stride 16
            GAM(c) if att in ("gam", "gam+simam") else nn.Identity(),  # stride 32
        ])

        def head(cout, bias=0.0):
            h = nn.Sequential(_conv(c, c), nn.Conv2d(c, cout, 1))
            nn.init.constant_(h[-1].bias, bias)
            return h

        self.heatmap = head(len(self.obj_ids), bias=-math.log((1 - 0.01) / 0.01))  # prior 0.01 (focal loss init)
        self.size = head(2, bias=1.0)
        self.offset = head(2, bias=0.5)
        self.keypoints = head(2 * cfg.num_keypoints)

    def forward(self, x):
        x = (x - INPUT_MEAN) / INPUT_STD
        feats = self.encoder(x)
        y = self.att[3](self.lateral[3](feats[3]))
        for lvl in (2, 1, 0):
            lat = self.lateral[lvl](feats[lvl])
            y = F.interpolate(y, size=lat.shape[-2:], mode="nearest") + lat
            y = self.att[lvl](self.smooth[lvl](y))
        return {"heatmap": self.heatmap(y), "size": self.size(y), "offset": self.offset(y),
                "keypoints": self.keypoints(y)}


def save_detector_weights(path, model: KeypointDetector, extra: dict | None = None) -> None:
    from partpose.data.io import atomic_path

    blob = {"family": "detector", "config": model.cfg.to_dict(), "obj_ids": model.obj_ids,
            "state_dict": model.state_dict(), **(extra or {})}
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)


def load_detector_weights(path, map_location="cpu") -> KeypointDetector:
    from pathlib import Path

    from partpose.errors import InputError

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: detector weights not found")
    blob = torch.load(p, map_location=map_location, weights_only=False)
    if not isinstance(blob, dict) or blob.get("family") != "detector":
        raise InputError(f"{p}: not partpose detector weights (family {blob.get('family') if isinstance(blob, dict) else None!r})")
    cfg = DetectorConfig.from_dict(blob["config"]).replace(pretrained=False)
    model = KeypointDetector(cfg, blob["obj_ids"])
    model.load_state_dict(blob["state_dict"])
    model.eval()
    model.meta = {k: v for k, v in blob.items() if k not in ("state_dict",)}
    return model
