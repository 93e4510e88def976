"""PVNet-style multi-object keypoint-voting network (seeds 001, 002).

One encoder-decoder with skip connections predicts at stride ``out_stride`` (4) of its input:

- ``seg``: (B, 1 + n_obj, h, w) class logits, channel 0 = background, channel i = ``obj_ids[i - 1]``;
- ``vec``: (B, n_obj, K, 2, h, w) per-pixel unit vectors (dx, dy) pointing from the pixel to each of the object's
  K = 9 keypoints (8 FPS surface keypoints + centre).

Attention (by config): CBAM after the encoder stages (seed 001, CB-PVNet) and/or additive attention gates on the
decoder skips (seed 002). Losses: softmax cross-entropy for the classes and smooth-L1 or Huber (seed 002) for
the vectors on object pixels, only on the channels of the pixel's own object.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from partpose.models.blocks import AttentionGate, ConvBNReLU, SeparableConv
from partpose.models.config import ConfigMixin
from partpose.models.encoders import INPUT_MEAN, INPUT_STD, build_encoder


@dataclass(frozen=True)
class KeypointNetConfig(ConfigMixin):
    """Architecture + training-resolution settings (saved in every checkpoint)."""

    name: str = "lite0"
    encoder: str = "efficientnet_lite0"  # or "resnet18"
    pretrained: bool = True
    cbam: bool = False  # CBAM in the encoder stages (seed 001)
    gates: bool = False  # attention gates on the decoder skips (seed 002)
    decoder_channels: tuple[int, int, int] = (96, 64, 48)  # at strides 16, 8, 4
    head_channels: int = 48
    freeze_stem: bool = False  # freeze the pretrained stem + stride-2/4 blocks (saves their backward on CPU)
    n_keypoints: int = 9  # 8 FPS + centre
    vector_loss: str = "smooth_l1"  # or "huber" (seed 002)
    loss_beta: float = 1.0  # smooth-L1 beta / Huber delta
    vec_weight: float = 1.0
    seg_weight: float = 1.0
    # resolution: the whole image is resized by `input_scale` at inference; training uses crops of the
    # rescaled image of `crop_size` (w, h) pixels (fully convolutional, so any size divisible by 32 works)
    input_scale: float = 0.5
    crop_size: tuple[int, int] = (160, 128)
    out_stride: int = 4
    # zoom-in mode (docs/keypoint.md "Zoom-in crops"; train/zoom_data.py, estimators/coarse/keypoint_zoom.py): one detection
    # per input, a square of side zoom_pad_scale x the box's longer side (>= zoom_min_side_px) cut from the FULL-
    # resolution image and resized to crop_size (input_scale unused); training jitters the box centre by
    # U(-/+ zoom_shift) x box w/h, the side by U(1 -/+ zoom_scale) and the angle by U(-/+ zoom_rot_deg)
    zoom: bool = False
    zoom_pad_scale: float = 1.2
    zoom_min_side_px: float = 32.0
    zoom_shift: float = 0.1
    zoom_scale: float = 0.15
    zoom_rot_deg: float = 15.0



#: Named presets. Every preset trains 2 steps on a tiny fixture in tests/train.
PRESETS: dict[str, KeypointNetConfig] = {
    "lite0": KeypointNetConfig(name="lite0", freeze_stem=True),
    "lite0_cbam": KeypointNetConfig(name="lite0_cbam", cbam=True, freeze_stem=True),
    "lite0_gates": KeypointNetConfig(name="lite0_gates", gates=True, vector_loss="huber", freeze_stem=True),
    "lite0_cbam_gates": KeypointNetConfig(name="lite0_cbam_gates", cbam=True, gates=True, vector_loss="huber",
                                          freeze_stem=True),
    "resnet18": KeypointNetConfig(name="resnet18", encoder="resnet18", pretrained=False),
    "resnet18_cbam": KeypointNetConfig(name="resnet18_cbam", encoder="resnet18", pretrained=False, cbam=True),
    # 192 px crops, box x 1.2: one stride-4 cell is 1.95 full-res px for LM-O's median box (78 px)
    "lite0_zoom": KeypointNetConfig(name="lite0_zoom", freeze_stem=True, zoom=True, input_scale=1.0,
                                    crop_size=(192, 192)),
}


def get_preset(name: str) -> KeypointNetConfig:
    if name not in PRESETS:
        from partpose.errors import InputError

        raise InputError(f"unknown model preset {name!r}; choose from {', '.join(PRESETS)}")
    return PRESETS[name]


class KeypointNet(nn.Module):
    def __init__(self, config: KeypointNetConfig, obj_ids: list[int]):
        super().__init__()
        self.config = config
        self.obj_ids = [int(o) for o in obj_ids]
        n_obj, k = len(self.obj_ids), config.n_keypoints
        self.encoder = build_encoder(config.encoder, config.pretrained, config.cbam)
        if config.freeze_stem:
            self.encoder.freeze_stem()
        c4, c8, c16, c32 = self.encoder.channels
        d16, d8, d4 = config.decoder_channels
        self.lat32 = ConvBNReLU(c32, d16, 1)
        self.gates = (
            nn.ModuleList([AttentionGate(c16, d16), AttentionGate(c8, d16), AttentionGate(c4, d8)])
            if config.gates else None
        )
        self.dec16 = SeparableConv(d16 + c16, d16)
        self.dec8 = SeparableConv(d16 + c8, d8)
        self.dec4 = SeparableConv(d8 + c4, d4)
        self.head = ConvBNReLU(d4, config.head_channels, 3)
        self.seg_out = nn.Conv2d(config.head_channels, 1 + n_obj, 1)
        self.vec_out = nn.Conv2d(config.head_channels, n_obj * k * 2, 1)
        self.register_buffer("mean", torch.tensor(INPUT_MEAN), persistent=False)
        self.register_buffer("std", torch.tensor(INPUT_STD), persistent=False)

    @property
    def n_obj(self) -> int:
        return len(self.obj_ids)

    def _up_cat(self, x, skip, gate):
        x_up = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        if gate is not None:
            skip = gate(skip, x)
        return torch.cat([x_up, skip], dim=1)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """``image``: (B, 3, H, W) float RGB in [0, 255] (or uint8), H and W divisible by 32."""
        x = (image.float() - self.mean) / self.std
        f4, f8, f16, f32 = self.encoder(x)
        g = self.gates
        y = self.lat32(f32)
        y = self.dec16(self._up_cat(y, f16, g[0] if g else None))
        y = self.dec8(self._up_cat(y, f8, g[1] if g else None))
        y = self.dec4(self._up_cat(y, f4, g[2] if g else None))
        y = self.head(y)
        seg = self.seg_out(y)
        vec = self.vec_out(y)
        b, _, h, w = vec.shape
        return {"seg": seg, "vec": vec.view(b, self.n_obj, self.config.n_keypoints, 2, h, w)}


def keypoint_losses(out: dict, labels: torch.Tensor, vectors: torch.Tensor, config: KeypointNetConfig,
                    weight_mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """``labels``: (B, h, w) long in 0..n_obj (0 = background, -1 = ignore); ``vectors``: (B, K, 2, h, w) unit
    vectors to the keypoints of the pixel's own object (anything on background pixels)."""
    seg, vec = out["seg"], out["vec"]
    seg_loss = F.cross_entropy(seg.float(), labels, ignore_index=-1)
    fg = labels > 0
    n_fg = fg.sum()
    if n_fg == 0:
        vec_loss = vec.sum() * 0.0
    else:
        b, n_obj, k, _, h, w = vec.shape
        idx = (labels.clamp(min=1) - 1).view(b, 1, 1, 1, h, w).expand(b, 1, k, 2, h, w)
        pred = vec.gather(1, idx).squeeze(1).float()  # (B, K, 2, h, w)
        m = fg.view(b, 1, 1, h, w).float()
        if config.vector_loss == "huber":
            el = F.huber_loss(pred, vectors, reduction="none", delta=config.loss_beta)
        elif config.vector_loss == "smooth_l1":
            el = F.smooth_l1_loss(pred, vectors, reduction="none", beta=config.loss_beta)
        else:
            raise ValueError(f"unknown vector_loss {config.vector_loss!r}")
        vec_loss = (el * m).sum() / (n_fg * k * 2)
    total = config.seg_weight * seg_loss + config.vec_weight * vec_loss
    return {"loss": total, "seg": seg_loss.detach(), "vec": vec_loss.detach()}


