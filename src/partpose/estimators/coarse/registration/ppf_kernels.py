"""Compiled (numba) inner loops of point-pair-feature voting and pose clustering (``ppf.py``).

The numpy versions built every (scene pair x model pair) vote as arrays and took 0.4 s per object on the LM-O
frame; these loops vote per scene reference point into one reused accumulator. They compute the same quantised
features, votes and peaks as the numpy code they replace (Drost, Ulrich, Navab and Ilic, "Model Globally, Match
Locally: Efficient and Robust 3D Object Recognition"): the accumulator peak is the first maximum in (model
reference, alpha bin) order, as ``argmax`` took it. ``cache=True``: compiled once per machine, then loaded.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

# OpenMP (libgomp, installed by scripts/setup.sh) before TBB: the TBB on PyPI is too old for numba and warns
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


@njit(cache=True, nogil=True)
def _quant(c, bins):
    """Angle bin of a cosine: arccos(clip(c)) / pi * bins, floored, at most bins - 1."""
    if c > 1.0:
        c = 1.0
    elif c < -1.0:
        c = -1.0
    b = int(np.arccos(c) / np.pi * bins)
    return min(b, bins - 1)


@njit(cache=True, nogil=True)
def _quant_lut(c, lut, bins):
    """``_quant(c, bins)`` from the table ``angle_lut`` made: the bin of c's table cell where the whole cell (and
    its neighbours) lies in one bin, ``_quant`` itself in the few cells at a bin edge -- the same bin, without an
    arccos for ~99 % of the cosines (an arccos costs ~14x the look-up; the voting loop takes three per pair)."""
    m = lut.shape[0]
    i = int((c + 1.0) * (0.5 * (m - 1)))
    if i < 0:
        i = 0
    elif i >= m:
        i = m - 1
    b = lut[i]
    if b < 0:
        return _quant(c, bins)
    return b


def angle_lut(bins: int, cells: int = 4096) -> np.ndarray:
    """(cells,) int64 for ``_quant_lut``: cell i covers the cosines [-1 + 2 i / (cells - 1), -1 + 2 (i + 1) / (cells
    - 1)); its ``_quant`` bin where that cell and both neighbours lie in one bin, else -1 (computed exactly there)."""
    edge = -1.0 + 2.0 * np.arange(-1, cells + 2) / (cells - 1)  # edge[j + 1]: where cell j starts, j = -1 .. cells + 1
    q = np.minimum((np.arccos(np.clip(edge, -1.0, 1.0)) / np.pi * bins).astype(np.int64), bins - 1)
    # arccos is monotone: one bin from the start of cell i - 1 to the end of cell i + 1 means one bin in all three
    return np.where(q[:cells] == q[3:], q[1 : cells + 1], -1).astype(np.int64)


@njit(cache=True, nogil=True, parallel=True)
def vote(S, N, refs, Rs, ts, cell_of, order, cell_start, dims, lo, cell_mm, radius_mm, d_step, a_bins,
         table_start, m_ref, m_alpha, n_model, alpha_bins, n_chunks, lut):
    """Per scene reference ``refs[k]``: the peak (model ref, alpha bin, votes) of its accumulator.

    ``S``, ``N`` (P, 3) scene points / unit normals (mm); ``Rs``, ``ts`` (K, 3, 3) / (K, 3) the transforms taking
    each reference to the origin with its normal along +x; the scene points bucketed in a dense grid (``cell_of``
    (P,) linear cell, ``order`` points sorted by cell, ``cell_start`` (C + 1,), ``dims`` (3,), ``lo`` (3,) mm,
    ``cell_mm`` >= ``radius_mm``); the model table: pairs with feature key ``k`` at ``table_start[k] ..
    table_start[k + 1]`` with their reference's first accumulator cell ``m_ref`` (model ref x ``alpha_bins``) and
    their angle ``m_alpha`` in alpha bins (radians x ``alpha_bins`` / 2 pi; ``PpfModel.vote_arrays``: a multiply
    per table entry saved in the innermost loop). Returns (K,) int64 model ref,
    (K,) int64 alpha bin, (K,) int64 votes. The references are split into ``n_chunks`` chunks voted in parallel
    threads, each with its own accumulator (the result does not depend on the split). ``lut``: ``angle_lut(a_bins)``
    (the angle bins without an arccos)."""
    K = refs.shape[0]
    best_m = np.zeros(K, np.int64)
    best_a = np.zeros(K, np.int64)
    best_v = np.zeros(K, np.int64)
    per = (K + n_chunks - 1) // n_chunks
    for ch in prange(n_chunks):
        _vote_range(S, N, refs, Rs, ts, order, cell_start, dims, lo, cell_mm, radius_mm, d_step, a_bins,
                    table_start, m_ref, m_alpha, n_model, alpha_bins, ch * per, min(K, (ch + 1) * per),
                    best_m, best_a, best_v, lut)
    return best_m, best_a, best_v


@njit(cache=True, nogil=True)
def _vote_range(S, N, refs, Rs, ts, order, cell_start, dims, lo, cell_mm, radius_mm, d_step, a_bins,
                table_start, m_ref, m_alpha, n_model, alpha_bins, k0, k1, best_m, best_a, best_v, lut):
    """``vote`` for the references ``k0 .. k1``, written into ``best_*``."""
    acc = np.zeros(n_model * alpha_bins, np.int32)
    n_keys = table_start.shape[0] - 1
    to_bins = alpha_bins / (2.0 * np.pi)
    r2 = radius_mm * radius_mm
    for k in range(k0, k1):
        s = refs[k]
        px, py, pz = S[s, 0], S[s, 1], S[s, 2]
        nx, ny, nz = N[s, 0], N[s, 1], N[s, 2]
        cx = int((px - lo[0]) / cell_mm)
        cy = int((py - lo[1]) / cell_mm)
        cz = int((pz - lo[2]) / cell_mm)
        vmax = 0
        for ix in range(max(cx - 1, 0), min(cx + 2, dims[0])):
            for iy in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                for iz in range(max(cz - 1, 0), min(cz + 2, dims[2])):
                    c = (ix * dims[1] + iy) * dims[2] + iz
                    for q in range(cell_start[c], cell_start[c + 1]):
                        j = order[q]
                        if j == s:
                            continue
                        dx, dy, dz = S[j, 0] - px, S[j, 1] - py, S[j, 2] - pz
                        dd = dx * dx + dy * dy + dz * dz
                        if dd > r2:
                            continue
                        dn = np.sqrt(dd)
                        inv = 1.0 / max(dn, 1e-9)
                        ux, uy, uz = dx * inv, dy * inv, dz * inv
                        f1 = _quant_lut(nx * ux + ny * uy + nz * uz, lut, a_bins)
                        f2 = _quant_lut(N[j, 0] * ux + N[j, 1] * uy + N[j, 2] * uz, lut, a_bins)
                        f3 = _quant_lut(nx * N[j, 0] + ny * N[j, 1] + nz * N[j, 2], lut, a_bins)
                        fd = int(dn / d_step)
                        key = ((fd * a_bins + f1) * a_bins + f2) * a_bins + f3
                        if key >= n_keys:
                            continue
                        b0, b1 = table_start[key], table_start[key + 1]
                        if b0 == b1:
                            continue
                        # the partner in the reference's aligned frame: angle about +x
                        u1 = Rs[k, 1, 0] * S[j, 0] + Rs[k, 1, 1] * S[j, 1] + Rs[k, 1, 2] * S[j, 2] + ts[k, 1]
                        u2 = Rs[k, 2, 0] * S[j, 0] + Rs[k, 2, 1] * S[j, 1] + Rs[k, 2, 2] * S[j, 2] + ts[k, 2]
                        a_s = np.arctan2(-u2, u1) * to_bins
                        for b in range(b0, b1):
                            # (m_alpha - a_s) mod 2 pi, in bins: both angles lie in [-pi, pi], so one wrap (no fmod)
                            a = m_alpha[b] - a_s
                            if a < 0.0:
                                a += alpha_bins
                            ab = int(a)
                            if ab >= alpha_bins:
                                ab -= alpha_bins
                            i = m_ref[b] + ab
                            acc[i] += 1
                            if acc[i] > vmax:
                                vmax = acc[i]
        if vmax > 0:
            for i in range(acc.shape[0]):  # the first maximum, as argmax
                if acc[i] == vmax:
                    best_m[k] = i // alpha_bins
                    best_a[k] = i % alpha_bins
                    break
            acc[:] = 0
        best_v[k] = vmax


@njit(cache=True, nogil=True)
def cluster(Rs, ts, votes, sym_R, sym_t, t_tol_mm, cos_r):
    """Greedy pose clustering over hypotheses sorted by votes (most first): each unassigned hypothesis seeds a
    cluster that every unassigned hypothesis within ``t_tol_mm`` and ``cos_r`` (cosine of the angle) of it -- or of
    it composed with a symmetry ``(sym_R[s], sym_t[s])`` -- joins. Returns (C,) seed indices and (C,) summed votes,
    in seed order."""
    n = Rs.shape[0]
    n_sym = sym_R.shape[0]
    assigned = np.full(n, -1, np.int64)
    seeds = np.empty(n, np.int64)
    weight = np.zeros(n, np.float64)
    n_seeds = 0
    Ri = np.empty((3, 3))
    ti = np.empty(3)
    t2 = t_tol_mm * t_tol_mm
    for i in range(n):
        if assigned[i] >= 0:
            continue
        for s in range(n_sym):
            for a in range(3):
                ti[a] = ts[i, a] + Rs[i, a, 0] * sym_t[s, 0] + Rs[i, a, 1] * sym_t[s, 1] + Rs[i, a, 2] * sym_t[s, 2]
                for b in range(3):
                    Ri[a, b] = Rs[i, a, 0] * sym_R[s, 0, b] + Rs[i, a, 1] * sym_R[s, 1, b] + Rs[i, a, 2] * sym_R[s, 2, b]
            for j in range(i, n):
                if assigned[j] >= 0:
                    continue
                dx, dy, dz = ts[j, 0] - ti[0], ts[j, 1] - ti[1], ts[j, 2] - ti[2]
                if dx * dx + dy * dy + dz * dz >= t2:
                    continue
                tr = 0.0
                for a in range(3):
                    for b in range(3):
                        tr += Rs[j, a, b] * Ri[a, b]
                if (tr - 1.0) / 2.0 > cos_r:
                    assigned[j] = n_seeds
                    weight[n_seeds] += votes[j]
        seeds[n_seeds] = i
        n_seeds += 1
    return seeds[:n_seeds], weight[:n_seeds]
