"""Patch sampling: sizes, value range, box-centred crops, input errors."""

import numpy as np
import pytest

from partpose.errors import InputError
from partpose.realism.patches import PatchSampler, real_image_paths, subset, synthetic_image_paths


def test_box_centred_patches_cover_the_box():
    im = np.zeros((120, 160, 3), np.uint8)
    im[80:100, 120:150] = 255  # the "pasted part", far from the centre
    s = PatchSampler([im], [[(120, 80, 30, 20)]], patch_px=32, seed=0, box_fraction=1.0)
    b = s.batch(16)
    assert b.shape == (16, 3, 32, 32) and b.dtype == np.float32
    assert b.min() == -1.0 and b.max() == 1.0
    assert all((p > 0).any() for p in b)  # every crop contains part of the box
    with pytest.raises(InputError, match="smaller"):
        PatchSampler([im[:20]], [[]], patch_px=32)


def test_paths_and_subset(tmp_path):
    with pytest.raises(InputError, match="not found"):
        real_image_paths(tmp_path / "nope")
    with pytest.raises(InputError, match="no BOP images"):
        synthetic_image_paths(tmp_path)
    paths = list(range(10))
    a, b = subset(paths, 4, seed=0), subset(paths, 4, seed=0)
    assert a == b and len(a) == 4 and a == sorted(a) and subset(paths, 0, 0) == paths
