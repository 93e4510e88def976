"""Compiled (numba) loops of the per-frame scene preparation (``scene.py``): the robust table-plane refinement's
weighted moments. ``cache=True``: compiled once per machine (``projective.compile_kernels``),
then loaded."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def tukey_plane_moments(P, origin, n, d, c_mm):
    """Tukey-biweight moments of the points' distances to the plane ``n . p + d = 0``: weights
    w = (1 - (r / c)^2)^2 for |r| < ``c_mm``, else 0. ``P`` (N, 3) mm, sums taken about ``origin`` (3,) (no
    cancellation at 1 m). Returns (sum w, sum w (p - o) (3,), sum w (p - o)(p - o)^T (3, 3))."""
    sw = 0.0
    s = np.zeros(3)
    S = np.zeros((3, 3))
    inv = 1.0 / c_mm
    for i in range(P.shape[0]):
        x, y, z = P[i, 0], P[i, 1], P[i, 2]
        r = (n[0] * x + n[1] * y + n[2] * z + d) * inv
        if -1.0 < r < 1.0:
            u = 1.0 - r * r
            w = u * u
            x -= origin[0]
            y -= origin[1]
            z -= origin[2]
            sw += w
            s[0] += w * x
            s[1] += w * y
            s[2] += w * z
            S[0, 0] += w * x * x
            S[0, 1] += w * x * y
            S[0, 2] += w * x * z
            S[1, 1] += w * y * y
            S[1, 2] += w * y * z
            S[2, 2] += w * z * z
    S[1, 0] = S[0, 1]
    S[2, 0] = S[0, 2]
    S[2, 1] = S[1, 2]
    return sw, s, S