def pad_to_multiple(image: torch.Tensor, multiple: int = 32) -> torch.Tensor:
    """Zero-pad (B, C, H, W) on the right/bottom so H and W are multiples of ``multiple``."""
    h, w = image.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        image = F.pad(image, (0, pw, 0, ph))
    return image


def save_weights(path, model: KeypointNet, keypoints: dict[int, list], extra: dict | None = None,
                 half: bool = True) -> None:
    """Inference weights: state dict (fp16 by default) + config + obj_ids + the keypoints (mm) it was trained on."""
    from partpose.data.io import atomic_path

    sd = {k: (v.half() if half and v.is_floating_point() else v) for k, v in model.state_dict().items()}
    payload = {"format": "partpose.keypointnet/1", "config": model.config.to_dict(), "obj_ids": model.obj_ids,
               "keypoints": {int(k): [list(map(float, p)) for p in v] for k, v in keypoints.items()},
               "state_dict": sd, "extra": extra or {}}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_network(path, kind: str, marker: str, config_cls, model_cls, map_location="cpu"):
    """Load a partpose weights file or training checkpoint -> (``model_cls`` in eval mode, float32; payload).

    Clear InputErrors for a missing file, an unreadable one, or one whose state dict lacks ``marker`` (a
    parameter only this network has; ``kind`` names it in the message)."""
    from pathlib import Path

    from partpose.errors import InputError

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: weights file not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise InputError(f"{path}: not a partpose weights file ({type(e).__name__}: {e})") from None
    sd = (payload.get("state_dict") or payload.get("model") or {}) if isinstance(payload, dict) else {}
    if not isinstance(payload, dict) or "config" not in payload or marker not in sd:
        raise InputError(f"{path}: not a partpose {kind} weights file")
    cfg = config_cls.from_dict(payload["config"]).replace(pretrained=False)
    model = model_cls(cfg, payload["obj_ids"])
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in sd.items()})
    model.eval()
    return model, payload


def load_weights(path, map_location="cpu") -> tuple[KeypointNet, dict]:
    """-> (model in eval mode, float32; payload). Accepts inference weights or a training checkpoint."""
    return load_network(path, "keypoint-network", "vec_out.weight", KeypointNetConfig, KeypointNet, map_location)
