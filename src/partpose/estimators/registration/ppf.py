"""Point-pair-feature (PPF) voting (Drost, Ulrich, Navab and Ilic, "Model Globally, Match Locally: Efficient and
Robust 3D Object Recognition") -- the mask-free hypothesis generator of the registration estimator: every oriented model point pair ``(m1, m2)`` is hashed by ``F = (|d|, angle(n1, d), angle(n2, d),
angle(n1, n2))``; scene reference points pair up with their neighbours, look up the model pairs with the same
quantised ``F`` and vote for (model reference point, rotation ``alpha`` about the reference normal). Each scene
reference's vote peak is a pose ``T_s^-1 Rx(alpha) T_m``. Numpy only (vectorised, chunked), mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class PpfConfig:
    """Quantisation and voting."""

    dist_step_frac_d: float = 0.05  # distance bin = this fraction of the diameter
    angle_bins: int = 15  # bins for the three angles in [0, pi] (12 degrees)
    alpha_bins: int = 30  # bins for the rotation about the reference normal (12 degrees)
    model_voxel_frac_d: float = 0.04  # model (and scene) sampling = this fraction of the diameter
    ref_step: int = 4  # every n-th scene point is a reference point
    max_dist_frac_d: float = 1.0  # pairs up to this fraction of the diameter
    chunk: int = 64  # scene references voted at once (memory)


def _align_to_x(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (N, 3, 3) taking each normal ``n`` to +x, and translations putting ``p`` at the origin."""
    x = np.array([1.0, 0.0, 0.0])
    axis = np.cross(n, x)
    s = np.linalg.norm(axis, axis=1)
    c = n @ x
    k = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([0.0, 0.0, 1.0]))
    ang = np.arctan2(s, c)
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    R = np.eye(3) + np.sin(ang)[:, None, None] * K + (1 - np.cos(ang))[:, None, None] * (K @ K)
    t = -np.einsum("nij,nj->ni", R, p)
    return R, t


def _features(p1, n1, p2, n2, d_step, a_bins):
    d = p2 - p1
    dn = np.linalg.norm(d, axis=1)
    du = d / np.maximum(dn, 1e-9)[:, None]

    def q(a):
        return np.minimum((np.arccos(np.clip(a, -1, 1)) / np.pi * a_bins).astype(np.int64), a_bins - 1)

    f1 = q(np.einsum("ij,ij->i", n1, du))
    f2 = q(np.einsum("ij,ij->i", n2, du))
    f3 = q(np.einsum("ij,ij->i", n1, n2))
    fd = (dn / d_step).astype(np.int64)
    return ((fd * a_bins + f1) * a_bins + f2) * a_bins + f3, dn


def _alpha(R, t, p2):
    """Angle about +x that brings the aligned partner point into the x-y half-plane y > 0."""
    u = np.einsum("nij,nj->ni", R, p2) + t
    return np.arctan2(-u[:, 2], u[:, 1])


