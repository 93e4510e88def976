"""Torch networks. ``KeypointNet``: PVNet-style segmentation + keypoint vector fields (see docs/keypoint.md)."""

from partpose.models.pvnet import (
    PRESETS,
    KeypointNet,
    KeypointNetConfig,
    get_preset,
    keypoint_losses,
    load_weights,
    save_weights,
)

__all__ = ["PRESETS", "KeypointNet", "KeypointNetConfig", "get_preset", "keypoint_losses", "load_weights",
           "save_weights"]
