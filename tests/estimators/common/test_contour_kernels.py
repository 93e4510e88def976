"""The compiled contour-position moments of the correspondence lines (``contour_kernels.contour_moments``) against
the numpy formula they replace, and a closed form: a sharp edge at a known sample gives that position."""

import numpy as np

from partpose.estimators.common.contour_kernels import contour_moments


def _numpy_moments(pf, hstep, d):
    like = pf[:, None, :] * hstep[None] + (1 - pf[:, None, :]) * (1 - hstep[None])
    logp = np.log(np.maximum(like, 1e-12)).sum(axis=2)
    logp -= logp.max(axis=1, keepdims=True)
    p = np.exp(logp)
    p /= p.sum(axis=1, keepdims=True)
    mean = p @ d
    return mean, p @ d**2 - mean**2


def test_moments_equal_the_numpy_formula():
    rng = np.random.default_rng(0)
    L = 8
    x = np.arange(2 * L) - L + 0.5
    d = np.arange(-L + 1, L).astype(np.float64)
    hstep = 0.5 - 0.36 * np.tanh((x[None, :] - d[:, None]) / 1.0)
    pf = rng.uniform(0, 1, (300, 2 * L))
    pf[:5] = 0.5  # uninformative lines: a flat distribution
    pf[5:10] = np.where(x < 0, 1.0, 0.0)  # certain ones (factors floored at 1e-12)
    mean, var = contour_moments(pf, hstep, d)
    want_mean, want_var = _numpy_moments(pf, hstep, d)
    assert mean.shape == (300,) and np.allclose(mean, want_mean, atol=1e-9) and np.allclose(var, want_var, atol=1e-9)
    assert np.allclose(mean[:5], 0.0) and np.allclose(var[:5], d.var())


def test_a_sharp_edge_is_found_where_it_is():
    L = 8
    x = np.arange(2 * L) - L + 0.5
    d = np.arange(-L + 1, L).astype(np.float64)
    hstep = 0.5 - 0.45 * np.tanh((x[None, :] - d[:, None]) / 1.0)
    for edge in (-3, 0, 4):
        pf = np.where(x < edge, 0.95, 0.05)[None]  # foreground up to the edge, background beyond
        mean, var = contour_moments(pf, hstep, d)
        assert abs(mean[0] - edge) < 0.05 and var[0] < 1.0 < d.var()  # peaked (flat: 18.7 steps^2)