class PpfModel:
    """The hashed pair table of one CAD model (points/normals in the object frame, mm)."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, diameter: float, config: PpfConfig = PpfConfig()):
        self.config = config
        self.diameter = float(diameter)
        self.points = np.asarray(points, np.float64)
        self.normals = np.asarray(normals, np.float64)
        n = len(self.points)
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        i, j = i.ravel(), j.ravel()
        keep = i != j
        i, j = i[keep], j[keep]
        self.d_step = config.dist_step_frac_d * self.diameter
        key, dn = _features(self.points[i], self.normals[i], self.points[j], self.normals[j], self.d_step,
                            config.angle_bins)
        ok = dn <= config.max_dist_frac_d * self.diameter
        i, j, key = i[ok], j[ok], key[ok]
        self.R, self.t = _align_to_x(self.points, self.normals)
        alpha = _alpha(self.R[i], self.t[i], self.points[j])
        order = np.argsort(key, kind="stable")
        self.keys = key[order]
        self.ref = i[order].astype(np.int32)
        self.alpha = alpha[order]

    def match(self, scene_pts: np.ndarray, scene_nrm: np.ndarray, max_refs: int | None = None,
              rng: np.random.Generator | None = None) -> list[tuple[Pose, int]]:
        """Vote with every ``ref_step``-th scene point; one (cam_from_obj, votes) per reference, most votes first."""
        from scipy.spatial import cKDTree

        c = self.config
        S = np.asarray(scene_pts, np.float64)
        N = np.asarray(scene_nrm, np.float64)
        if len(S) < 3:
            return []
        refs = np.arange(0, len(S), max(1, c.ref_step))
        if max_refs is not None and len(refs) > max_refs:
            rng = rng or np.random.default_rng(0)
            refs = np.sort(rng.choice(refs, max_refs, replace=False))
        tree = cKDTree(S)
        Rs, ts = _align_to_x(S[refs], N[refs])
        M, A = len(self.points), c.alpha_bins
        out = []
        for c0 in range(0, len(refs), c.chunk):
            rr = refs[c0 : c0 + c.chunk]
            nb = tree.query_ball_point(S[rr], c.max_dist_frac_d * self.diameter)
            li = np.concatenate([np.full(len(b), k) for k, b in enumerate(nb)]).astype(np.int64)
            j = np.concatenate([np.asarray(b, np.int64) for b in nb])
            s_idx = rr[li]
            keep = j != s_idx
            li, j, s_idx = li[keep], j[keep], s_idx[keep]
            if len(j) == 0:
                continue
            key, _ = _features(S[s_idx], N[s_idx], S[j], N[j], self.d_step, c.angle_bins)
            a_s = _alpha(Rs[c0 + li], ts[c0 + li], S[j])
            lo = np.searchsorted(self.keys, key, "left")
            hi = np.searchsorted(self.keys, key, "right")
            cnt = hi - lo
            tot = int(cnt.sum())
            if tot == 0:
                continue
            rep = np.repeat(np.arange(len(key)), cnt)
            idx = np.repeat(lo, cnt) + (np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt))
            a = self.alpha[idx] - a_s[rep]
            ab = (np.mod(a, 2 * np.pi) / (2 * np.pi) * A).astype(np.int64) % A
            acc = np.bincount((li[rep] * M + self.ref[idx]) * A + ab, minlength=len(rr) * M * A).reshape(len(rr), M * A)
            best = acc.argmax(axis=1)
            for k in range(len(rr)):
                v = int(acc[k, best[k]])
                if v < 3:
                    continue
                mi, abin = divmod(int(best[k]), A)
                ang = (abin + 0.5) / A * 2 * np.pi
                Rx = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
                # cam_from_obj = T_s^-1 Rx T_m
                Rsk, tsk = Rs[c0 + k], ts[c0 + k]
                R = Rsk.T @ Rx @ self.R[mi]
                t = Rsk.T @ (Rx @ self.t[mi] - tsk)
                out.append((Pose(R, t), v))
        out.sort(key=lambda q: -q[1])
        return out


def cluster_poses(hyps: list[tuple[Pose, int]], diameter: float, t_frac_d: float = 0.1, r_deg: float = 20.0,
                  max_clusters: int | None = None, symmetries=None) -> list[tuple[Pose, int]]:
    """Greedy pose clustering (Drost et al., as above): hypotheses (most votes first) join the first cluster whose
    seed is within ``t_frac_d * diameter`` and ``r_deg``; a cluster's weight is its members' summed votes. With
    ``symmetries`` (object-frame Poses ``S``, e.g. ``ObjectModel.symmetries``), a hypothesis also joins when it is
    that close to ``seed @ S``: the votes of symmetric equivalents add up instead of splitting. Returns
    (seed pose, weight), heaviest first."""
    if not hyps:
        return []
    ts = np.array([p.t for p, _ in hyps])
    Rs = np.array([p.R for p, _ in hyps])
    v = np.array([w for _, w in hyps], np.float64)
    cos_r = np.cos(np.radians(r_deg))
    syms = [Pose.identity()] if not symmetries else list(symmetries)
    seeds: list[int] = []
    weight: list[float] = []
    assigned = np.full(len(hyps), -1)
    for i in range(len(hyps)):
        if assigned[i] >= 0:
            continue
        # everything not yet assigned that is close to hypothesis i (or a symmetric equivalent) joins its cluster
        free = np.flatnonzero(assigned < 0)
        near = np.zeros(len(free), bool)
        for S in syms:
            Ri, ti = Rs[i] @ S.R, ts[i] + Rs[i] @ S.t
            dt = np.linalg.norm(ts[free] - ti, axis=1)
            tr = np.einsum("nij,ij->n", Rs[free], Ri)  # trace(R_i^T R_j)
            near |= (dt < t_frac_d * diameter) & ((tr - 1) / 2 > cos_r)
        close = free[near]
        assigned[close] = len(seeds)
        seeds.append(i)
        weight.append(float(v[close].sum()))
    order = np.argsort(-np.asarray(weight), kind="stable")
    if max_clusters is not None:
        order = order[:max_clusters]
    return [(hyps[seeds[k]][0], int(weight[k])) for k in order]
