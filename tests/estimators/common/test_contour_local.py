"""Local colour histograms of the region term (``contour.local_posteriors``)."""

import numpy as np

from partpose.estimators.common.contour import LineConfig, local_posteriors, measure_lines

RED, BLUE = (200, 30, 30), (30, 30, 200)


def swapped_lines(n=80, L=8):
    """Lines whose inside half is red and outside blue on the first half of the contour, swapped on the second:
    one global histogram cannot tell the part from the background, local ones can."""
    cols = np.zeros((n, 2 * L, 3), np.uint8)
    for i in range(n):
        a, b = (RED, BLUE) if i < n // 2 else (BLUE, RED)
        cols[i, :L], cols[i, L:] = a, b
    inside = np.ones((n, 2 * L), bool)
    fg_half = np.zeros((n, 2 * L), bool)
    fg_half[:, :L] = True
    return cols, inside, fg_half


def test_local_histograms_separate_what_a_global_one_cannot():
    cols, inside, fg_half = swapped_lines()
    pf = local_posteriors(cols, inside, fg_half, window=5, bins=8, prior=20.0)
    far = np.r_[10:30, 50:70]  # lines whose window does not reach the other half
    assert pf[far][:, :8].min() > 0.7 and pf[far][:, 8:].max() < 0.3
    pg = local_posteriors(cols, inside, fg_half, window=1000, bins=8, prior=20.0)  # window = all lines: global
    assert np.allclose(pg, 0.5, atol=0.02)


def test_local_histograms_give_contour_measurements_where_global_ones_are_flat():
    """The same two-coloured scene as an image: the contour of a square, red inside / blue outside on the left,
    swapped on the right; lines started 3 px outside the true contour must find it with local histograms."""
    img = np.zeros((200, 200, 3), np.uint8)
    img[:, :100] = BLUE
    img[:, 100:] = RED
    img[60:140, 60:100] = RED
    img[60:140, 100:140] = BLUE
    ys = np.linspace(65, 135, 20)
    centres = np.concatenate([np.stack([np.full(20, 57.0), ys], 1), np.stack([np.full(20, 143.0), ys[::-1]], 1)])
    normals = np.concatenate([np.tile([-1.0, 0.0], (20, 1)), np.tile([1.0, 0.0], (20, 1))])
    loc = measure_lines(img, centres, normals, 1.0, LineConfig(local_window=4))
    glo = measure_lines(img, centres, normals, 1.0, LineConfig())
    assert loc.valid.sum() >= 30
    # the contour is 3 px inside the projected one; histograms from the lines' own halves pull the estimate
    # towards the projected contour (part of the inside half is background), so one step finds most of it
    for side in (slice(0, 20), slice(20, 40)):
        assert loc.valid[side].sum() >= 15
        assert -3.5 < np.median(loc.mean_px[side][loc.valid[side]]) < -1.5
    # one global model fits the red-inside half and reads the other half the wrong way (outwards)
    assert np.median(glo.mean_px[20:40][glo.valid[20:40]]) > 1.0
