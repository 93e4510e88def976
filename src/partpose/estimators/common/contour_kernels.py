"""Compiled (numba) loop of the correspondence-line measurements (``contour.measure_lines``): per line, the
distribution over the contour position from the samples' foreground posteriors (the SRT3D line model, Stoiber et
al., "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World"). ``cache=True``: compiled once
per machine, then loaded."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def contour_moments(pf, hstep, d):
    """Mean and variance (in steps) of each line's contour-position distribution: ``pf`` (N, S) foreground
    posteriors of the line samples, ``hstep`` (D, S) P(foreground | sample, contour at ``d[k]``) (the smoothed
    step), ``d`` (D,) the candidate positions. p(d) is proportional to prod_s (pf h + (1 - pf)(1 - h)) (each
    factor floored at 1e-12), normalised over d. Returns (N,) mean, (N,) variance (E[d^2] - mean^2)."""
    n, S = pf.shape
    D = hstep.shape[0]
    mean = np.zeros(n)
    var = np.zeros(n)
    logp = np.empty(D)
    for i in range(n):
        top = -np.inf
        for k in range(D):
            s = 0.0
            for j in range(S):
                like = pf[i, j] * hstep[k, j] + (1.0 - pf[i, j]) * (1.0 - hstep[k, j])
                s += np.log(max(like, 1e-12))
            logp[k] = s
            if s > top:
                top = s
        z = 0.0
        m1 = 0.0
        m2 = 0.0
        for k in range(D):
            p = np.exp(logp[k] - top)
            z += p
            m1 += p * d[k]
            m2 += p * d[k] * d[k]
        mean[i] = m1 / z
        var[i] = m2 / z - (m1 / z) ** 2
    return mean, var
